"""Forest plot of Table II: one row per bucket, the paired task-bootstrap Delta with its CI bar and a zero line."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from scvc_lightning.cameras import NOMINAL_BUCKET
from scvc_lightning.protocol.bucket_order import NOMINAL_LABEL, bucket_labels

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from scvc_lightning.evaluation.compare import BucketComparison

SEPARATED_COLOUR = "#1f5fa8"  # CI excludes zero
NULL_COLOUR = "#555555"  # CI straddles zero


def forest_figure(rows: Sequence[BucketComparison], title: str | None = None) -> Figure:
    """Build the figure: rows top to bottom in table order, x = Delta in percentage points.

    Uses ``matplotlib.figure.Figure`` directly (Agg canvas), so no pyplot state or global backend is touched.
    """
    from matplotlib.figure import Figure

    if not rows:
        raise ValueError("no bucket rows to plot")
    num_rows = len(rows)
    fig = Figure(figsize=(8.0, 1.2 + 0.42 * num_rows), layout="constrained")
    ax = fig.subplots()
    for position, row in enumerate(rows):
        b = row.bootstrap
        y = num_rows - 1 - position  # first table row at the top
        colour = SEPARATED_COLOUR if b.excludes_zero else NULL_COLOUR
        ax.errorbar(
            [b.delta], [y], xerr=[[b.delta - b.low], [b.high - b.delta]],
            fmt="o", color=colour, ecolor=colour, capsize=3, markersize=5,
        )
    ax.axvline(0.0, color="black", linestyle="--", linewidth=0.8)
    labels = []
    for row in rows:
        if row.bucket == NOMINAL_BUCKET:
            labels.append(f"{NOMINAL_LABEL} (N={row.num_tasks})")
        else:
            axis, region = bucket_labels(row.bucket)
            labels.append(f"{axis} {region} (N={row.num_tasks})")
    ax.set_yticks(range(num_rows - 1, -1, -1), labels)
    ax.set_ylim(-0.7, num_rows - 0.3)
    confidence = rows[0].bootstrap.confidence
    ax.set_xlabel(f"Delta, method - control (points); {confidence:.0%} paired task-bootstrap CI")
    ax.grid(axis="x", alpha=0.3)
    if title:
        ax.set_title(title)
    return fig


def write_forest_plot(
    rows: Sequence[BucketComparison], path: str | os.PathLike, title: str | None = None, dpi: int = 150
) -> Path:
    """Render :func:`forest_figure` to a PNG at ``path``."""
    path = Path(path)
    fig = forest_figure(rows, title=title)
    fig.savefig(path, dpi=dpi, format="png")
    return path


__all__ = ["forest_figure", "write_forest_plot"]
