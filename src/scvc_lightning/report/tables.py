"""Table II of the paper: per-bucket success of both arms and the paired task-bootstrap Delta, as markdown and CSV.

Bucket names are the protocol's ``<axis>/<region>`` strings (e.g. ``c2_azimuth/interp``); this module owns only
how they are labelled and ordered for display. Rows follow the paper: C2 azimuth, C1 dolly, C2 elevation,
C3 endpoint, then the compound buckets and anything else, with the nominal-camera "in-distribution preservation"
row last.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from typing import TYPE_CHECKING

from scvc_lightning.cameras import NOMINAL_BUCKET

if TYPE_CHECKING:
    from scvc_lightning.evaluation.compare import BucketComparison

NOMINAL_LABEL = "in-distribution preservation"

# Display labels and paper order; buckets the protocol adds later still show up, after these, under their names.
AXIS_LABELS = {
    "c2_azimuth": "C2 azimuth",
    "c1_dolly": "C1 dolly",
    "c2_elevation": "C2 elevation",
    "c3_endpoint": "C3 endpoint",
    "compound": "compound",
}
REGION_LABELS = {
    "in_dist": "in-dist",
    "interp": "interp",
    "extrap": "extrap",
    "pm2": "±2",
    "elev_az_hole": "elev + az hole",
    "elev_az_beyond": "elev + az beyond",
}

TABLE_COLUMNS = ("Axis", "Bucket", "N", "Control", "Method", "Delta (95% CI)")
CSV_COLUMNS = ("Axis", "Bucket", "N", "Control", "Method", "Delta", "CI low", "CI high", "bucket_id", "episodes")


def bucket_labels(bucket: str) -> tuple[str, str]:
    """(Axis, Bucket) display labels of a protocol bucket name."""
    if bucket == NOMINAL_BUCKET:
        return NOMINAL_LABEL, NOMINAL_BUCKET
    axis, _, region = bucket.partition("/")
    return AXIS_LABELS.get(axis, axis), REGION_LABELS.get(region, region)


def bucket_sort_key(bucket: str) -> tuple:
    """Paper order: known axes first in Table II order, regions in-dist < interp < extrap < others; nominal last."""
    if bucket == NOMINAL_BUCKET:
        return (2, 0, "", 0, "")
    axis, _, region = bucket.partition("/")
    axes = list(AXIS_LABELS)
    regions = list(REGION_LABELS)
    axis_rank = axes.index(axis) if axis in axes else len(axes)
    region_rank = regions.index(region) if region in regions else len(regions)
    return (0 if axis in axes else 1, axis_rank, axis, region_rank, region)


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


__all__ = [
    "AXIS_LABELS",
    "CSV_COLUMNS",
    "NOMINAL_BUCKET",
    "NOMINAL_LABEL",
    "REGION_LABELS",
    "TABLE_COLUMNS",
    "bucket_labels",
    "bucket_sort_key",
    "csv_table",
    "format_delta",
    "markdown_table",
]
