"""Time the paired task bootstrap at full LIBERO-Plus size: 10,000 resamples over 1,599 camera tasks.

The bootstrap row of ``scvc bench`` (:func:`bench_bootstrap`), and alone:

    python -m scvc_lightning.benchmarks.bootstrap [--tasks 1599] [--resamples 10000] [--repeats 5]

Prints the best and median wall time of ``--repeats`` runs (goal: well under a second) and the interval, so a
change to the resampling that alters results is visible too.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from scvc_lightning.benchmarks.common import Row, ms
from scvc_lightning.stats import paired_task_bootstrap


def synthetic_task_rates(num_tasks: int, num_trials: int = 10, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Per-task success in % for two arms: Beta(4, 1.5) task difficulty, a +5 point method effect, 10 trials."""
    rng = np.random.default_rng(seed)
    difficulty = rng.beta(4.0, 1.5, size=num_tasks)
    control = 100.0 * rng.binomial(num_trials, difficulty) / num_trials
    method = 100.0 * rng.binomial(num_trials, np.clip(difficulty + 0.05, 0.0, 1.0)) / num_trials
    return control, method


def bench_bootstrap(repeats: int) -> list[Row]:
    figure = "paired task bootstrap, 10,000 resamples x 1,599 tasks"
    control, method = synthetic_task_rates(1_599)
    paired_task_bootstrap(control, method, num_resamples=100)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        paired_task_bootstrap(control, method, num_resamples=10_000, seed=0)
        times.append(time.perf_counter() - start)
    return [Row(figure, ms(min(times)), note=f"best of {repeats}, median {ms(statistics.median(times))}",
                goal="well under 1 s")]


def report(argv: list[str] | None = None) -> str:
    """Parse ``argv`` (``python -m scvc_lightning.benchmarks.bootstrap --help``), measure, and return the report this
    script prints."""
    out: list[str] = []
    parser = argparse.ArgumentParser(prog="python -m scvc_lightning.benchmarks.bootstrap",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", type=int, default=1_599, help="tasks per arm (default: the official 1,599)")
    parser.add_argument("--resamples", type=int, default=10_000, help="bootstrap resamples (default 10,000)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs; the best is reported (default 5)")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")

    control, method = synthetic_task_rates(args.tasks)
    paired_task_bootstrap(control, method, num_resamples=min(args.resamples, 100))  # warm-up (imports, caches)
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        result = paired_task_bootstrap(control, method, num_resamples=args.resamples, seed=0)
        times.append(time.perf_counter() - start)
    out.append(f"paired task bootstrap: {args.resamples:,} resamples x {args.tasks:,} tasks")
    out.append(f"  best {min(times) * 1e3:.1f} ms, median {statistics.median(times) * 1e3:.1f} ms "
               f"over {args.repeats} runs")
    out.append(f"  delta {result.delta:+.2f} points, 95% CI ({result.low:+.2f}, {result.high:+.2f})")
    return "\n".join(out)


if __name__ == "__main__":
    print(report())
