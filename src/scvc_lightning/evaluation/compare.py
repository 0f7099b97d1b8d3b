"""Table II from two evaluation runs (paper Sec. V-C, Sec. VI); ``scvc compare CONTROL_DIR METHOD_DIR`` is its command.

Each run directory holds the evaluator's ``episodes.jsonl`` (:data:`RESULTS_FILENAME`, format in
:mod:`scvc_lightning.evaluation.records`); a path to a ``.jsonl`` file is accepted too. The two runs must cover
identical (task_id, trial) cells with the same bucket per task, or the comparison is refused: a paired bootstrap
over tasks is only meaningful when both arms were asked the same questions.

Per bucket: N tasks, both arms' success (mean over tasks of the task success rate, in %), and
Delta = method - control in percentage points with the percentile interval of the paired task bootstrap
(:func:`scvc_lightning.stats.paired_task_bootstrap`). Nominal-camera tasks (bucket ``nominal``) give the
in-distribution preservation row. Each bucket's bootstrap stream is derived from ``--seed`` and the bucket name,
so a bucket's interval does not change when other buckets are added or removed.

The rows are data; :func:`scvc_lightning.report.tables.write_comparison` writes them under ``--out`` as
``table.md``, ``table.csv``, ``forest.png`` and ``comparison.json`` (every number and the settings), and the command
always prints the markdown table.
"""

from __future__ import annotations

import os
import zlib
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scvc_lightning.errors import SCVCError
from scvc_lightning.evaluation.records import (
    NUM_EXAMPLES,
    RESULTS_FILENAME,
    EpisodeRecord,
    read_records,
)
from scvc_lightning.protocol.bucket_order import bucket_sort_key
from scvc_lightning.stats import BootstrapResult, paired_task_bootstrap

DEFAULT_RESAMPLES = 10_000  # as in the paper's Table II


class CellMismatchError(SCVCError, ValueError):
    """The two runs did not evaluate the same (task_id, trial) cells, or bucket a task differently."""


@dataclass(frozen=True)
class BucketComparison:
    """One row of Table II. ``bootstrap`` is in percent / percentage points."""

    bucket: str
    num_tasks: int
    num_episodes: int  # per arm (the arms cover identical cells)
    bootstrap: BootstrapResult


def results_path(run: str | os.PathLike) -> Path:
    """The records file of a run: ``RUN/episodes.jsonl`` for a directory, the path itself for a file."""
    path = Path(run)
    if path.is_dir():
        path = path / RESULTS_FILENAME
    if not path.is_file():
        raise FileNotFoundError(
            f"no evaluation results at {path}: pass a run directory containing {RESULTS_FILENAME} "
            "(written by `scvc eval`) or the .jsonl file itself"
        )
    return path


def load_run(run: str | os.PathLike) -> list[EpisodeRecord]:
    return read_records(results_path(run))


def _examples(cells: set[tuple[str, int]]) -> str:
    return ", ".join(f"({task_id}, trial {trial})" for task_id, trial in sorted(cells)[:NUM_EXAMPLES])


def check_same_cells(control: Sequence[EpisodeRecord], method: Sequence[EpisodeRecord]) -> None:
    """Refuse runs that do not cover identical (task_id, trial) cells or disagree on a task's bucket/task/camera."""
    control_cells = {r.cell for r in control}
    method_cells = {r.cell for r in method}
    if control_cells != method_cells:
        only_control = control_cells - method_cells
        only_method = method_cells - control_cells
        parts = [f"the runs do not cover identical (task_id, trial) cells: {len(control_cells & method_cells)} shared"]
        if only_control:
            parts.append(f"{len(only_control)} only in control, e.g. {_examples(only_control)}")
        if only_method:
            parts.append(f"{len(only_method)} only in method, e.g. {_examples(only_method)}")
        parts.append("finish or re-run the incomplete evaluation (it resumes) so both arms see the same cells")
        raise CellMismatchError("; ".join(parts))
    control_tasks = {r.task_id: r for r in control}
    method_tasks = {r.task_id: r for r in method}
    for name in ("bucket", "env_task", "camera"):
        differing = sorted(
            t for t, rec in method_tasks.items() if getattr(control_tasks[t], name) != getattr(rec, name)
        )
        if differing:
            examples = ", ".join(
                f"{t} (control {getattr(control_tasks[t], name)!r}, method {getattr(method_tasks[t], name)!r})"
                for t in differing[:NUM_EXAMPLES]
            )
            fix = ("both runs must be evaluated under the same carve spec" if name == "bucket"
                   else "one task_id must name the same (task, camera) in both runs")
            raise CellMismatchError(
                f"{len(differing)} tasks have a different {name} in the two runs, e.g. {examples}; {fix}"
            )


def count_seed_mismatches(control: Sequence[EpisodeRecord], method: Sequence[EpisodeRecord]) -> int:
    """Cells whose episode seed differs between the arms (the paired design expects identical initial states)."""
    control_seeds = {r.cell: r.seed for r in control}
    return sum(control_seeds[r.cell] != r.seed for r in method)


def task_success_percent(records: Sequence[EpisodeRecord]) -> dict[str, float]:
    """Task success rate in %, the mean over its trials."""
    successes: dict[str, int] = defaultdict(int)
    trials: dict[str, int] = defaultdict(int)
    for rec in records:
        successes[rec.task_id] += rec.success
        trials[rec.task_id] += 1
    return {task_id: 100.0 * successes[task_id] / trials[task_id] for task_id in trials}


def bucket_seed(seed: int, bucket: str) -> int:
    """A per-bucket bootstrap seed from the run seed and the bucket name (stable across Python processes)."""
    sequence = np.random.SeedSequence([int(seed), zlib.crc32(bucket.encode("utf-8"))])
    return int(sequence.generate_state(1, dtype=np.uint64)[0])


def compare_runs(
    control: Sequence[EpisodeRecord],
    method: Sequence[EpisodeRecord],
    num_resamples: int = DEFAULT_RESAMPLES,
    seed: int = 0,
    confidence: float = 0.95,
) -> list[BucketComparison]:
    """Table II rows, in paper order. Refuses mismatched runs (:class:`CellMismatchError`)."""
    if not control or not method:
        raise CellMismatchError(
            f"nothing to compare: control has {len(control)} episodes and method has {len(method)}"
        )
    check_same_cells(control, method)
    control_rates = task_success_percent(control)
    method_rates = task_success_percent(method)
    tasks_by_bucket: dict[str, list[str]] = defaultdict(list)
    for task_id, bucket in sorted({(r.task_id, r.bucket) for r in control}):
        tasks_by_bucket[bucket].append(task_id)
    episodes_by_bucket: dict[str, int] = defaultdict(int)
    for rec in control:
        episodes_by_bucket[rec.bucket] += 1

    rows = []
    for bucket in sorted(tasks_by_bucket, key=bucket_sort_key):
        task_ids = tasks_by_bucket[bucket]  # sorted, so the pairing and the resample stream are deterministic
        result = paired_task_bootstrap(
            [control_rates[t] for t in task_ids],
            [method_rates[t] for t in task_ids],
            num_resamples=num_resamples,
            seed=bucket_seed(seed, bucket),
            confidence=confidence,
        )
        rows.append(BucketComparison(bucket, len(task_ids), episodes_by_bucket[bucket], result))
    return rows


def compare_dirs(control_dir: str | os.PathLike, method_dir: str | os.PathLike, *,
                 num_resamples: int = DEFAULT_RESAMPLES, seed: int = 0, confidence: float = 0.95,
                 ) -> tuple[list[BucketComparison], dict, int]:
    """The paired comparison of two ``scvc eval`` run directories.

    Returns the rows, the settings a written comparison records (``report.tables.write_comparison`` writes the
    files) and the number of cells whose episode seeds differ between the runs (the comparison stays paired by
    task; their initial states may differ). Raises what :func:`load_run` and :func:`compare_runs` raise on records
    that cannot be paired."""
    control, method = load_run(control_dir), load_run(method_dir)
    rows = compare_runs(control, method, num_resamples=num_resamples, seed=seed, confidence=confidence)
    num_seed_mismatches = count_seed_mismatches(control, method)
    settings = {"control": str(results_path(control_dir)), "method": str(results_path(method_dir)),
                "num_resamples": num_resamples, "seed": seed, "confidence": confidence,
                "num_episodes": len(control), "num_seed_mismatches": num_seed_mismatches}
    return rows, settings, num_seed_mismatches
