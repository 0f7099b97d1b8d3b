"""Interval estimates for closed-loop success (paper Sec. V-C and Table II).

Two estimators, both pure numpy:

* :func:`wilson_interval` -- the Wilson score interval for a binomial proportion, used for per-task, per-bucket
  and masking-audit success rates (Fig. 3: "error bars are Wilson 95% CIs").
* :func:`paired_task_bootstrap` -- the paired task bootstrap behind every Delta in Table II: tasks are resampled
  with replacement, both arms with the same indices, and the mean method-minus-control difference is recomputed;
  the interval is the percentile interval of those resampled differences.
* :func:`hierarchical_bootstrap` -- the paired bootstrap of a seeds x cells x trials experiment (issue 19): it
  resamples training seeds, cells and initial states, so the interval carries every source of noise.

Deltas come out in the units of the inputs: pass task success rates in percent to get percentage points.
"""

from __future__ import annotations

from dataclasses import dataclass
from statistics import NormalDist
from typing import Hashable, Sequence

import numpy as np

# Rows of resampled indices drawn at once are capped so that one chunk holds at most this many int64 indices
# (4 MB, cache-friendly and measured no slower than larger chunks): 10,000 resamples of 1,599 tasks would
# otherwise need a 128 MB index array plus as much again for the gathered values.
MAX_CHUNK_ELEMENTS = 500_000


def _check_confidence(confidence: float) -> float:
    confidence = float(confidence)
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie strictly between 0 and 1 (e.g. 0.95), got {confidence!r}")
    return confidence


def normal_quantile(confidence: float) -> float:
    """Two-sided standard normal critical value z with P(|Z| <= z) = ``confidence`` (1.959964 for 0.95)."""
    return NormalDist().inv_cdf(0.5 + _check_confidence(confidence) / 2.0)


def _as_counts(values, name: str) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite counts, got {values!r}")
    if np.any(array != np.round(array)):
        raise ValueError(f"{name} must be whole numbers of episodes, got {values!r}")
    return array


def wilson_interval(successes, trials, confidence: float = 0.95):
    """Wilson score interval for ``successes`` out of ``trials`` Bernoulli trials (Wilson, 1927).

    The interval solves ``(p_hat - p)^2 = z^2 p (1 - p) / n`` for p; in closed form
    ``(p_hat + z^2/2n  +-  z sqrt(p_hat (1 - p_hat)/n + z^2/4n^2)) / (1 + z^2/n)``. At 0 successes the lower bound
    is exactly 0 and at ``trials`` successes the upper bound is exactly 1 (the closed form only reaches them up to
    rounding). Proportions, not percent. Scalars give floats; array-likes broadcast and give arrays.
    """
    z = normal_quantile(confidence)
    k = _as_counts(successes, "successes")
    n = _as_counts(trials, "trials")
    k, n = np.broadcast_arrays(k, n)
    if np.any(n < 1):
        raise ValueError(f"trials must be >= 1 (a rate needs at least one episode), got {trials!r}")
    if np.any((k < 0) | (k > n)):
        raise ValueError(f"successes must lie in [0, trials], got successes={successes!r}, trials={trials!r}")

    p_hat = k / n
    z2_n = z * z / n
    centre = (p_hat + z2_n / 2.0) / (1.0 + z2_n)
    half_width = (z / (1.0 + z2_n)) * np.sqrt(p_hat * (1.0 - p_hat) / n + z2_n / (4.0 * n))
    low = np.where(k == 0, 0.0, np.clip(centre - half_width, 0.0, 1.0))
    high = np.where(k == n, 1.0, np.clip(centre + half_width, 0.0, 1.0))
    if low.ndim == 0:
        return float(low), float(high)
    return low, high


@dataclass(frozen=True)
class BootstrapResult:
    """Outcome of :func:`paired_task_bootstrap`, in the units of its inputs."""

    delta: float  # observed mean(method) - mean(control) over the N tasks
    low: float  # lower percentile bound of the resampled deltas
    high: float  # upper percentile bound
    confidence: float
    control_mean: float
    method_mean: float
    standard_error: float  # standard deviation of the resampled deltas
    num_tasks: int
    num_resamples: int
    seed: int
    num_trial_groups: int = 1  # sets of cells sharing their initial states (1: shared, num cells: per cell)

    @property
    def excludes_zero(self) -> bool:
        """True when the interval lies entirely on one side of zero (a CI-separated effect)."""
        return self.low > 0.0 or self.high < 0.0


def _as_task_rates(values, name: str) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    if array.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array of per-task success rates, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        bad = np.flatnonzero(~np.isfinite(array))[:5].tolist()
        raise ValueError(f"{name} has non-finite task rates at indices {bad}; every task needs a measured rate")
    return array


def bootstrap_mean_deltas(
    differences, num_resamples: int = 10_000, seed: int = 0, chunk_rows: int | None = None
) -> np.ndarray:
    """Bootstrap distribution (num_resamples,) of the mean of ``differences`` (N,) under resampling with replacement.

    Resample r draws N indices uniformly from [0, N) with ``numpy.random.default_rng(seed)``, in order; the result
    does not depend on ``chunk_rows`` (rows drawn per batch, default: as many as fit in ``MAX_CHUNK_ELEMENTS``),
    which only bounds memory.
    """
    d = _as_task_rates(differences, "differences")
    num_tasks = d.shape[0]
    if num_tasks == 0:
        raise ValueError("differences is empty: a bootstrap needs at least one task")
    num_resamples = int(num_resamples)
    if num_resamples < 1:
        raise ValueError(f"num_resamples must be >= 1, got {num_resamples!r}")
    if chunk_rows is None:
        chunk_rows = max(1, MAX_CHUNK_ELEMENTS // num_tasks)
    if chunk_rows < 1:
        raise ValueError(f"chunk_rows must be >= 1, got {chunk_rows!r}")

    rng = np.random.default_rng(seed)
    deltas = np.empty(num_resamples)
    for start in range(0, num_resamples, chunk_rows):
        rows = min(chunk_rows, num_resamples - start)
        idx = rng.integers(0, num_tasks, size=(rows, num_tasks))  # (rows, N)
        deltas[start : start + rows] = d[idx].mean(axis=1)
    return deltas


def paired_task_bootstrap(
    control,
    method,
    num_resamples: int = 10_000,
    seed: int = 0,
    confidence: float = 0.95,
) -> BootstrapResult:
    """Paired task bootstrap of mean(method) - mean(control) with a percentile interval (paper Table II).

    ``control`` and ``method`` are (N,) per-task success rates, aligned so that index i is the same task in both
    arms. Each resample draws N task indices with replacement and applies them to both arms together, so
    task difficulty cancels in the difference; the interval is the (1 - confidence)/2 and (1 + confidence)/2
    quantiles (numpy's default linear interpolation) of the resampled differences.
    """
    confidence = _check_confidence(confidence)
    c = _as_task_rates(control, "control")
    m = _as_task_rates(method, "method")
    if c.shape != m.shape:
        raise ValueError(
            f"control and method must be paired per task (same length), got {c.shape[0]} and {m.shape[0]} tasks"
        )
    deltas = bootstrap_mean_deltas(m - c, num_resamples=num_resamples, seed=seed)
    alpha = 1.0 - confidence
    low, high = np.quantile(deltas, [alpha / 2.0, 1.0 - alpha / 2.0])
    return BootstrapResult(
        delta=float(m.mean() - c.mean()),
        low=float(low),
        high=float(high),
        confidence=confidence,
        control_mean=float(c.mean()),
        method_mean=float(m.mean()),
        standard_error=float(deltas.std()),
        num_tasks=int(c.shape[0]),
        num_resamples=int(num_resamples),
        seed=int(seed),
    )


# ----------------------------------------------------------------------------------------------------------------
# The paired hierarchical bootstrap of a seeds x cells x trials experiment


@dataclass(frozen=True)
class HierarchicalResult:
    """Outcome of :func:`hierarchical_bootstrap`, in the units of its inputs (pass success as 0/1 times 100 for
    percentage points). ``levels`` names what was resampled."""

    delta: float
    low: float
    high: float
    confidence: float
    standard_error: float
    num_seeds: int
    num_cells: tuple[int, ...]
    num_trials: int
    shared_trials: bool
    levels: tuple[str, ...]
    num_resamples: int
    seed: int
    num_trial_groups: int = 1  # sets of cells sharing their initial states (1: shared, num cells: per cell)

    @property
    def excludes_zero(self) -> bool:
        return self.low > 0.0 or self.high < 0.0


LEVELS = ("seeds", "cells", "trials")


def _counts(rng: np.random.Generator, num_resamples: int, n: int, shape: tuple[int, ...] = ()) -> np.ndarray:
    """Resampling counts: (R, *shape, n) multinomial(n, uniform) draws (how often each index was drawn)."""
    return rng.multinomial(n, np.full(n, 1.0 / n), size=(num_resamples, *shape)).astype(np.float64)


def hierarchical_bootstrap(differences, weights=None, *, shared_trials: bool | None = None,
                           trial_groups: Sequence[Sequence[Hashable]] | None = None, num_resamples: int = 10_000,
                           seed: int = 0, confidence: float = 0.95, levels: tuple[str, ...] = LEVELS,
                           seed_correction: bool = True) -> HierarchicalResult:
    """Paired hierarchical bootstrap of ``sum_b w_b mean(D_b)`` for a crossed seeds x cells x trials design.

    ``differences``: one array per bucket b, (S, C_b, K): method minus control outcome of trial k of cell c for
    training seed s. The arms are paired by seed (seed s of both arms shares data order, noise and initialisation),
    by cell and by initial state. ``weights`` (one per bucket, default 1) form the contrast, e.g. (1, -1) for
    extrapolation minus in-distribution. Each resample draws, with replacement:

    * ``seeds``: S of the S training seeds, the same draw for every bucket (a seed is one training run of each arm);
    * ``cells``: C_b of each bucket's cells, independently per bucket;
    * ``trials``: K of the K trials, once for every cell when ``shared_trials`` (trial k starts from the same
      initial state in every cell: the default robosuite evaluation), else independently per cell (initial states
      per cell). ``trial_groups`` (one sequence of labels per bucket, one label per cell) states it in between:
      cells with the same label, in any bucket, share their initial states and one trial draw (LIBERO-Plus camera
      tasks use their base task's initial states: the label is the base task). Either way this carries the
      binomial trial noise.

    Leaving a level out of ``levels`` holds it fixed. The statistic of a resample is the weighted sum of each
    bucket's mean over its resampled (seed, cell, trial) triples, computed from resampling counts in one einsum.
    ``seed_correction`` inflates the seed level's spread by sqrt(S / (S - 1)): the plug-in variance of S values is
    (S - 1) / S of the unbiased one, which matters at S = 3 (the coverage check in tests/test_stats.py). The
    interval is the percentile interval of the resampled statistics around the observed one.
    """
    confidence = _check_confidence(confidence)
    arrays = [np.asarray(d, dtype=np.float64) for d in differences]
    if not arrays or any(a.ndim != 3 for a in arrays):
        raise ValueError("differences must be one or more (seeds, cells, trials) arrays")
    num_seeds, num_trials = arrays[0].shape[0], arrays[0].shape[2]
    if any(a.shape[0] != num_seeds or a.shape[2] != num_trials for a in arrays):
        raise ValueError(f"every bucket needs the same seeds and trials, got shapes {[a.shape for a in arrays]}")
    if any(a.shape[1] < 1 for a in arrays) or not np.all([np.isfinite(a).all() for a in arrays]):
        raise ValueError("every bucket needs at least one cell, and every outcome must be finite")
    weights = np.ones(len(arrays)) if weights is None else np.asarray(weights, dtype=np.float64)
    if weights.shape != (len(arrays),):
        raise ValueError(f"weights must have one entry per bucket ({len(arrays)}), got {weights.shape}")
    unknown = set(levels) - set(LEVELS)
    if unknown:
        raise ValueError(f"levels must be drawn from {LEVELS}, got {sorted(unknown)}")
    rng = np.random.default_rng(seed)
    observed = float(sum(w * a.mean() for w, a in zip(weights, arrays)))
    if "seeds" in levels:
        seed_w = _counts(rng, num_resamples, num_seeds) / num_seeds  # (R, S)
        if seed_correction and num_seeds > 1:  # deviations from uniform weights, inflated
            seed_w = 1.0 / num_seeds + (seed_w - 1.0 / num_seeds) * np.sqrt(num_seeds / (num_seeds - 1))
    else:
        seed_w = np.full((num_resamples, num_seeds), 1.0 / num_seeds)
    if trial_groups is None:
        if shared_trials is None:
            raise ValueError("say how initial states are shared: shared_trials=True/False or trial_groups")
        trial_groups = ([[0] * a.shape[1] for a in arrays] if shared_trials else
                        [[(b, c) for c in range(a.shape[1])] for b, a in enumerate(arrays)])
    elif shared_trials is not None:
        raise ValueError("give shared_trials or trial_groups, not both")
    if len(trial_groups) != len(arrays) or any(len(g) != a.shape[1] for g, a in zip(trial_groups, arrays)):
        raise ValueError(f"trial_groups needs one label per cell of each bucket {[a.shape[1] for a in arrays]}, got "
                         f"{[len(g) for g in trial_groups]}")
    labels: dict[Hashable, int] = {}
    group_index = [np.array([labels.setdefault(g, len(labels)) for g in groups]) for groups in trial_groups]
    group_w = (_counts(rng, num_resamples, num_trials, (len(labels),)) / num_trials if "trials" in levels
               else np.full((num_resamples, len(labels), num_trials), 1.0 / num_trials))  # (R, G, K)
    stats = np.zeros(num_resamples)
    for w, a, index in zip(weights, arrays, group_index):
        num_cells = a.shape[1]
        cell_w = (_counts(rng, num_resamples, num_cells) / num_cells if "cells" in levels
                  else np.full((num_resamples, num_cells), 1.0 / num_cells))
        if len(labels) == 1:
            stats += w * np.einsum("rs,rc,rk,sck->r", seed_w, cell_w, group_w[:, 0], a, optimize=True)
        else:
            stats += w * np.einsum("rs,rc,rck,sck->r", seed_w, cell_w, group_w[:, index], a, optimize=True)
    alpha = 1.0 - confidence
    low, high = np.quantile(stats, [alpha / 2.0, 1.0 - alpha / 2.0])
    return HierarchicalResult(delta=observed, low=float(low), high=float(high), confidence=confidence,
                              standard_error=float(stats.std()), num_seeds=num_seeds,
                              num_cells=tuple(a.shape[1] for a in arrays), num_trials=num_trials,
                              shared_trials=len(labels) == 1, levels=tuple(levels),
                              num_resamples=int(num_resamples), seed=int(seed), num_trial_groups=len(labels))


__all__ = [
    "BootstrapResult",
    "HierarchicalResult",
    "LEVELS",
    "MAX_CHUNK_ELEMENTS",
    "bootstrap_mean_deltas",
    "hierarchical_bootstrap",
    "normal_quantile",
    "paired_task_bootstrap",
    "wilson_interval",
]
