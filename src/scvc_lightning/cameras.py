"""LIBERO-Plus camera parameters and the pose transform that places a perturbed camera.

The transform is the one the LIBERO-Plus camera track applies to the third-person ``agentview`` camera
(docs: ``camera-geometry.md``): elevation about the pivot c, azimuth orbit about the world z axis, dolly along
(p - c), then in-place endpoint yaw and pitch. Positions in metres, MuJoCo quaternions (w, x, y, z).
This module is pure numpy: the simulator package, the protocol and the evaluation all import it.
"""

from __future__ import annotations

import math
from dataclasses import astuple, dataclass

import numpy as np

PIVOT = np.array([0.0, 0.0, 0.8])  # the hard-coded world point of the LIBERO-Plus camera code


@dataclass(frozen=True)
class CameraParams:
    """One LIBERO-Plus camera condition: degrees for angles, percent for ``scale`` (100 = nominal distance)."""

    azimuth: float = 0.0
    elevation: float = 0.0
    scale: float = 100.0
    endpoint_yaw: float = 0.0
    endpoint_pitch: float = 0.0

    def __post_init__(self) -> None:
        for name, value in zip(("azimuth", "elevation", "scale", "endpoint_yaw", "endpoint_pitch"), astuple(self)):
            if not math.isfinite(value):
                raise ValueError(f"CameraParams.{name} must be finite, got {value!r}")
        if self.scale <= 0:
            raise ValueError(f"CameraParams.scale is a distance in percent and must be > 0, got {self.scale!r}")

    @classmethod
    def from_sequence(cls, values) -> "CameraParams":
        values = [float(v) for v in values]
        if len(values) != 5:
            raise ValueError(
                "a camera is 5 numbers [azimuth, elevation, scale, endpoint_yaw, endpoint_pitch], "
                f"got {len(values)}: {values!r}"
            )
        return cls(*values)

    def as_list(self) -> list[float]:
        return [float(v) for v in astuple(self)]

    @property
    def is_nominal(self) -> bool:
        return self == CameraParams()


NOMINAL = CameraParams()
NOMINAL_BUCKET = "nominal"  # the evaluation bucket of the NOMINAL camera (in-distribution competence)


def wrap_degrees(angle: float) -> float:
    """Map an angle written modulo 360 (as in LIBERO-Plus task names) to (-180, 180]."""
    a = float(angle) % 360.0
    return a - 360.0 if a > 180.0 else a


def quat_axis_angle(axis: str, degrees: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a right-handed rotation by ``degrees`` about world axis 'x', 'y' or 'z'."""
    half = math.radians(degrees) / 2.0
    q = np.zeros(4)
    q[0] = math.cos(half)
    q[1 + "xyz".index(axis)] = math.sin(half)
    return q


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _rotation_matrix(q: np.ndarray) -> np.ndarray:
    """The rotation matrix of a unit (w, x, y, z) quaternion in the w^2 + x^2 - y^2 - z^2 form the benchmark's
    rotation library evaluates, so that rotated positions agree with it to the last bit before rounding."""
    w, x, y, z = (float(v) for v in q)
    return np.array([
        [x * x - y * y - z * z + w * w, 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), -x * x + y * y - z * z + w * w, 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), -x * x - y * y + z * z + w * w],
    ])


def _unit(q: np.ndarray) -> np.ndarray:
    return q / math.sqrt(sum(float(v) * float(v) for v in q))


def benchmark_degrees(angle: float) -> float:
    """An angle as the benchmark uses it: the integer written in the task name, i.e. modulo 360 in [0, 360).

    R(350) and R(-10) are the same rotation but opposite quaternions; using the written value keeps even the
    quaternion's sign equal to the benchmark's.
    """
    return float(angle) % 360.0


def perturbed_pose(
    p0, q0, params: CameraParams, pivot=PIVOT, round_decimals: int | None = 4
) -> tuple[np.ndarray, np.ndarray]:
    """Place a camera with canonical pose (p0, q0) under ``params`` (camera-geometry.md, steps 1-5).

    ``round_decimals=4`` reproduces the benchmark exactly (all 1,599 official camera tasks, every scene type, to
    1e-9; ``tests/sim/liberoplus/test_liberoplus_camera_exactness.py``): like it, every step starts from the unit quaternion
    of the previous (rounded) one, angles are taken modulo 360 as written in task names, and every component is
    rounded with Python's ``round()`` (correctly rounded, half to even) after each step. ``None`` gives exact
    maths. Returns (position (3,), unit quaternion (4,) in (w, x, y, z)), the quaternion MuJoCo compiles.
    """
    p = np.asarray(p0, dtype=float).copy()
    q = np.asarray(q0, dtype=float).copy()
    c = np.asarray(pivot, dtype=float)

    def rnd(v):
        return np.array([round(float(x), round_decimals) for x in v]) if round_decimals is not None else v

    def turn(axis, deg, q):
        return rnd(quat_mul(quat_axis_angle(axis, deg), _unit(q)))

    def move(axis, deg, p, about):
        return rnd(about + _rotation_matrix(quat_axis_angle(axis, deg)) @ (p - about))

    if params.elevation != 0:
        deg = -benchmark_degrees(params.elevation)
        p, q = move("y", deg, p, c), turn("y", deg, q)
    deg = benchmark_degrees(params.azimuth)
    p, q = move("z", deg, p, np.zeros(3)), turn("z", deg, q)
    if params.scale != 100:
        p = rnd(c + (p - c) * (params.scale / 100.0))
    if params.endpoint_yaw != 0:
        q = turn("z", benchmark_degrees(params.endpoint_yaw), q)
    if params.endpoint_pitch != 0:
        q = turn("y", -benchmark_degrees(params.endpoint_pitch), q)
    return p, _unit(q)
