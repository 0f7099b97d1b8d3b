"""The servo law the scripted experts share: rotation error, z rotation and the clipped 7-d action."""

from __future__ import annotations

import math

import numpy as np

from scvc_lightning.cameras import quat_to_matrix
from scvc_lightning.sim.servo import CLOSE, OPEN, POSITION_GAIN, ROTATION_SCALE, rot_z, rotation_log, servo_action


def test_rotation_log_inverts_axis_angle():
    rng = np.random.default_rng(0)
    for _ in range(20):
        vec = rng.normal(size=3)
        vec *= rng.uniform(0.0, 3.0) / np.linalg.norm(vec)
        angle = np.linalg.norm(vec)
        quat = np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * vec / angle])
        np.testing.assert_allclose(rotation_log(quat_to_matrix(quat)), vec, atol=1e-9)


def test_rot_z_turns_x_towards_y():
    np.testing.assert_allclose(rot_z(math.pi / 2) @ np.array([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(rotation_log(rot_z(0.3)), [0.0, 0.0, 0.3], atol=1e-12)


def test_servo_action_is_the_clipped_proportional_law():
    """15 action units per metre and 2 per radian (0.5 rad per unit), saturating at 1; the gripper passes through."""
    assert (POSITION_GAIN, ROTATION_SCALE, OPEN, CLOSE) == (15.0, 0.5, -1.0, 1.0)
    action = servo_action(np.array([0.02, -0.5, 0.0]), np.array([0.1, 0.0, -3.0]), CLOSE)
    np.testing.assert_allclose(action, [0.3, -1.0, 0.0, 0.2, 0.0, -1.0, 1.0], atol=1e-12)
    assert action.shape == (7,) and servo_action(np.zeros(3), np.zeros(3), OPEN)[6] == -1.0
