"""Interval estimates for closed-loop success (paper Sec. V-C and Table II).

Two estimators, both pure numpy:

* :func:`wilson_interval` -- the Wilson score interval for a binomial proportion, used for per-task, per-bucket
  and masking-audit success rates (Fig. 3: "error bars are Wilson 95% CIs").
* :func:`paired_task_bootstrap` -- the paired task bootstrap behind every Delta in Table II: tasks are resampled
  with replacement, both arms with the same indices, and the mean method-minus-control difference is recomputed;
  the interval is the percentile interval of those resampled differences.

Deltas come out in the units of the inputs: pass task success rates in percent to get percentage points.
"""

from __future__ import annotations

from dataclasses import dataclass
from statistics import NormalDist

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


__all__ = [
    "BootstrapResult",
    "MAX_CHUNK_ELEMENTS",
    "bootstrap_mean_deltas",
    "normal_quantile",
    "paired_task_bootstrap",
    "wilson_interval",
]
