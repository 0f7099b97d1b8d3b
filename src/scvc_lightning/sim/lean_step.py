"""robosuite 1.4's ``env.step`` for a Panda arm under ``OSC_POSE``, bit for bit, in about a third of its time.

What robosuite's step does per control step (20 Hz, 25 physics substeps of 2 ms): per substep ``mj_forward``,
the robot's ``control`` (the OSC controller's ``update``, which runs ``mj_forward`` again, reads the end-effector
pose, velocity, Jacobians and mass matrix, and computes torques; the gripper's speed-limited command), ``mj_step``
(which runs the forward pass a third time before it integrates) and the observables' sensors; then the reward,
the done flag and the observation dict. Measured on these CPUs (``python -m
scvc_lightning.benchmarks.eval_profile``), MuJoCo's own functions are about a third of that time; the rest is
per-substep Python bookkeeping.

:class:`LeanStepper` computes the same control law with robosuite's own functions (``scale_action``,
``set_goal_position`` / ``set_goal_orientation``, ``orientation_error``, ``opspace_matrices``,
``nullspace_torques``: the same compiled numba code, on arrays of the same shapes and layouts) and splits
``mj_step`` into ``mj_step1`` (positions and velocities: everything the controller reads) and ``mj_step2``
(actuation, constraints, Euler integration), so that each substep runs the forward pass once. The MuJoCo state
after every step (``mjSTATE_INTEGRATION``: time, qpos, qvel, warm start, ctrl, ...), the reward and the success
flag are bitwise those of ``env.step`` (``tests/sim/test_lean_step.py``, all three tasks).

The env's own ``_post_action`` runs after the substeps, as in robosuite's step (the reward, the done flag, and
whatever a subclass adds: LIBERO's BDDL envs update their tracked object states there, which their success
predicates read), so the lean step also reproduces LIBERO-Plus tasks (``tests/sim/liberoplus/``).

What it leaves out, because nothing in this package reads it (renders and proprio are read from the sim after
``sim.forward()``, :mod:`scvc_lightning.sim.env`): robosuite's observables (sensor buffers refreshed every
substep), the robot's ``recent_*`` history buffers and the observation dict. What it keeps in robosuite's objects,
so that robosuite's own ``step`` and ``reset`` can follow a lean step and agree: the controller's goal and its
``new_update`` flag, the gripper's current command, the robot's torques, the env's timestep and time.

robosuite's quirk, kept: the first substep after ``reset`` controls from the controller state cached at reset
(``update_initial_joints`` leaves ``new_update`` False), not from a fresh read of the sim.

Configurations other than robosuite's default ``OSC_POSE`` (fixed impedance, delta commands, no interpolators)
with a one-arm robot and the Panda gripper on an Euler or implicit integrator are refused at construction.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from scvc_lightning.errors import SCVCError


class LeanStepUnsupported(SCVCError, ValueError):
    """The env's robot, controller or integrator is outside what :class:`LeanStepper` reproduces bit for bit."""


# What the env's class may resolve these methods to: robosuite's own, or LIBERO's, which add nothing to a 7-d
# OSC_POSE step (its step converts 4-d OSC_POSITION actions and returns success as done; its _pre_action only calls
# robosuite's). An env that overrides them otherwise does work in its step that the lean step would not do.
KNOWN_OVERRIDES = {"step": ("MujocoEnv.step", "BDDLBaseDomain.step"),
                   "_pre_action": ("RobotEnv._pre_action", "BDDLBaseDomain._pre_action")}


def _check_supported(raw: Any) -> None:
    import mujoco
    from robosuite.controllers.osc import OperationalSpaceController

    where = f"{type(raw).__name__}: "
    fix = "; step it with env.step, robosuite's own step (in scvc eval: env_step: robosuite)"
    for name, known in KNOWN_OVERRIDES.items():
        resolved = getattr(type(raw), name).__qualname__
        if resolved not in known:
            raise LeanStepUnsupported(f"{where}{name} is {resolved}, whose work the lean step does not know{fix}")
    if len(raw.robots) != 1:
        raise LeanStepUnsupported(f"{where}{len(raw.robots)} robots; the lean step drives one arm{fix}")
    robot = raw.robots[0]
    controller = robot.controller
    if not isinstance(controller, OperationalSpaceController):
        raise LeanStepUnsupported(f"{where}controller {type(controller).__name__}; the lean step is OSC_POSE's{fix}")
    settings = {"impedance_mode": (controller.impedance_mode, "fixed"), "control_delta": (controller.use_delta, True),
                "control_ori": (controller.use_ori, True), "interpolator_pos": (controller.interpolator_pos, None),
                "interpolator_ori": (controller.interpolator_ori, None)}
    for name, (value, expected) in settings.items():
        if value != expected:
            raise LeanStepUnsupported(f"{where}OSC {name}={value!r}; the lean step reproduces {name}={expected!r}{fix}")
    if not robot.has_gripper or type(robot.gripper).__name__ != "PandaGripper":
        raise LeanStepUnsupported(f"{where}gripper {type(getattr(robot, 'gripper', None)).__name__}; the lean step "
                                  f"reproduces the PandaGripper's speed-limited command{fix}")
    integrator = int(raw.sim.model.opt.integrator)
    if integrator == int(mujoco.mjtIntegrator.mjINT_RK4):
        raise LeanStepUnsupported(f"{where}the RK4 integrator; mj_step1/mj_step2 exist for Euler and implicit "
                                  f"integrators only{fix}")
    if mujoco.get_mjcb_control() is not None:
        raise LeanStepUnsupported(f"{where}a MuJoCo control callback (mjcb_control) is installed, and it would run "
                                  f"inside mj_step1 at another point than in mj_step{fix}")


def _as_slice(indexes: Any) -> slice | list[int]:
    """A run of consecutive indices as a slice (a cheaper assignment target than a list of them)."""
    indexes = [int(i) for i in indexes]
    if indexes == list(range(indexes[0], indexes[0] + len(indexes))):
        return slice(indexes[0], indexes[0] + len(indexes))
    return indexes


class LeanStepper:
    """Steps one robosuite env as its ``step`` does (module docstring); build one per env, after ``make_env``.

    ``raw``: the robosuite env (``SimEnv.raw``). The controller and gripper objects are looked up at every step,
    because robosuite builds a new controller at every ``reset``.
    """

    def __init__(self, raw: Any) -> None:
        _check_supported(raw)
        self.raw = raw
        model = raw.sim.model
        self._model = model._model
        robot = raw.robots[0]
        controller = robot.controller
        nv = self._model.nv
        self._site = model.site_name2id(controller.eef_name)
        # index arrays, not lists: the same gathers (and result layouts) without converting a list at every use
        self._qpos_index = np.asarray(controller.qpos_index, dtype=np.intp)
        self._qvel_index = np.asarray(controller.qvel_index, dtype=np.intp)
        self._joint_actuators = _as_slice(robot._ref_joint_actuator_indexes)
        self._gripper_actuators = _as_slice([model.actuator_name2id(a) for a in robot.gripper.actuators])
        self._torque_low, self._torque_high = (np.array(x) for x in robot.torque_limits)
        ctrl_range = np.array(model.actuator_ctrlrange[[model.actuator_name2id(a) for a in robot.gripper.actuators]])
        self._gripper_bias = 0.5 * (ctrl_range[:, 1] + ctrl_range[:, 0])
        self._gripper_weight = 0.5 * (ctrl_range[:, 1] - ctrl_range[:, 0])
        self._num_substeps = int(raw.control_timestep / raw.model_timestep)  # robosuite's own loop count
        self._jacp = np.zeros((3, nv))
        self._jacr = np.zeros((3, nv))
        self._full_mass = np.zeros((nv, nv))
        self._arm_dim = controller.control_dim
        self._bind()

    def _bind(self) -> None:
        """Views of the MjData arrays the step reads and writes (the buffer lives as long as the MjData)."""
        data = self._data = self.raw.sim.data._data
        self._site_xpos, self._site_xmat = data.site_xpos[self._site], data.site_xmat[self._site].reshape([3, 3])
        self._qpos, self._qvel, self._qm, self._bias, self._ctrl = (data.qpos, data.qvel, data.qM, data.qfrc_bias,
                                                                     data.ctrl)

    def step(self, action: np.ndarray) -> tuple[float, bool]:
        """One control step of the 7-d OSC_POSE action; returns (reward, success) as ``env.step`` would."""
        import mujoco
        from robosuite.utils.control_utils import (nullspace_torques, opspace_matrices, orientation_error,
                                                   set_goal_orientation, set_goal_position)

        raw = self.raw
        if raw.done:
            raise ValueError("executing action in terminated episode")  # robosuite's own check and message
        action = np.asarray(action, dtype=np.float64)
        robot = raw.robots[0]
        controller, gripper = robot.controller, robot.gripper
        if len(action) != robot.action_dim:
            raise ValueError(f"the robot takes {robot.action_dim}-d actions, got {action.shape}")
        if raw.sim.data._data is not self._data:
            self._bind()
        raw.timestep += 1
        arm, grip = action[: self._arm_dim], action[self._arm_dim:]
        model, data, site, qvel_index = self._model, self._data, self._site, self._qvel_index
        jacp, jacr, full_mass, qvel, qpos = self._jacp, self._jacr, self._full_mass, self._qvel, self._qpos
        kp_pos, kp_ori = np.array(controller.kp[0:3]), np.array(controller.kp[3:6])
        kd_pos, kd_ori = controller.kd[0:3], controller.kd[3:6]
        grip_delta = np.array([-1.0, 1.0]) * gripper.speed * np.sign(grip)  # the PandaGripper's format_action
        low, high = self._torque_low, self._torque_high
        ctrl, gripper_actuators, joint_actuators = self._ctrl, self._gripper_actuators, self._joint_actuators
        for substep in range(self._num_substeps):
            mujoco.mj_step1(model, data)
            if substep == 0 and not controller.new_update:
                # robosuite's update() is skipped while new_update is False: the reset-time reading is used
                ee_pos, ee_ori, ee_pos_vel, ee_ori_vel = (controller.ee_pos, controller.ee_ori_mat,
                                                          controller.ee_pos_vel, controller.ee_ori_vel)
                joint_pos, joint_vel, mass = controller.joint_pos, controller.joint_vel, controller.mass_matrix
                j_pos, j_ori, j_full = controller.J_pos, controller.J_ori, controller.J_full
            else:
                # robosuite's update(), with the same index operations: numba compiles one version per array
                # layout, and these give the same layouts (the Jacobian blocks and mass matrix are F-ordered)
                ee_pos = self._site_xpos.copy()
                ee_ori = self._site_xmat.copy()
                mujoco.mj_jacSite(model, data, jacp, jacr, site)
                ee_pos_vel = np.dot(jacp, qvel)
                ee_ori_vel = np.dot(jacr, qvel)
                joint_pos = qpos[self._qpos_index]
                joint_vel = qvel[qvel_index]
                j_pos = jacp[:, qvel_index]
                j_ori = jacr[:, qvel_index]
                j_full = np.concatenate((j_pos, j_ori))
                mujoco.mj_fullM(model, full_mass, self._qm)
                mass = full_mass[qvel_index, :][:, qvel_index]
            if substep == 0:  # the policy step: the controller's set_goal
                scaled = controller.scale_action(arm)
                if any(not math.isclose(x, 0.0) for x in scaled[3:]):
                    controller.goal_ori = set_goal_orientation(scaled[3:], ee_ori,
                                                               orientation_limit=controller.orientation_limits)
                controller.goal_pos = set_goal_position(scaled[:3], ee_pos, position_limit=controller.position_limits)
                goal_pos, goal_ori = controller.goal_pos, np.array(controller.goal_ori)
            ori_error = orientation_error(goal_ori, ee_ori)
            # robosuite's e * kp + (-v) * kd; negation is exact and a + (-b) is a - b in IEEE arithmetic
            desired_force = (goal_pos - ee_pos) * kp_pos - ee_pos_vel * kd_pos
            desired_torque = ori_error * kp_ori - ee_ori_vel * kd_ori
            lambda_full, lambda_pos, lambda_ori, nullspace = opspace_matrices(mass, j_full, j_pos, j_ori)
            if controller.uncoupling:
                wrench = np.concatenate((np.dot(lambda_pos, desired_force), np.dot(lambda_ori, desired_torque)))
            else:
                wrench = np.dot(lambda_full, np.concatenate((desired_force, desired_torque)))
            torques = np.dot(j_full.T, wrench) + self._bias[qvel_index]
            torques += nullspace_torques(mass, nullspace, controller.initial_joint, joint_pos, joint_vel)
            clipped = np.minimum(np.maximum(torques, low), high)  # np.clip's values, without its wrapper
            gripper.current_action = np.minimum(np.maximum(gripper.current_action + grip_delta, -1.0), 1.0)
            ctrl[gripper_actuators] = self._gripper_bias + self._gripper_weight * gripper.current_action
            ctrl[joint_actuators] = clipped
            mujoco.mj_step2(model, data)
        controller.torques, controller.new_update, robot.torques = torques, True, clipped
        raw.cur_time += raw.control_timestep
        reward, _, _ = raw._post_action(action)  # the env's own housekeeping (LIBERO updates its object states here)
        return float(reward), bool(raw._check_success())
