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
q_{t+1+L} - q_{t+L} of the stored proprio, whose first 3 entries are the end-effector position; L is an optional
controller lag in steps) or a shard directory, where each sample gives the multi-step version: the sum of the
actions that were executed between the sample's state and its future state against proprio_future - proprio.
Near an episode's end the renderer pads the chunk by repeating the last action while t + K is clamped to the last
state; the executed count is ``meta.future_timestep - meta.timestep``, so only those actions are summed (samples
without ``future_timestep`` sum the whole chunk; a sample at the last state has nothing executed and is dropped,
and the count of such samples is reported).

Recorded demonstrations versus probes. A scripted demo set can be too poorly excited to decide the gain part of the
check. On the shipped Lift shards the expert barely moves in y: the action covariance has singular values
(39.6, 3.65, 2.16) (condition number 18), corr(a_y, d_y) = 0.51, and the forward fit gives gains (83, 40, 81) on
(x, y, z), anisotropy 2.19 > 2, while the rotation is 1.5 deg. Because the regressor d carries response noise, the
forward fit a ~ M d attenuates a weakly excited axis; the reverse (response) fit d ~ G a + c, M' = G^-1, has its
noise in the dependent variable instead, and overshoots there (y gain 154). The true gain of an axis lies between
the two (the classical errors-in-variables bracket). :func:`assess` therefore reports

- PASS when the forward fit passes every threshold;
- INCONCLUSIVE when it fails only on anisotropy, both fits pass the frame criteria (rotation, off-diagonal energy,
  properness: the frame is verified along the directions the data excites), and the per-axis gain brackets
  [min(M_ii, M'_ii), max(M_ii, M'_ii)] admit a common scale within ``max_anisotropy`` (the data cannot tell a
  scaled identity from a stretched one); the conditioning is printed so a reader sees why;
- FAIL otherwise. A rotation or reflection is never excused: a camera-frame data set fails both fits.

The decisive test of the controller itself is :func:`run_probe` (``scvc verify action-frame --probe Lift``):
random uniform translation commands on the real robosuite env excite every axis (condition number ~1) and pass.
It also reports the fit against world-frame displacements and can rotate the robot base about the world z axis
(``--base-yaw``). Measured here with robosuite 1.4.1: robosuite's OSC_POSE adds the delta to the world-frame
end-effector site position (``controllers/osc.py``, ``set_goal_position(delta, ee_pos)``), so with the base
rotated by 45 deg the world-frame fit stays a scaled identity while the base-frame fit rotates with the base
(3 episodes x 60 steps, seed 0: world 2.7 deg, base 45.2 deg; at yaw 0 both 3.1 deg, gain ~120 for commands in
[-0.5, 0.5]). This contradicts method-notes' "stays the same when the robot base is rotated". For every shipped task the base is unrotated (base frame = world frame), which is why
the probe passes at yaw 0. Either way the actions are camera-independent, which is the invariance Assumption 1 needs.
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


def episode_rows(paths: Iterable[Path], lag: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Per-step (actions[t, :3], proprio[t+1+lag, :3] - proprio[t+lag, :3]) from episode ``.npz`` files.

    ``lag`` (steps) pairs each command with the displacement ``lag`` steps later, for a controller whose response
    trails its command; the last ``lag`` actions of each episode have no such displacement and are not used."""
    from scvc_lightning.sim.episodes import load_episode

    if lag < 0:
        raise ValueError(f"lag must be >= 0 steps, got {lag}")
    acts, disps = [], []
    for path in paths:
        ep = load_episode(Path(path))
        num_steps = ep.actions.shape[0] - lag
        if num_steps < 1:
            raise ValueError(f"{path}: {ep.actions.shape[0]} steps is too short for lag {lag}")
        acts.append(ep.actions[:num_steps, :3])
        disps.append(ep.proprio[1 + lag:1 + lag + num_steps, :3] - ep.proprio[lag:lag + num_steps, :3])
    if not acts:
        raise ValueError("no episode files given")
    return np.concatenate(acts).astype(np.float64), np.concatenate(disps).astype(np.float64)


def executed_steps(meta: dict[str, Any], chunk: int) -> int:
    """How many of a sample's chunk actions ran between its state and its future state (module docstring)."""
    if "future_timestep" not in meta or "timestep" not in meta:
        return chunk
    executed = int(meta["future_timestep"]) - int(meta["timestep"])
    if not 0 <= executed <= chunk:
        raise ValueError(f"sample meta has timestep {meta['timestep']} and future_timestep {meta['future_timestep']}, "
                         f"inconsistent with a chunk of {chunk} actions")
    return executed


def shard_rows(shard_dir: Path, split: str | None = None, notes: list[str] | None = None,
               executed_only: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample (sum of the executed translation actions, proprio_future[:3] - proprio[:3]) from pair shards.

    ``executed_only=False`` sums the whole chunk, padding included (the earlier behaviour, kept for comparison).
    Samples with nothing executed are dropped and counted in ``notes`` (when given)."""
    from scvc_lightning.data.samples import decode_sample
    from scvc_lightning.data.shards import iter_raw_samples, load_index

    index = load_index(Path(shard_dir))
    acts, disps, num_padded, num_dropped = [], [], 0, 0
    for entry in index.entries(split):
        for raw in iter_raw_samples(index.path(entry)):
            s = decode_sample(raw)
            chunk = s["actions"].shape[0]
            steps = executed_steps(s["meta"], chunk) if executed_only else chunk
            num_padded += steps < chunk
            if steps == 0:
                num_dropped += 1
                continue
            acts.append(s["actions"][:steps, :3].astype(np.float64).sum(0))
            disps.append((s["proprio_future"][:3] - s["proprio"][:3]).astype(np.float64))
    if not acts:
        raise ValueError(f"no samples in {shard_dir} (split {split!r})")
    if notes is not None and executed_only:
        notes.append(f"{num_padded} of {len(acts) + num_dropped} samples end within a chunk of the episode end: "
                     f"only their executed actions are summed; {num_dropped} with none executed are dropped")
    return np.stack(acts), np.stack(disps)


def load_rows(paths: Sequence[str | Path], split: str | None = None, lag: int = 0,
              notes: list[str] | None = None) -> tuple[np.ndarray, np.ndarray, str]:
    """Rows from episode files, directories of episodes, or one shard directory; returns (a, d, source kind).

    ``lag`` applies to episode files only (shards store one multi-step displacement per sample)."""
    from scvc_lightning.data.shards import INDEX_NAME

    paths = [Path(p) for p in paths]
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise FileNotFoundError(f"not found: {missing}; pass episode .npz files, an episodes directory or a shard "
                                "directory (with index.json)")
    if len(paths) == 1 and paths[0].is_dir() and (paths[0] / INDEX_NAME).exists():
        if lag:
            raise ValueError("--lag applies to per-step episode files; a shard sample is already a multi-step sum")
        a, d = shard_rows(paths[0], split, notes=notes)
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
    a, d = episode_rows(files, lag=lag)
    return a, d, "episodes"


# ---- the reverse fit, conditioning and the three-way verdict ----------------------------------------------------
def response_fit(actions: np.ndarray, displacements: np.ndarray) -> ActionFrameFit:
    """The reverse fit d ~ G a + c, reported as M' = G^-1 (action units per metre) with the same diagnostics.

    With exact commands and a noisy response this direction is unbiased; it is noisy along weakly excited action
    directions (module docstring)."""
    a, d = _as_rows("actions", actions), _as_rows("displacements", displacements)
    forward = fit_action_frame(a, d)  # validates shapes and rank
    design = np.concatenate([a, np.ones((a.shape[0], 1))], 1)  # (N, 4)
    coef, *_ = np.linalg.lstsq(design, d, rcond=None)
    gain = coef[:3].T  # (3, 3) metres per action unit
    matrix = np.linalg.inv(gain)
    u, sv, vt = np.linalg.svd(matrix)
    rotation = u @ vt
    proper = bool(np.linalg.det(rotation) > 0)
    off = matrix - np.diag(np.diag(matrix))
    residual = d - design @ coef
    d_centered = d - d.mean(0)
    return ActionFrameFit(
        matrix=matrix, intercept=-matrix @ coef[3], rotation=rotation,
        rotation_deg=rotation_angle_deg(rotation) if proper else float("nan"), proper=proper, singular_values=sv,
        off_diagonal_fraction=float((off ** 2).sum() / (matrix ** 2).sum()), axis_correlation=forward.axis_correlation,
        r_squared=float(1.0 - (residual ** 2).sum() / (d_centered ** 2).sum()), num_samples=forward.num_samples)


PASS, FAIL, INCONCLUSIVE = "pass", "fail", "inconclusive"
EXIT_CODES = {PASS: 0, FAIL: 1, INCONCLUSIVE: 3}  # 2 is bad arguments


@dataclass(frozen=True)
class ActionFrameAssessment:
    """Forward and reverse fits, the data's conditioning, and the verdict (module docstring)."""

    forward: ActionFrameFit
    reverse: ActionFrameFit
    action_covariance_singular_values: np.ndarray  # (3,) descending, action units^2
    gain_brackets: np.ndarray  # (3, 2) per-axis [low, high] of the forward and reverse diagonal gains
    verdict: str
    reasons: list[str]

    @property
    def condition_number(self) -> float:
        s = self.action_covariance_singular_values
        return float(s[0] / s[-1]) if s[-1] > 0 else math.inf

    def to_json(self, thresholds: ActionFrameThresholds = ActionFrameThresholds()) -> dict[str, Any]:
        return {"verdict": self.verdict, "reasons": self.reasons, "forward": self.forward.to_json(thresholds),
                "reverse": self.reverse.to_json(thresholds),
                "action_covariance_singular_values": self.action_covariance_singular_values.tolist(),
                "action_covariance_condition_number": self.condition_number,
                "gain_brackets": self.gain_brackets.tolist()}


def _frame_failures(fit: ActionFrameFit, thresholds: ActionFrameThresholds) -> list[str]:
    return [f for f in fit.failures(thresholds) if not f.startswith("anisotropy")]


def assess(actions: np.ndarray, displacements: np.ndarray,
           thresholds: ActionFrameThresholds = ActionFrameThresholds()) -> ActionFrameAssessment:
    """PASS / FAIL / INCONCLUSIVE for recorded data (module docstring); thresholds are never relaxed."""
    forward, reverse = fit_action_frame(actions, displacements), response_fit(actions, displacements)
    a = np.asarray(actions, dtype=np.float64)
    cov_sv = np.linalg.svd(np.cov(a.T), compute_uv=False)
    diag = np.stack([np.diag(forward.matrix), np.diag(reverse.matrix)], 1)  # (3, 2)
    brackets = np.stack([diag.min(1), diag.max(1)], 1)
    if forward.passed(thresholds):
        return ActionFrameAssessment(forward, reverse, cov_sv, brackets, PASS, [])
    reasons = [f"forward fit: {f}" for f in forward.failures(thresholds)]
    frame_problems = _frame_failures(forward, thresholds) + _frame_failures(reverse, thresholds)
    common_scale = bool(brackets[:, 0].min() > 0
                        and brackets[:, 0].max() <= thresholds.max_anisotropy * brackets[:, 1].min())
    if frame_problems or not common_scale:
        if not frame_problems:
            reasons.append(f"the per-axis gain brackets {np.round(brackets, 1).tolist()} admit no common scale "
                           f"within anisotropy {thresholds.max_anisotropy}")
        else:
            reasons += [f"reverse fit: {f}" for f in _frame_failures(reverse, thresholds)]
        return ActionFrameAssessment(forward, reverse, cov_sv, brackets, FAIL, reasons)
    reasons.append(
        f"only the gain fails, the frame is verified by both fits (rotation {forward.rotation_deg:.1f} / "
        f"{reverse.rotation_deg:.1f} deg), and the per-axis gain brackets {np.round(brackets, 1).tolist()} (forward, "
        f"reverse fit) admit a common scale: the data is too poorly excited (action covariance condition number "
        f"{cov_sv[0] / cov_sv[-1]:.1f}, singular values {np.round(cov_sv, 3).tolist()}) to decide the gain; "
        "run the probe (--probe TASK) or add episodes that move along the weak axes")
    return ActionFrameAssessment(forward, reverse, cov_sv, brackets, INCONCLUSIVE, reasons)


def format_assessment(result: ActionFrameAssessment,
                      thresholds: ActionFrameThresholds = ActionFrameThresholds()) -> str:
    lines = ["-- forward fit (the paper's regression of actions onto displacements):",
             format_fit(result.forward, thresholds),
             "-- conditioning and the reverse fit:",
             f"action covariance singular values {np.round(result.action_covariance_singular_values, 4).tolist()} "
             f"(condition number {result.condition_number:.1f}; ~1 for well-excited data)",
             "reverse (response) fit d ~ G a + c, M' = G^-1:  diagonal gains "
             f"{np.round(np.diag(result.reverse.matrix), 1).tolist()}, rotation {result.reverse.rotation_deg:.2f} deg, "
             f"anisotropy {result.reverse.anisotropy:.2f}, off-diagonal {result.reverse.off_diagonal_fraction:.4f}",
             f"per-axis gain brackets [forward, reverse] {np.round(result.gain_brackets, 1).tolist()}"]
    lines += [f"  - {r}" for r in result.reasons]
    lines.append(f"VERDICT: {result.verdict.upper()}")
    return "\n".join(lines)


# ---- the controller probe ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ProbeResult:
    """Random-action probe of the real controller at one robot base yaw."""

    task: str
    base_yaw_deg: float
    base_fit: ActionFrameFit  # actions vs base-frame end-effector displacements
    world_fit: ActionFrameFit  # actions vs world-frame displacements
    actions: np.ndarray  # (N, 3)
    base_displacements: np.ndarray  # (N, 3)

    def frames(self, thresholds: ActionFrameThresholds = ActionFrameThresholds()) -> list[str]:
        """The frames in which the commands are a scaled identity of the displacements."""
        return [name for name, fit in (("base", self.base_fit), ("world", self.world_fit)) if fit.passed(thresholds)]


def _yaw_quaternion(deg: float) -> np.ndarray:
    half = math.radians(deg) / 2.0
    return np.array([math.cos(half), 0.0, 0.0, math.sin(half)])  # w, x, y, z


def _quat_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = p
    w2, x2, y2, z2 = q
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def run_probe(task: str = "Lift", num_episodes: int = 3, num_steps: int = 60, seed: int = 0,
              base_yaws_deg: Sequence[float] = (0.0,), amplitude: float = 0.5) -> list[ProbeResult]:
    """Drive the real robosuite OSC_POSE controller with uniform random translation commands in [-amplitude,
    amplitude]^3 (rotation zero, gripper open) and fit them against the end-effector displacements.

    For each base yaw the robot's root body is rotated about the world z axis in the model (it persists across
    resets), each episode resets with its own seed, and the displacement of each step is measured after a forward
    pass; the base-frame displacement is R_base^T (world displacement)."""
    from scvc_lightning.sim.env import make_env, proprio

    if num_episodes < 1 or num_steps < 4 or not 0 < amplitude <= 1:
        raise ValueError(f"need num_episodes >= 1, num_steps >= 4 and 0 < amplitude <= 1 (robosuite clips at 1); got "
                         f"{num_episodes}, {num_steps}, {amplitude}")
    env = make_env(task, render=False, seed=seed)
    results = []
    try:
        model, data = env.sim.model, env.sim.data
        root = model.body_name2id(env.raw.robots[0].robot_model.root_body)
        original = np.array(model.body_quat[root], dtype=np.float64)
        rng = np.random.default_rng(seed)
        for yaw in base_yaws_deg:
            model.body_quat[root] = _quat_multiply(_yaw_quaternion(float(yaw)), original)
            acts, world = [], []
            for episode in range(num_episodes):
                env.reset(seed + episode)
                before = proprio(env)[:3].astype(np.float64)
                for _ in range(num_steps):
                    action = np.zeros(7)
                    action[:3] = rng.uniform(-amplitude, amplitude, 3)
                    action[6] = -1.0
                    env.step(action)
                    env.sim.forward()
                    after = proprio(env)[:3].astype(np.float64)
                    acts.append(action[:3])
                    world.append(after - before)
                    before = after
            base_rot = np.array(data.body_xmat[root], dtype=np.float64).reshape(3, 3)
            a, w = np.array(acts), np.array(world)
            base = w @ base_rot  # row-wise R^T d
            results.append(ProbeResult(task, float(yaw), fit_action_frame(a, base), fit_action_frame(a, w), a, base))
        model.body_quat[root] = original
    finally:
        env.close()
    return results


def format_probe(result: ProbeResult, thresholds: ActionFrameThresholds = ActionFrameThresholds()) -> str:
    frames = result.frames(thresholds)
    lines = [f"probe: {result.task}, robot base yaw {result.base_yaw_deg:g} deg, {result.base_fit.num_samples} random "
             "OSC_POSE translation commands",
             "-- against base-frame end-effector displacements (Assumption 1):", format_fit(result.base_fit, thresholds),
             "-- against world-frame displacements:", format_fit(result.world_fit, thresholds, "world-frame"),
             "commands are a scaled identity in the " + (" and ".join(frames) + " frame" if frames else "neither frame")]
    if frames == ["world"]:
        lines.append("the controller adds its delta to the world-frame end-effector position (robosuite 1.4 OSC): "
                     "with a rotated base the actions are world-frame, not base-frame")
    return "\n".join(lines)


def format_fit(fit: ActionFrameFit, thresholds: ActionFrameThresholds = ActionFrameThresholds(),
               frame: str = "base-frame") -> str:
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
    lines.append(f"PASS: actions are a scaled identity of {frame} displacements" if not failures
                 else "FAIL: " + "; ".join(failures))
    return "\n".join(lines)
