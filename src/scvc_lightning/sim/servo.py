"""The servo law every scripted expert shares: a saturated proportional law emitting 7-d OSC_POSE deltas.

An action is (dx, dy, dz), an axis-angle (dax, day, daz), both in the robot base frame, then the gripper (-1 open,
+1 close). robosuite scales [-1, 1] to 5 cm / 0.5 rad of goal offset (measured response ~1 cm per unit per 50 ms
step, method-notes). The robosuite experts (:mod:`scvc_lightning.sim.experts`) and the LIBERO pick-and-place expert
(:mod:`scvc_lightning.sim.liberoplus.experts`) both build their actions here, so neither imports the other.
"""

from __future__ import annotations

import math

import numpy as np

from scvc_lightning.sim.env import SimEnv

OPEN, CLOSE = -1.0, 1.0
POSITION_GAIN = 15.0  # action units per metre of error: saturates beyond ~6.7 cm, closes ~17% of the gap per step
ROTATION_SCALE = 0.5  # radians of goal offset per unit rotation action (robosuite OSC_POSE output_max)


def base_rotation(env: SimEnv) -> np.ndarray:
    """World rotation (3, 3) of the robot base."""
    data = env.sim.data
    return np.array(data.get_body_xmat(env.raw.robots[0].robot_model.root_body), dtype=np.float64).reshape(3, 3)


def eef_pose(env: SimEnv) -> tuple[np.ndarray, np.ndarray]:
    """World position (3,) and rotation (3, 3) of the grip site: the frame the OSC controller tracks, so the
    experts servo that frame too."""
    robot = env.raw.robots[0]
    data = env.sim.data
    return (np.array(data.site_xpos[robot.eef_site_id], dtype=np.float64),
            np.array(data.site_xmat[robot.eef_site_id], dtype=np.float64).reshape(3, 3))


def rotation_log(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector (3,) of a rotation matrix (angle in [0, pi)); used for small servo errors."""
    cos_angle = min(max((np.trace(r) - 1.0) / 2.0, -1.0), 1.0)
    angle = math.acos(cos_angle)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle < 1e-9:
        return 0.5 * axis  # first order: log(R) ~ (R - R^T)/2
    return axis * (angle / (2.0 * math.sin(angle)))


def rot_z(angle: float) -> np.ndarray:
    """Rotation (3, 3) by ``angle`` radians about the world z axis."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def servo_action(position_error: np.ndarray, rotation_error: np.ndarray, gripper: float) -> np.ndarray:
    """The action (7,): ``POSITION_GAIN * position_error`` (m, (3,)) and ``rotation_error / ROTATION_SCALE``
    (axis-angle rad, (3,)), both in the base frame and clipped to [-1, 1], then ``gripper``."""
    action = np.empty(7)
    action[:3] = np.clip(POSITION_GAIN * position_error, -1.0, 1.0)
    action[3:6] = np.clip(rotation_error / ROTATION_SCALE, -1.0, 1.0)
    action[6] = gripper
    return action
