"""Assumption 1 (action coordinate convention), checked against data: are stored actions base-frame deltas?

A least-squares fit relating the translation part of the stored actions to base-frame end-effector
displacements recovers a scaled identity when actions are OSC_POSE deltas in the robot base frame (method-notes:
~86 x I, about 1 cm per unit action per 50 ms step). Actions re-expressed in a camera frame give M ~ s R_cam with
R_cam the camera's rotation, which the checks below catch.

The fit is a ~ M d + c (actions regressed onto displacements, as the paper states it; c absorbs a constant
drift). The OSC response to one command spreads over about two control steps, and contacts and clipping add
response noise to d; regressing a on d attenuates the gain of an axis whose displacement is dominated by that noise
(errors in the regressor). So the check needs data that moves the arm along all three axes. The scripted Lift
demos barely drive y: on four of them the y correlation is 0.33 and the fit fails (rotation 13.5 deg, anisotropy
5.2). Random-action probe episodes on the same env pass: rotation 1.7 deg, off-diagonal 0.02, scale ~118 for
uniform actions in [-0.5, 0.5]. The same probes with actions rotated into an agentview-like frame fail at
96.8 deg. The sim test in tests/verify/test_action_frame.py reproduces both probe results.

Thresholds (:class:`ActionFrameThresholds`, defaults chosen well inside the gap between the two cases):
- polar rotation angle of M (M = R P, R the closest rotation) <= 10 degrees; a camera frame is tens of degrees off,
- off-diagonal energy fraction sum_{i != j} M_ij^2 / sum M_ij^2 <= 0.05 (a 10 degree rotation about one axis
  alone gives ~0.03),
- anisotropy (largest / smallest singular value of M) <= 2 (a "scaled" identity, one gain per axis),
- R proper (det > 0): a reflection is never a base-frame convention.

The per-axis correlation corr(a_i, d_i) is printed as a diagnostic of the data, not of the frame: below 0.5 the
axis is weakly excited (or dominated by contacts) and the fit along it is less reliable, which is reported as a
warning.

Inputs: episode ``.npz`` files (:mod:`scvc_lightning.sim.episodes`: per step t, action a_t and the displacement
q_{t+1} - q_t of the stored proprio, whose first 3 entries are the end-effector position) or a shard directory,
where each sample gives the K-step version: the sum of the chunk's first K translation actions against
proprio_future - proprio. Near an episode's end the renderer pads the chunk by repeating the last action while
t + K is clamped to the last state, so the K-step fit carries a small gain error there; it still tests the frame
(rotation, off-diagonal energy), which is what Assumption 1 is about.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np


@dataclass(frozen=True)
class ActionFrameThresholds:
    """Pass criteria for :func:`fit_action_frame` (module docstring)."""

    max_rotation_deg: float = 10.0
    max_off_diagonal_fraction: float = 0.05
    max_anisotropy: float = 2.0
    min_axis_correlation: float = 0.5  # below it: a warning about the data, not a failure


@dataclass(frozen=True)
class ActionFrameFit:
    """The fitted map a ~ M d + c and its diagnostics."""

    matrix: np.ndarray  # (3, 3) M, action units per metre of displacement
    intercept: np.ndarray  # (3,) c, action units
    rotation: np.ndarray  # (3, 3) polar factor R of M = R P
    rotation_deg: float  # angle of R (degrees); NaN when R is improper
    proper: bool  # det R > 0
    singular_values: np.ndarray  # (3,) of M, descending
    off_diagonal_fraction: float
    axis_correlation: np.ndarray  # (3,) corr(a_i, d_i)
    r_squared: float  # fraction of action variance the fit explains
    num_samples: int

    @property
    def scale(self) -> float:
        """Mean singular value: the gain of the scaled identity (action units per metre)."""
        return float(self.singular_values.mean())

    @property
    def anisotropy(self) -> float:
        return float(self.singular_values[0] / self.singular_values[-1]) if self.singular_values[-1] > 0 else math.inf

    def failures(self, thresholds: ActionFrameThresholds = ActionFrameThresholds()) -> list[str]:
        """Human-readable reasons the fit is not a base-frame scaled identity; empty when it passes."""
        t, out = thresholds, []
        if not self.proper:
            out.append("the fitted map contains a reflection (det R < 0): actions are not base-frame deltas")
        elif not self.rotation_deg <= t.max_rotation_deg:
            out.append(f"polar rotation {self.rotation_deg:.1f} deg > {t.max_rotation_deg} deg: actions look "
                       "expressed in a rotated (e.g. camera) frame")
        if not self.off_diagonal_fraction <= t.max_off_diagonal_fraction:
            out.append(f"off-diagonal energy fraction {self.off_diagonal_fraction:.3f} > {t.max_off_diagonal_fraction}")
        if not self.anisotropy <= t.max_anisotropy:
            out.append(f"anisotropy (max/min singular value) {self.anisotropy:.2f} > {t.max_anisotropy}")
        return out

    def warnings(self, thresholds: ActionFrameThresholds = ActionFrameThresholds()) -> list[str]:
        """Data-quality notes that do not fail the check (weakly excited axes)."""
        low = [i for i, c in enumerate(self.axis_correlation) if not c >= thresholds.min_axis_correlation]
        if not low:
            return []
        return [f"per-axis correlation below {thresholds.min_axis_correlation} on axes {low} "
                f"({np.round(self.axis_correlation, 3).tolist()}): either those axes are weakly excited (the fit "
                "along them is then less reliable; add episodes that move along them) or the actions are in another "
                "frame (see the rotation angle)"]

    def passed(self, thresholds: ActionFrameThresholds = ActionFrameThresholds()) -> bool:
        return not self.failures(thresholds)

    def to_json(self, thresholds: ActionFrameThresholds = ActionFrameThresholds()) -> dict[str, Any]:
        return {
            "matrix": self.matrix.tolist(), "intercept": self.intercept.tolist(), "rotation": self.rotation.tolist(),
            "rotation_deg": self.rotation_deg, "proper": self.proper, "scale": self.scale,
            "singular_values": self.singular_values.tolist(), "anisotropy": self.anisotropy,
            "off_diagonal_fraction": self.off_diagonal_fraction, "axis_correlation": self.axis_correlation.tolist(),
            "r_squared": self.r_squared, "num_samples": self.num_samples,
            "passed": self.passed(thresholds), "failures": self.failures(thresholds),
            "warnings": self.warnings(thresholds),
        }


def _as_rows(name: str, x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3) translations, got shape {x.shape}; pass actions[..., :3]")
    if not np.isfinite(x).all():
        raise ValueError(f"{name} contains non-finite values")
    return x


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """Angle of a rotation matrix, arccos((tr R - 1) / 2), in degrees."""
    return math.degrees(math.acos(float(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0))))


def fit_action_frame(actions: np.ndarray, displacements: np.ndarray) -> ActionFrameFit:
    """Least-squares fit ``actions ~ displacements @ M.T + c`` over N >= 10 rows of (N, 3) arrays."""
    a, d = _as_rows("actions", actions), _as_rows("displacements", displacements)
    if a.shape[0] != d.shape[0]:
        raise ValueError(f"actions have {a.shape[0]} rows but displacements {d.shape[0]}; pair them per step")
    if a.shape[0] < 10:
        raise ValueError(f"need at least 10 (action, displacement) rows for a 3x3 fit, got {a.shape[0]}")
    d_centered, a_centered = d - d.mean(0), a - a.mean(0)
    for name, x in (("actions", a_centered), ("displacements", d_centered)):
        if np.linalg.matrix_rank(x) < 3:
            raise ValueError(f"the {name} do not span 3 dimensions (the arm moved along fewer axes); "
                             "use more or more varied episodes")
    design = np.concatenate([d, np.ones((d.shape[0], 1))], 1)  # (N, 4)
    coef, *_ = np.linalg.lstsq(design, a, rcond=None)  # (4, 3)
    matrix, intercept = coef[:3].T, coef[3]
    u, s, vt = np.linalg.svd(matrix)
    rotation = u @ vt
    proper = bool(np.linalg.det(rotation) > 0)
    residual = a - design @ coef
    total = (a_centered ** 2).sum()
    corr = (a_centered * d_centered).sum(0) / np.sqrt((a_centered ** 2).sum(0) * (d_centered ** 2).sum(0))
    off = matrix - np.diag(np.diag(matrix))
    return ActionFrameFit(
        matrix=matrix, intercept=intercept, rotation=rotation,
        rotation_deg=rotation_angle_deg(rotation) if proper else float("nan"), proper=proper,
        singular_values=s, off_diagonal_fraction=float((off ** 2).sum() / (matrix ** 2).sum()),
        axis_correlation=corr, r_squared=float(1.0 - (residual ** 2).sum() / total) if total > 0 else float("nan"),
        num_samples=int(a.shape[0]),
    )


def episode_rows(paths: Iterable[Path]) -> tuple[np.ndarray, np.ndarray]:
    """Per-step (actions[:, :3], proprio[t+1, :3] - proprio[t, :3]) from episode ``.npz`` files."""
    from scvc_lightning.sim.episodes import load_episode

    acts, disps = [], []
    for path in paths:
        ep = load_episode(Path(path))
        acts.append(ep.actions[:, :3])
        disps.append(ep.proprio[1:, :3] - ep.proprio[:-1, :3])
    if not acts:
        raise ValueError("no episode files given")
    return np.concatenate(acts), np.concatenate(disps)


def shard_rows(shard_dir: Path, split: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample (sum of the chunk's translation actions, proprio_future[:3] - proprio[:3]) from pair shards."""
    from scvc_lightning.data.samples import decode_sample
    from scvc_lightning.data.shards import iter_raw_samples, load_index

    index = load_index(Path(shard_dir))
    acts, disps = [], []
    for entry in index.entries(split):
        for raw in iter_raw_samples(index.path(entry)):
            s = decode_sample(raw)
            acts.append(s["actions"][:, :3].astype(np.float64).sum(0))
            disps.append((s["proprio_future"][:3] - s["proprio"][:3]).astype(np.float64))
    if not acts:
        raise ValueError(f"no samples in {shard_dir} (split {split!r})")
    return np.stack(acts), np.stack(disps)


def load_rows(paths: Sequence[str | Path], split: str | None = None) -> tuple[np.ndarray, np.ndarray, str]:
    """Rows from episode files, directories of episodes, or one shard directory; returns (a, d, source kind)."""
    from scvc_lightning.data.shards import INDEX_NAME

    paths = [Path(p) for p in paths]
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise FileNotFoundError(f"not found: {missing}; pass episode .npz files, an episodes directory or a shard "
                                "directory (with index.json)")
    if len(paths) == 1 and paths[0].is_dir() and (paths[0] / INDEX_NAME).exists():
        a, d = shard_rows(paths[0], split)
        return a, d, "shards"
    files: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = sorted(p.glob("*.npz"))
            if not found:
                raise ValueError(f"{p} holds neither index.json (shards) nor .npz episode files")
            files += found
        elif p.suffix == ".npz":
            files.append(p)
        else:
            raise ValueError(f"{p}: expected an episode .npz file or a directory, got a {p.suffix or 'plain'} file")
    a, d = episode_rows(files)
    return a, d, "episodes"


def format_fit(fit: ActionFrameFit, thresholds: ActionFrameThresholds = ActionFrameThresholds()) -> str:
    lines = [f"least-squares fit a ~ M d + c over {fit.num_samples} rows (R^2 = {fit.r_squared:.4f}), "
             "M in action units per metre ="]
    lines += ["  [" + "  ".join(f"{v:10.3f}" for v in row) + "]" for row in fit.matrix]
    lines += [
        f"intercept c              {np.round(fit.intercept, 4).tolist()}",
        f"scale (mean sing. value) {fit.scale:.3f}   anisotropy {fit.anisotropy:.3f} (<= {thresholds.max_anisotropy})",
        f"polar rotation angle     {fit.rotation_deg:.3f} deg (<= {thresholds.max_rotation_deg})"
        + ("" if fit.proper else "  IMPROPER (reflection)"),
        f"off-diagonal energy      {fit.off_diagonal_fraction:.4f} (<= {thresholds.max_off_diagonal_fraction})",
        f"per-axis correlation     {np.round(fit.axis_correlation, 4).tolist()} (diagnostic)",
    ]
    lines += [f"warning: {w}" for w in fit.warnings(thresholds)]
    failures = fit.failures(thresholds)
    lines.append("PASS: actions are a scaled identity of base-frame displacements" if not failures
                 else "FAIL: " + "; ".join(failures))
    return "\n".join(lines)
