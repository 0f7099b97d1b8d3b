"""The LIBERO-Plus camera transform against the official test vectors (tests/reference_data/liberoplus)."""

import csv
import re

import numpy as np
import pytest
from liberoplus_data import CAMERA_POSE_VECTORS

from scvc_lightning.cameras import CameraParams, perturbed_pose, quat_to_matrix, wrap_degrees

NAME = re.compile(r"_view_(\d+)_(\d+)_(\d+)_(\d+)_(\d+)_initstate_(\d+)$")


def load_vectors():
    with open(CAMERA_POSE_VECTORS) as f:
        return list(csv.DictReader(f))


def test_transform_matches_the_official_vectors():
    rows = load_vectors()
    assert len(rows) == 48
    families = set()
    for row in rows:
        h, v, s, er, ev, _ = (int(x) for x in NAME.search(row["raw_name"]).groups())
        params = CameraParams(wrap_degrees(h), wrap_degrees(v), s, wrap_degrees(er), wrap_degrees(ev))
        families.add((params.elevation != 0, params.scale != 100, params.endpoint_yaw != 0))
        p0 = [float(row[f"canon_pos_{a}"]) for a in "xyz"]
        q0 = [float(row[f"canon_quat_{a}"]) for a in "wxyz"]
        p, q = perturbed_pose(p0, q0, params)
        p_ref = np.array([float(row[f"pos_{a}"]) for a in "xyz"])
        q_ref = np.array([float(row[f"quat_{a}"]) for a in "wxyz"])
        assert np.abs(p - p_ref).max() < 2e-4, row["raw_name"]
        assert min(np.abs(q - q_ref).max(), np.abs(q + q_ref).max()) < 2e-4, row["raw_name"]
    assert len(families) == 4  # azimuth-only, elevation, dolly, endpoint all exercised


def test_exact_maths_rotates_about_the_pivot():
    p0, q0 = np.array([0.65861, 0.0, 1.61035]), np.array([0.63802, 0.30485, 0.30485, 0.63802])
    p, q = perturbed_pose(p0, q0, CameraParams(azimuth=90), round_decimals=None)
    assert np.allclose(p, [0.0, 0.65861, 1.61035])
    # the optical axis (-Z of the camera) rotates with the orbit
    axis0 = -quat_to_matrix(q0)[:, 2]
    axis = -quat_to_matrix(q)[:, 2]
    assert np.allclose(axis, [-axis0[1], axis0[0], axis0[2]], atol=1e-4)
    p, _ = perturbed_pose(p0, q0, CameraParams(scale=150), round_decimals=None)
    assert np.allclose(p - [0, 0, 0.8], 1.5 * (p0 - [0, 0, 0.8]))


def test_wrap_and_validation():
    assert wrap_degrees(350) == -10 and wrap_degrees(180) == 180 and wrap_degrees(181) == -179
    with pytest.raises(ValueError, match="scale is a distance in percent"):
        CameraParams(scale=0)
    with pytest.raises(ValueError, match="a camera is 5 numbers"):
        CameraParams.from_sequence([1, 2])
