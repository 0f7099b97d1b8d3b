"""``scvc bench``'s run of every row (:func:`run`) and its markdown table (:func:`markdown`, :func:`write_report`)."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from scvc_lightning.benchmarks.bootstrap import bench_bootstrap
from scvc_lightning.benchmarks.common import Row, machine_facts, not_measured, resolve_device
from scvc_lightning.benchmarks.data import bench_data
from scvc_lightning.benchmarks.evaluation import bench_env_step, bench_eval
from scvc_lightning.benchmarks.render import bench_render
from scvc_lightning.benchmarks.step import LARGER_DENOISER, bench_bf16, bench_branches, bench_train_step
from scvc_lightning.runs import write_json_atomic

# the groups of rows `scvc bench --skip` leaves out and `--only` keeps ("step": the training-step and two-branch rows
# of the reference denoiser, with bf16 on CUDA; "bootstrap": the paired task bootstrap)
SKIP_NAMES = ("data", "fit", "render", "eval", "large", "liberoplus", "cosmos", "cosmos2b")
ROW_GROUPS = ("step",) + SKIP_NAMES + ("bootstrap",)


def markdown(rows: list[Row], facts: dict[str, str], command: str, shared_note: str | None) -> str:
    lines = ["| figure | measured | compared with | ratio | goal | how |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.figure} | {r.measured} | {r.reference} | {r.ratio} | {r.goal} | {r.note} |")
    head = ["# Benchmarks", "",
            "Written by `scvc bench` (`python -m scvc_lightning.benchmarks`); every figure below was measured in one "
            "run on the machine described here. Rerun the command to regenerate this file; `--quick` takes about 3 to 4 minutes on 2 cores. "
            "What each row measures is in the docstring of `scvc_lightning.benchmarks`.", "",
            f"Command: `{command}`", ""] + [f"- {k}: {v}" for k, v in facts.items()]
    if shared_note:
        head += ["", shared_note]
    return "\n".join(head + [""] + lines + ["", READING_NOTES]) + "\n"


READING_NOTES = """## Reading the table

- The A/A figure in each step row is the ratio of two identical control arms timed the same way: the noise
  floor of the step-time ratio on this machine at this load. A method/control ratio within it is a tie.
- The batched two-branch pass and the two sequential passes compute the same gradients (tested in
  `tests/scale/test_bench.py`); the memory row is the allocator high-water mark of one forward + backward, so
  the batched pass's larger single-op transients show there while the saved activations are the same. What
  batching saves is the cost of a call, not of a row (the difference of the two columns); on CPU that is a few
  percent of a pass at either size, and the batched pass's tensors, twice as large, cost a little more per element
  in the memory-bound operations (the copies and `where`s of the backward pass, `torch.profiler`), so on 2 CPU
  cores the ratio moves around the 0.9 goal from run to run. On a GPU a call's fixed cost is its kernel launches,
  and the share is larger.
- The data rows are measured after the epoch that starts the loader's persistent workers (the first epoch's
  rate is in the note). The raw reader is one process; PairDataModule runs two workers and the main process, so
  on a machine whose other processes leave one core free the ratio falls to about the ratio of CPU per sample
  (`python -m scvc_lightning.benchmarks.data` prints both).
- Evaluation: the same episodes in lock-step batches and one at a time. The 1-worker row is the steady state of
  a long evaluation (policy and envs built beforehand); the N-worker row is the steady state of N spawned workers,
  from the extra episodes of a run twice as long (the workers' start-up cancels and is reported beside it).
  Two things make the batched path faster: one sampler call per replanning step for the whole batch, and lanes
  stepped with the lean step, which gives robosuite's state bit for bit (the env-step row; "Where the time goes").
- Rows marked `not measured` say why (no CUDA device, no OpenGL backend, an optional extra not installed)."""


# What follows this line in the --out file is kept when the table above it is rewritten: profiles measured by
# other commands (scvc_lightning.benchmarks.data_profile and .eval_profile), each section naming its command.
KEPT_MARKER = "<!-- kept by scvc bench --out: the sections below name the commands that measured them -->"


def run(quick: bool = False, shards: Path | None = Path("shards"), skip: set[str] = frozenset(),
        device: str | None = None, only: set[str] | None = None, cosmos2b_batch: int | None = None,
        cosmos2b_small_batch: int | None = None) -> tuple[list[Row], dict[str, str]]:
    """Measure every row (those of the ``only`` groups when given, less ``skip``); returns the rows and the machine
    facts (load average taken before anything runs). ``device`` cuda without a CUDA device raises
    :class:`~scvc_lightning.benchmarks.common.DeviceUnavailable` before anything runs."""
    dev = resolve_device(device)
    facts = machine_facts()

    def wanted(group: str) -> bool:
        return group not in skip and (only is None or group in only)

    batch_size = 16
    rounds = 12 if quick else 30  # multiples of 6: every arm order equally often
    num_procs = max(2, os.cpu_count() or 1)
    rows: list[Row] = []
    method_step = None
    if wanted("step"):
        step_rows, method_step = bench_train_step(dev, batch_size, rounds)
        rows += step_rows
        rows += bench_branches(dev, batch_size, max(6, rounds // 2))
    if wanted("large"):
        large_rounds = 6 if quick else 12
        rows += bench_train_step(dev, batch_size, large_rounds, LARGER_DENOISER)[0]
        rows += bench_branches(dev, batch_size, large_rounds, LARGER_DENOISER, with_memory=False)
    if wanted("cosmos"):
        from scvc_lightning.benchmarks.cosmos import bench_cosmos

        rows += bench_cosmos(dev, batch_size, rounds)
    if wanted("cosmos2b"):
        from scvc_lightning.benchmarks import cosmos2b

        rows += cosmos2b.bench_cosmos2b(dev, cosmos2b_batch or cosmos2b.DEFAULT_BATCH,
                                        cosmos2b_small_batch or cosmos2b.DEFAULT_SMALL_BATCH)
    if wanted("step") and dev.type == "cuda":
        rows += bench_bf16(dev, batch_size, rounds)
    if wanted("data"):
        rows += bench_data(shards, batch_size, num_workers=2, repeats=1 if quick else 3, method_step_s=method_step)
    if wanted("fit"):
        from scvc_lightning.benchmarks.fit_profile import bench_fit

        rows += bench_fit(shards, quick)
    if only is None or "render" in only:
        rows += (bench_render(num_procs, quick) if "render" not in skip
                 else [not_measured("pair rendering pairs/s / raw render bound", "skipped with --skip render")])
    if only is None or "eval" in only:
        rows += (bench_env_step(quick) + bench_eval(num_procs, quick, shards) if "eval" not in skip
                 else [not_measured("closed-loop evaluation episodes/min", "skipped with --skip eval")])
    if wanted("liberoplus"):
        from scvc_lightning.benchmarks.liberoplus import bench_liberoplus

        rows += bench_liberoplus(num_procs, quick, shards)
    if wanted("bootstrap"):
        rows += bench_bootstrap(3 if quick else 5)
    return rows, facts


def write_json(path: Path, rows: list[Row], facts: dict[str, str], command: str) -> None:
    """The rows as JSON: ``{"command", "facts", "rows": [{figure, measured, reference, ratio, goal, note}]}``."""
    write_json_atomic(path, {"command": command, "facts": facts, "rows": [dataclasses.asdict(r) for r in rows]})


def write_report(path: Path, text: str) -> None:
    """Write the table to ``path``, keeping whatever an existing file has after :data:`KEPT_MARKER`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    kept = path.read_text().partition(KEPT_MARKER)[2] if path.is_file() else ""
    path.write_text(text + (f"\n{KEPT_MARKER}{kept}" if kept else ""))
