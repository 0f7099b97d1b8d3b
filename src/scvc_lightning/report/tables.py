"""Table II of the paper: per-bucket success of both arms and the paired task-bootstrap Delta, as markdown and CSV,
and the files of a comparison (``table.md``, ``table.csv``, ``forest.png``, ``comparison.json``).

Rows are labelled and ordered by :mod:`scvc_lightning.protocol.bucket_order`.
"""

from __future__ import annotations

import csv
import io
import json
import os
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

from scvc_lightning.cameras import NOMINAL_BUCKET
from scvc_lightning.protocol.bucket_order import (AXIS_LABELS, NOMINAL_LABEL, REGION_LABELS, bucket_labels,
                                                  bucket_sort_key)
from scvc_lightning.runs import write_atomic

if TYPE_CHECKING:
    from scvc_lightning.evaluation.compare import BucketComparison

TABLE_MD = "table.md"
TABLE_CSV = "table.csv"
FOREST_PNG = "forest.png"
COMPARISON_JSON = "comparison.json"
TABLE_COLUMNS = ("Axis", "Bucket", "N", "Control", "Method", "Delta (95% CI)")
CSV_COLUMNS = ("Axis", "Bucket", "N", "Control", "Method", "Delta", "CI low", "CI high", "bucket_id", "episodes")


def _pct(value: float) -> str:
    return f"{value:.1f}"


def _signed(value: float) -> str:
    # "+0.00" rather than "-0.00" for a delta that rounds to zero.
    text = f"{value:+.2f}"
    return "+0.00" if text == "-0.00" else text


def format_delta(delta: float, low: float, high: float) -> str:
    """``+12.20 (+7.40, +17.00)``, percentage points as in Table II."""
    return f"{_signed(delta)} ({_signed(low)}, {_signed(high)})"


def markdown_table(rows: Sequence[BucketComparison], seed: int | None = None) -> str:
    """Table II as a markdown table; the axis label is written once per group, as the paper's multirow does.

    ``seed`` is the run's bootstrap seed, quoted in the caption (each row's own stream is derived from it).
    """
    if not rows:
        raise ValueError("no bucket rows to tabulate")
    lines = ["| " + " | ".join(TABLE_COLUMNS) + " |", "|---|---|---:|---:|---:|---|"]
    previous_axis = None
    for row in rows:
        axis, region = bucket_labels(row.bucket)
        shown_axis = axis if axis != previous_axis else ""
        previous_axis = axis
        b = row.bootstrap
        cells = [shown_axis, region, str(row.num_tasks), _pct(b.control_mean), _pct(b.method_mean),
                 format_delta(b.delta, b.low, b.high)]
        lines.append("| " + " | ".join(cells) + " |")
    b = rows[0].bootstrap
    lines.append("")
    lines.append(
        f"Success in %, task success = mean over its trials; Delta = method - control in percentage points with "
        f"its {b.confidence:.0%} percentile interval from the paired task bootstrap "
        f"({b.num_resamples:,} resamples per bucket" + (f", seed {seed})." if seed is not None else ").")
    )
    return "\n".join(lines) + "\n"


def csv_table(rows: Sequence[BucketComparison]) -> str:
    """Table II as CSV: one row per bucket, unrounded numbers, the axis repeated on every row."""
    if not rows:
        raise ValueError("no bucket rows to tabulate")
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for row in rows:
        axis, region = bucket_labels(row.bucket)
        b = row.bootstrap
        writer.writerow([axis, region, row.num_tasks, repr(b.control_mean), repr(b.method_mean), repr(b.delta),
                         repr(b.low), repr(b.high), row.bucket, row.num_episodes])
    return buffer.getvalue()


def write_comparison(rows: Sequence[BucketComparison], out: str | os.PathLike, settings: dict) -> dict[str, Path]:
    """Write table.md, table.csv, forest.png and comparison.json under ``out``; returns their paths."""
    from scvc_lightning.report.forest import write_forest_plot

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {name: out / name for name in (TABLE_MD, TABLE_CSV, FOREST_PNG, COMPARISON_JSON)}
    write_atomic(paths[TABLE_MD], markdown_table(rows, seed=settings.get("seed")))
    write_atomic(paths[TABLE_CSV], csv_table(rows))
    write_forest_plot(rows, paths[FOREST_PNG])
    payload = {"settings": settings, "rows": [asdict(row) for row in rows]}
    write_atomic(paths[COMPARISON_JSON], json.dumps(payload, indent=2) + "\n")
    return paths


__all__ = [
    "AXIS_LABELS",
    "COMPARISON_JSON",
    "CSV_COLUMNS",
    "FOREST_PNG",
    "NOMINAL_BUCKET",
    "NOMINAL_LABEL",
    "REGION_LABELS",
    "TABLE_COLUMNS",
    "TABLE_CSV",
    "TABLE_MD",
    "bucket_labels",
    "bucket_sort_key",
    "csv_table",
    "format_delta",
    "markdown_table",
    "write_comparison",
]
