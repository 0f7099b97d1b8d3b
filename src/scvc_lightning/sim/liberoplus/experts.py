"""Scripted experts for LIBERO pick-and-place base tasks, driven from the simulator state.

The goal comes from the task's BDDL as the benchmark parses it (``env.parsed_problem["goal_state"]``): one
``(In <object> <region>)`` or ``(On <object> <target>)``. Positions and sizes come from the simulator: an object's
world bounding box is the union of its collision geoms' boxes (``model.geom_aabb`` through each geom's pose), a
region's is its site. The expert walks through phases (above the grasp point, descend, close, lift, carry, lower,
release, retreat), each tracking a target with the saturated proportional law the robosuite experts use too
(:mod:`scvc_lightning.sim.servo`), and emits the benchmark's own action convention: 7-d OSC_POSE deltas in the
robot base frame (world errors are rotated into it), gripper -1 open / +1 close, 20 Hz.

Grasps, chosen from the geometry:

* **Boxes, bottles, cans** (libero_object's groceries): from above at the box's centre, the fingers closing across
  its narrower horizontal side, at a depth of 60% of the box's height below its top (at most 4 cm).
* **Bowls** (libero_spatial): a rim grasp: the fingers straddle the bowl's wall on the side with the most
  clearance from other objects and fixtures (the hand must not land on the cabinet), closing radially.

A grasp that closes on nothing (the fingers shut to less than a few millimetres) is retried once from above. The
task's own success predicate judges the result (the benchmark's ``_check_success``): an episode counts as solved
only once the object has been released and the predicate holds with the hand away (``done``), because "in the
basket" already holds while the object still hangs in the hand.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from scvc_lightning.errors import SCVCError
from scvc_lightning.sim.servo import CLOSE, OPEN, base_rotation, eef_pose, rot_z, rotation_log, servo_action

APPROACH = 0.10  # m above the grasp point
CARRY_CLEARANCE = 0.06  # m between the object's bottom and the target's top while carrying
RELEASE_DROP = 0.015  # m: lower until the object's bottom is this far above the target's top
EMPTY_GRASP = 0.004  # m of finger opening below which the hand holds nothing


class ExpertError(SCVCError, RuntimeError):
    """A task the expert cannot script (another goal predicate, a missing object); names the task and the goal."""


@dataclass(frozen=True)
class Box:
    """An axis-aligned world box: centre (3,) and half sizes (3,)."""

    centre: np.ndarray
    half: np.ndarray

    @property
    def top(self) -> float:
        return float(self.centre[2] + self.half[2])

    @property
    def bottom(self) -> float:
        return float(self.centre[2] - self.half[2])


def _subtree_bodies(model: Any, root: int) -> list[int]:
    bodies = [root]
    for body in range(model.nbody):
        parent = body
        while parent not in (0, root) and model.body_parentid[parent] != parent:
            parent = int(model.body_parentid[parent])
            if parent == root:
                bodies.append(body)
                break
    return sorted(set(bodies))


def object_box(env: Any, name: str) -> Box:
    """The world bounding box of object ``name``'s collision geoms (its current pose)."""
    raw, model, data = env.raw, env.sim.model, env.sim.data
    holder = raw.objects_dict.get(name) or raw.fixtures_dict.get(name)
    if holder is None:
        raise ExpertError(f"{env.task}: no object or fixture named {name!r}")
    root = model.body_name2id(holder.root_body)
    bodies = set(_subtree_bodies(model._model if hasattr(model, "_model") else model, root))
    corners = []
    for geom in range(model.ngeom):
        if int(model.geom_bodyid[geom]) not in bodies or (model.geom_contype[geom] == 0 and
                                                            model.geom_conaffinity[geom] == 0):
            continue
        centre_local, half_local = model.geom_aabb[geom][:3], model.geom_aabb[geom][3:]
        rot = data.geom_xmat[geom].reshape(3, 3)
        centre = data.geom_xpos[geom] + rot @ centre_local
        half = np.abs(rot) @ half_local
        corners += [centre - half, centre + half]
    if not corners:
        raise ExpertError(f"{env.task}: object {name!r} has no collision geoms")
    low, high = np.min(corners, axis=0), np.max(corners, axis=0)
    return Box((low + high) / 2.0, (high - low) / 2.0)


def site_box(env: Any, name: str) -> Box:
    model, data = env.sim.model, env.sim.data
    site = model.site_name2id(name)
    return Box(np.array(data.site_xpos[site], dtype=np.float64), np.abs(np.array(model.site_size[site], dtype=float)))


def goal(env: Any) -> tuple[str, str, str]:
    """(predicate, object, target) of the task's single goal, as the benchmark parsed its BDDL."""
    states = env.raw.parsed_problem["goal_state"]
    if len(states) != 1 or len(states[0]) != 3 or states[0][0].lower() not in ("in", "on"):
        raise ExpertError(f"{env.task}: the expert scripts one (In obj region) or (On obj target) goal, the BDDL "
                          f"has {states}")
    predicate, obj, target = states[0]
    return predicate.lower(), obj, target


def target_box(env: Any, predicate: str, target: str) -> Box:
    if predicate == "in":
        names = set(env.sim.model.site_names)
        if target in names:
            site = site_box(env, target)
            owner = target.rsplit("_", 2)[0] if target.endswith("_contain_region") else None
            if owner in env.raw.objects_dict:  # the container's own box decides how high to carry
                box = object_box(env, owner)
                return Box(np.array([site.centre[0], site.centre[1], box.centre[2]]), box.half)
            return site
        raise ExpertError(f"{env.task}: no region site {target!r}")
    return object_box(env, target)


def finger_opening(env: Any) -> float:
    """Distance between the two finger joints' positions (m): 0 when shut."""
    qpos = env.sim.data.qpos[env.raw.robots[0]._ref_gripper_joint_pos_indexes]
    return float(abs(qpos[0] - qpos[1]))


def closing_axis(env: Any) -> np.ndarray:
    """The world direction the fingers close along (unit, horizontal part), from the two finger bodies."""
    model, data = env.sim.model, env.sim.data
    names = [model.body_id2name(i) for i in range(model.nbody)]
    left = [i for i, n in enumerate(names) if n and n.endswith("leftfinger")]
    right = [i for i, n in enumerate(names) if n and n.endswith("rightfinger")]
    if not left or not right:
        _, rot = eef_pose(env)
        return rot[:, 1]
    axis = np.array(data.xpos[left[0]] - data.xpos[right[0]], dtype=np.float64)
    return axis / max(np.linalg.norm(axis), 1e-9)


def _yaw_of(v: np.ndarray) -> float:
    return math.atan2(float(v[1]), float(v[0]))


def _wrap(angle: float, period: float) -> float:
    """``angle`` moved by whole periods into (-period / 2, period / 2]."""
    return (angle + period / 2.0) % period - period / 2.0


PHASES = ("above", "descend", "close", "lift", "carry", "lower", "release", "retreat", "done")


class LiberoPickPlaceExpert:
    """The scripted expert of one LIBERO pick-and-place base task (module docstring)."""

    def __init__(self, max_retries: int = 1) -> None:
        self.max_retries = max_retries
        self.phase = "above"
        self.steps_in_phase = 0
        self.retries = 0

    # ---- planning ---------------------------------------------------------------------------------------------------
    def reset(self, env: Any) -> None:
        self.predicate, self.obj, self.target = goal(env)
        self.phase, self.steps_in_phase, self.retries = "above", 0, 0
        self._base_rot = base_rotation(env)
        self._plan_grasp(env)

    def _others(self, env: Any) -> list[Box]:
        names = [n for n in list(env.raw.objects_dict) + list(env.raw.fixtures_dict) if n != self.obj]
        return [object_box(env, n) for n in names]

    def _plan_grasp(self, env: Any) -> None:
        box = object_box(env, self.obj)
        _, rot = eef_pose(env)
        axis = closing_axis(env)
        is_bowl = "bowl" in self.obj
        if is_bowl:
            radius = float(min(box.half[0], box.half[1]))
            others = self._others(env)
            best, best_clear = None, -1.0
            for k in range(16):
                angle = 2 * math.pi * k / 16
                direction = np.array([math.cos(angle), math.sin(angle), 0.0])
                point = box.centre + direction * (radius - 0.01)
                clear = min([np.linalg.norm((o.centre - point)[:2]) - float(max(o.half[0], o.half[1]))
                             for o in others] + [1.0])
                if clear > best_clear:
                    best, best_clear = (point, direction), clear
            point, direction = best
            self._grasp_xy = point[:2]
            self._grasp_z = box.top - 0.02
            closing_yaw = _yaw_of(direction)  # fingers close radially across the wall
        else:
            self._grasp_xy = box.centre[:2].copy()
            self._grasp_z = box.top - min(0.6 * 2 * box.half[2], 0.04)
            closing_yaw = 0.0 if box.half[0] <= box.half[1] else math.pi / 2  # across the narrower side
        current = _yaw_of(axis)
        turn = _wrap(closing_yaw - current, math.pi)  # the fingers are symmetric: half turns are free
        self._target_rot = rot_z(turn) @ rot
        self._object_half_height = float(box.half[2])
        self._grasp_offset_z = float(box.centre[2] - self._grasp_z)  # object centre above the grasp point

    def _place_targets(self, env: Any) -> tuple[np.ndarray, float, float]:
        tbox = target_box(env, self.predicate, self.target)
        obj = object_box(env, self.obj)
        eef, _ = eef_pose(env)
        below = float(eef[2] - obj.bottom)  # gripper height above the held object's bottom
        carry_z = tbox.top + CARRY_CLEARANCE + below
        lower_z = tbox.top + RELEASE_DROP + below
        if self.predicate == "in":  # into a container: its floor, not its rim
            lower_z = tbox.bottom + 0.02 + below + 0.03
        offset = eef[:2] - obj.centre[:2]  # where the hand holds the object, relative to its centre
        return tbox.centre[:2] + offset, carry_z, lower_z

    # ---- acting -----------------------------------------------------------------------------------------------------
    def _goto(self, env: Any, target: np.ndarray, gripper: float) -> tuple[np.ndarray, float]:
        eef, rot = eef_pose(env)
        error = target - eef
        action = servo_action(self._base_rot.T @ error, self._base_rot.T @ rotation_log(self._target_rot @ rot.T),
                              gripper)  # world errors rotated into the base frame
        return action, float(np.linalg.norm(error))

    def _next(self, phase: str) -> None:
        self.phase, self.steps_in_phase = phase, 0

    def act(self, env: Any) -> np.ndarray:
        self.steps_in_phase += 1
        eef, _ = eef_pose(env)
        grasp = np.array([*self._grasp_xy, self._grasp_z])
        if self.phase == "above":
            action, err = self._goto(env, grasp + np.array([0, 0, APPROACH]), OPEN)
            if err < 0.01 or self.steps_in_phase > 80:
                self._next("descend")
            return action
        if self.phase == "descend":
            action, err = self._goto(env, grasp, OPEN)
            if err < 0.006 or self.steps_in_phase > 40:
                self._next("close")
            return action
        if self.phase == "close":
            action, _ = self._goto(env, grasp, CLOSE)
            if self.steps_in_phase >= 10:
                self._next("lift")
            return action
        if self.phase in ("lift", "carry", "lower"):
            xy, carry_z, lower_z = self._place_targets(env)
            if self.phase == "lift":
                if finger_opening(env) < EMPTY_GRASP and self.retries < self.max_retries:
                    self.retries += 1
                    self._plan_grasp(env)
                    self._next("above")
                    return self._goto(env, eef + np.array([0, 0, 0.05]), OPEN)[0]
                action, err = self._goto(env, np.array([eef[0], eef[1], carry_z]), CLOSE)
                if err < 0.015 or self.steps_in_phase > 60:
                    self._next("carry")
                return action
            if self.phase == "carry":
                action, err = self._goto(env, np.array([xy[0], xy[1], carry_z]), CLOSE)
                if err < 0.012 or self.steps_in_phase > 120:
                    self._next("lower")
                return action
            action, err = self._goto(env, np.array([xy[0], xy[1], lower_z]), CLOSE)
            if err < 0.01 or self.steps_in_phase > 50:
                self._next("release")
            return action
        if self.phase == "release":
            action, _ = self._goto(env, eef, OPEN)
            if self.steps_in_phase >= 8:
                self._release_at = eef.copy()
                self._next("retreat")
            return action
        if self.phase == "retreat":
            action, err = self._goto(env, self._release_at + np.array([0, 0, 0.10]), OPEN)
            if err < 0.02 or self.steps_in_phase > 30:
                self._next("done")
            return action
        action, _ = self._goto(env, eef, OPEN)
        return action

    @property
    def released(self) -> bool:
        """True once the object has been let go and the hand has moved away: the demo may end on success."""
        return self.phase == "done"
