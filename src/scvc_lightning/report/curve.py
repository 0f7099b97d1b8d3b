"""``scvc report curve``: closed-loop success against training step, one point per ``scvc eval`` run directory.

    for c in runs/lift/version_0/checkpoints/*step=*.ckpt; do
        scvc eval --config configs/lift/eval_nominal.yaml --ckpt $c --out evals/lift/$(basename $c .ckpt)
    done
    scvc report curve evals/lift/* --out docs/figures/positive_control.png --target 0.8

Each EVAL_DIR is what ``scvc eval`` wrote: its ``eval_config.json`` names the checkpoint (whose ``global_step`` is
the point's step) and its ``episodes.jsonl`` holds the episodes. The point is the success rate pooled over the
bucket's episodes (``--bucket``, default ``nominal``) with its Wilson 95% interval as the error bar; ``--target``
draws the bar a run must clear. A table of the same numbers is printed (markdown) and written beside the figure as
JSON, so the figure in the docs can be checked against the numbers it shows.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from scvc_lightning.cameras import NOMINAL_BUCKET
from scvc_lightning.errors import SCVCError
from scvc_lightning.evaluation.records import SuccessRate, read_records, summarise


class CurveError(SCVCError, ValueError):
    """An evaluation directory that cannot give a point; the message names the directory and the fix."""


@dataclass(frozen=True)
class CurvePoint:
    step: int
    success: SuccessRate
    eval_dir: str
    ckpt: str


def checkpoint_step(ckpt: Path) -> int:
    """The ``global_step`` a Lightning checkpoint was saved at (memory-mapped on CPU with ``weights_only=True``, so
    a file that carries anything but tensors and plain containers is refused, never run; weights are not used)."""
    import pickle

    import torch

    try:
        checkpoint = torch.load(ckpt, map_location="cpu", weights_only=True, mmap=True)
    except (RuntimeError, OSError, EOFError, ValueError, pickle.UnpicklingError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CurveError(f"{ckpt}: not a checkpoint torch reads with weights_only=True ({first}); give a checkpoint "
                         "written by `scvc fit`") from None
    if not isinstance(checkpoint, dict) or "global_step" not in checkpoint:
        raise CurveError(f"{ckpt}: no global_step in the checkpoint; give a checkpoint written by `scvc fit`")
    return int(checkpoint["global_step"])


def curve_point(eval_dir: str | Path, bucket: str = NOMINAL_BUCKET) -> CurvePoint:
    eval_dir = Path(eval_dir)
    fingerprint = eval_dir / "eval_config.json"
    if not fingerprint.is_file():
        raise CurveError(f"{eval_dir}: no eval_config.json; give a directory written by `scvc eval --out`")
    ckpt = Path(json.loads(fingerprint.read_text())["ckpt"]["path"])
    if not ckpt.is_file():
        raise CurveError(f"{eval_dir}: its checkpoint {ckpt} is gone, so its training step is unknown; restore it")
    summary = summarise(read_records(eval_dir / "episodes.jsonl"))
    if bucket not in summary.buckets:
        raise CurveError(f"{eval_dir}: no episodes in bucket {bucket!r} (it has {sorted(summary.buckets)}); "
                         "pick one with --bucket")
    return CurvePoint(checkpoint_step(ckpt), summary.buckets[bucket].success, str(eval_dir), str(ckpt))


def curve_table(points: Sequence[CurvePoint], bucket: str) -> str:
    lines = [f"| step | {bucket} success | Wilson 95% | episodes | eval dir |", "|---:|---:|:--|---:|:--|"]
    for p in points:
        s = p.success
        lines.append(f"| {p.step} | {s.successes}/{s.trials} ({100 * s.rate:.0f}%) | "
                     f"[{100 * s.low:.0f}%, {100 * s.high:.0f}%] | {s.trials} | `{p.eval_dir}` |")
    return "\n".join(lines)


def draw_curve(points: Sequence[CurvePoint], out: Path, bucket: str, target: float | None = None,
               title: str | None = None) -> None:
    """Success rate against step with Wilson error bars (matplotlib Figure on the Agg canvas, no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.0), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    steps = [p.step for p in points]
    rates = [100 * p.success.rate for p in points]
    err = [[100 * (p.success.rate - p.success.low) for p in points],
           [100 * (p.success.high - p.success.rate) for p in points]]
    ax.errorbar(steps, rates, yerr=err, marker="o", capsize=3, color="tab:blue",
                label=f"{bucket} success (Wilson 95%)")
    for p, rate in zip(points, rates):
        ax.annotate(f"{p.success.successes}/{p.success.trials}", (p.step, rate), textcoords="offset points",
                    xytext=(0, 7), ha="center", fontsize=7)
    if target is not None:
        ax.axhline(100 * target, color="tab:red", linestyle="--", linewidth=1, label=f"target {100 * target:.0f}%")
    ax.set_xlabel("training step")
    ax.set_ylabel("closed-loop success (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
