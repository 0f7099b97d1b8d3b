"""Scripted experts for Lift, Stack and PickPlaceCan: privileged-state waypoint followers emitting OSC_POSE deltas.

Each expert walks through phases (above the object, descend, close, lift, carry, release) and tracks the phase's
target position with the saturated proportional law of :mod:`scvc_lightning.sim.servo` (7-d actions in the robot
base frame, then the gripper). The orientation is servoed to the initial gripper orientation turned about z to the
nearest face of a cube, so the fingers close flat on it. :class:`NoisyExpert` adds seeded Gaussian action noise for
"rollout-mode" episodes (it wraps any :class:`Expert`, the LIBERO one of :mod:`scvc_lightning.sim.liberoplus.experts`
too).

The Panda base is unrotated in these scenes, so base-frame and world-frame directions coincide (checked against
:func:`~scvc_lightning.sim.servo.base_rotation`); positions differ by the base offset only, which a delta action
does not see.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from scvc_lightning.sim.env import SimEnv
from scvc_lightning.sim.servo import CLOSE, OPEN, base_rotation, eef_pose, rot_z, rotation_log, servo_action


class Expert(Protocol):
    """What the episode recorder drives: reset once per episode, then one action per control step."""

    def reset(self, env: SimEnv) -> None: ...

    def act(self, env: SimEnv) -> np.ndarray: ...  # float64 (7,)


def _body_pos(env: SimEnv, body_id: int) -> np.ndarray:
    return np.array(env.sim.data.body_xpos[body_id], dtype=np.float64)


def _body_yaw(env: SimEnv, body_id: int) -> float:
    w, x, y, z = env.sim.data.body_xquat[body_id]
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def grasp_yaw_offset(object_yaw: float, gripper_yaw: float, symmetry: float = math.pi / 2) -> float:
    """Smallest z rotation (rad) that aligns the gripper with an object symmetric under ``symmetry`` turns."""
    delta = (object_yaw - gripper_yaw) % symmetry
    return delta - symmetry if delta > symmetry / 2 else delta


@dataclass
class _Phase:
    name: str
    gripper: float
    tolerance: float  # metres: the phase ends once the position error is below it ...
    min_steps: int = 0  # ... and it has run at least this many steps (e.g. to let the fingers close),
    max_steps: int = 100  # or once it has run this long (OSC leaves a few mm of steady-state error near contact)


class WaypointExpert:
    """Shared machinery: a list of phases, each with a target from :meth:`target`; subclasses define both."""

    phases: tuple[_Phase, ...] = ()
    yaw_symmetry: float | None = math.pi / 2  # None: the object is round, keep the initial orientation

    def __init__(self) -> None:
        self._phase = 0
        self._steps_in_phase = 0
        self._target_rot = np.eye(3)

    @property
    def phase(self) -> str:
        return self.phases[self._phase].name

    def grasp_body(self, env: SimEnv) -> int:
        raise NotImplementedError

    def target(self, env: SimEnv, phase: str) -> np.ndarray:
        raise NotImplementedError

    def reset(self, env: SimEnv) -> None:
        if not np.allclose(base_rotation(env), np.eye(3), atol=1e-6):
            raise ValueError(f"{env.task}: the scripted experts assume an unrotated robot base (base frame = world "
                             "frame directions); this scene rotates it")
        self._phase = 0
        self._steps_in_phase = 0
        self._grasp_start = _body_pos(env, self.grasp_body(env))
        rot = eef_pose(env)[1]
        if self.yaw_symmetry is None:
            self._target_rot = rot
        else:
            gripper_yaw = math.atan2(rot[1, 0], rot[0, 0])
            offset = grasp_yaw_offset(_body_yaw(env, self.grasp_body(env)), gripper_yaw, self.yaw_symmetry)
            self._target_rot = rot_z(offset) @ rot

    def act(self, env: SimEnv) -> np.ndarray:
        phase = self.phases[self._phase]
        error = self.target(env, phase.name) - eef_pose(env)[0]
        reached = np.linalg.norm(error) < phase.tolerance and self._steps_in_phase >= phase.min_steps
        if (reached or self._steps_in_phase >= phase.max_steps) and self._phase + 1 < len(self.phases):
            self._phase += 1
            self._steps_in_phase = 0
            phase = self.phases[self._phase]
            error = self.target(env, phase.name) - eef_pose(env)[0]
        self._steps_in_phase += 1
        return servo_action(error, rotation_log(self._target_rot @ eef_pose(env)[1].T), phase.gripper)


class LiftExpert(WaypointExpert):
    """Above the cube, descend, close, lift 15 cm (success: cube 4 cm above the table)."""

    phases = (
        _Phase("above", OPEN, 0.015),
        _Phase("descend", OPEN, 0.008, max_steps=15),
        _Phase("close", CLOSE, 0.02, min_steps=8),
        _Phase("lift", CLOSE, 0.01),
    )

    def grasp_body(self, env: SimEnv) -> int:
        return env.raw.cube_body_id

    def target(self, env: SimEnv, phase: str) -> np.ndarray:
        cube = _body_pos(env, env.raw.cube_body_id)
        if phase == "above":
            return cube + np.array([0.0, 0.0, 0.08])
        if phase in ("descend", "close"):
            return self._grasp_start + np.array([0.0, 0.0, -0.005])
        return self._grasp_start + np.array([0.0, 0.0, 0.15])


class StackExpert(WaypointExpert):
    """Grasp cube A (red), carry it above cube B (green), lower until it rests on B, release and back off."""

    phases = (
        _Phase("above", OPEN, 0.015),
        _Phase("descend", OPEN, 0.008, max_steps=15),
        _Phase("close", CLOSE, 0.02, min_steps=8),
        _Phase("lift", CLOSE, 0.02),
        _Phase("carry", CLOSE, 0.01),
        _Phase("lower", CLOSE, 0.006),
        _Phase("release", OPEN, 0.02, min_steps=6),
        _Phase("retreat", OPEN, 0.01),
    )

    def grasp_body(self, env: SimEnv) -> int:
        return env.raw.cubeA_body_id

    def _stack_height(self, env: SimEnv) -> float:
        # gripper height when A rests on B: B's centre + B's half height + A's half height
        return float(_body_pos(env, env.raw.cubeB_body_id)[2] + env.raw.cubeB.size[2] + env.raw.cubeA.size[2])

    def target(self, env: SimEnv, phase: str) -> np.ndarray:
        cube_a = _body_pos(env, env.raw.cubeA_body_id)
        cube_b = _body_pos(env, env.raw.cubeB_body_id)
        if phase == "above":
            return cube_a + np.array([0.0, 0.0, 0.08])
        if phase in ("descend", "close"):
            return self._grasp_start + np.array([0.0, 0.0, -0.005])
        top = self._stack_height(env)
        if phase == "lift":
            return np.array([cube_a[0], cube_a[1], top + 0.06])
        if phase == "carry":
            return np.array([cube_b[0], cube_b[1], top + 0.05])
        if phase in ("lower", "release"):
            return np.array([cube_b[0], cube_b[1], top + 0.005])
        return np.array([cube_b[0], cube_b[1], top + 0.10])


class PickPlaceCanExpert(WaypointExpert):
    """Grasp the can from above, lift over the bin walls, carry to its compartment, drop it, move away.

    Success needs the can inside the target compartment and the gripper more than ~7 cm from it (robosuite
    ``PickPlace._check_success``), hence the retreat phase.
    """

    phases = (
        _Phase("above", OPEN, 0.015),
        _Phase("descend", OPEN, 0.008, max_steps=15),
        _Phase("close", CLOSE, 0.02, min_steps=8),
        _Phase("lift", CLOSE, 0.02),
        _Phase("carry", CLOSE, 0.015),
        _Phase("lower", CLOSE, 0.015),
        _Phase("release", OPEN, 0.03, min_steps=6),
        _Phase("retreat", OPEN, 0.01),
    )
    yaw_symmetry = None
    carry_height = 1.0  # metres, world z: clears the bin walls with the can hanging below
    # Drop point inside the can's compartment, pulled 3-4 cm in from robosuite's compartment centre towards the
    # robot: the centre is at the edge of the Panda's reach at carry height.
    drop_offset = np.array([-0.03, -0.04, 0.0])

    def grasp_body(self, env: SimEnv) -> int:
        return env.raw.obj_body_id["Can"]

    def _goal(self, env: SimEnv) -> np.ndarray:
        centre = np.array(env.raw.target_bin_placements[env.raw.object_to_id["can"]], dtype=np.float64)
        return centre + self.drop_offset

    def target(self, env: SimEnv, phase: str) -> np.ndarray:
        can = _body_pos(env, env.raw.obj_body_id["Can"])
        goal = self._goal(env)
        if phase == "above":
            return can + np.array([0.0, 0.0, 0.08])
        if phase in ("descend", "close"):
            return self._grasp_start + np.array([0.0, 0.0, 0.0])
        if phase == "lift":
            return np.array([self._grasp_start[0], self._grasp_start[1], self.carry_height])
        if phase == "carry":
            return np.array([goal[0], goal[1], self.carry_height])
        if phase in ("lower", "release"):
            return np.array([goal[0], goal[1], goal[2] + 0.12])
        return np.array([goal[0], goal[1], self.carry_height])


EXPERTS: dict[str, type[WaypointExpert]] = {
    "Lift": LiftExpert,
    "Stack": StackExpert,
    "PickPlaceCan": PickPlaceCanExpert,
}


def make_expert(task: str) -> Expert:
    """The scripted expert of a robosuite task (a LIBERO base task's is
    :class:`~scvc_lightning.sim.liberoplus.experts.LiberoPickPlaceExpert`, which ``scvc render`` picks itself)."""
    if task in EXPERTS:
        return EXPERTS[task]()
    raise ValueError(f"no scripted expert for task {task!r}; available: {sorted(EXPERTS)}. A LIBERO pick-and-place "
                     "base task takes scvc_lightning.sim.liberoplus.experts.LiberoPickPlaceExpert (liberoplus extra)")


class NoisyExpert:
    """An expert whose arm actions get seeded i.i.d. Gaussian noise (std ``noise_std`` in action units), clipped.

    The gripper command stays clean so that noise perturbs the path, not the grasp logic. The noise stream is
    re-seeded by :meth:`reset` from ``seed``, so an episode is reproducible from (env seed, noise seed).

    ``labels`` says which action an episode records: ``"executed"`` (the noisy one the robot applied: rollout
    rows, whose actions are never supervised) or ``"intended"`` (the expert's own, clean action at the perturbed
    state: DART, Laskey et al. 2017). Intended labels make demonstrations visit the states a slightly wrong policy
    drifts into and say how the expert recovers from them; :attr:`intended` holds the last one.
    """

    def __init__(self, expert: Expert, noise_std: float = 0.2, seed: int = 0,
                 labels: Literal["executed", "intended"] = "executed") -> None:
        if not noise_std >= 0.0:
            raise ValueError(f"NoisyExpert.noise_std is a standard deviation and must be >= 0, got {noise_std!r}")
        if labels not in ("executed", "intended"):
            raise ValueError(f"NoisyExpert.labels must be 'executed' or 'intended', got {labels!r}")
        self.expert = expert
        self.noise_std = float(noise_std)
        self.seed = int(seed)
        self.labels = labels
        self.intended: np.ndarray | None = None
        self._rng = np.random.default_rng(self.seed)

    def reset(self, env: SimEnv) -> None:
        self.expert.reset(env)
        self._rng = np.random.default_rng(self.seed)

    @property
    def released(self) -> bool:
        """The wrapped expert's ``released`` (True for experts that do not say)."""
        return bool(getattr(self.expert, "released", True))

    def act(self, env: SimEnv) -> np.ndarray:
        action = np.array(self.expert.act(env), dtype=np.float64)
        self.intended = action.copy()
        action[:6] = np.clip(action[:6] + self._rng.normal(0.0, self.noise_std, size=6), -1.0, 1.0)
        return action
