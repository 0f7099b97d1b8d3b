"""``scvc report guard``: the held-out covariant guard against step for several runs, with 1/(1+4 lambda).

The guard (paper Sec. IV-C, method-notes "The covariant guard") is what ``CovariantGuard`` logs at each validation
end: ``guard/covariant_ratio`` (pooled over the sigma grid), ``guard/covariant_ratio/sigma_<s>`` and
``guard/reference`` = 1/(1 + 4 lambda), the level wrong-coordinate consistency drives it toward (Proposition 2).
This module reads those values back from the files Lightning's default loggers write,

    CSVLogger          <save_dir>/<name>/version_N/metrics.csv
    TensorBoardLogger  <save_dir>/<name>/version_N/events.out.tfevents.*   (tensorboard's EventAccumulator)

and draws one figure (matplotlib, Agg canvas, no pyplot state). A RUN_DIR is a logger version directory or any
parent of several; every directory below it holding either file is one log. The shipped configs log to CSV and
TensorBoard into one ``version_N`` folder (``scvc fit`` gives both loggers one version); a TensorBoard log whose
guard series equals a CSV log's, in the same folder or (runs of older versions) in the next one, is the same run
and is listed once (``also_logged_in``).

The reference level comes from the logged ``guard/reference``; for a log without it (an older run), from
``lambda_cv`` in the log's ``hparams.yaml`` or ``config.yaml`` (``model.lambda_cv``).
"""

from __future__ import annotations

import base64
import csv
import html
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

# the metric names CovariantGuard logs, spelled once in scvc_lightning.metric_keys
from scvc_lightning.errors import SCVCError
from scvc_lightning.metric_keys import (ACTION_MAE_KEY, ACTION_VS_MEAN_KEY, GUARD_KEY, INVARIANT_PREFIX,  # noqa: F401
                                        REFERENCE_KEY, SIGMA_PREFIX)

CSV_NAME = "metrics.csv"
EVENTS_GLOB = "events.out.tfevents.*"
CALLBACK_HINT = ("add `scvc_lightning.callbacks.CovariantGuard` to trainer.callbacks (as configs/method.yaml does) "
                 "and train on shards with a held-out split, so that it logs guard/covariant_ratio")


class GuardLogError(SCVCError, ValueError):
    """No guard metric where one was expected; the message names the files searched and the callback to add."""


@dataclass
class GuardRun:
    """The guard series of one run, as read from one log directory.

    ``steps`` / ``values``: (N,) the pooled ratio at each evaluation; ``per_sigma``: sigma label -> (steps, values);
    ``reference``: 1/(1+4 lambda) or None when neither the logs nor the run's config give lambda."""

    label: str
    log_dir: Path
    source: str  # "csv" | "tensorboard"
    steps: np.ndarray
    values: np.ndarray
    per_sigma: dict[str, tuple[np.ndarray, np.ndarray]]
    reference: float | None
    reference_source: str
    lambda_cv: float | None = None
    also_logged_in: list[Path] = field(default_factory=list)
    # the validation action metric of the same run, when it was logged: key -> (steps, values)
    action: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    grid: str = ""  # which sigma grid the guard used (guard_grid.json, else the logged per-sigma keys)

    @property
    def last(self) -> float:
        return float(self.values[-1])


# ---- reading the logs -------------------------------------------------------------------------------------------
def find_log_dirs(path: Path) -> list[Path]:
    """Directories at or below ``path`` holding a ``metrics.csv`` or TensorBoard event file, sorted."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"run directory {path} does not exist")
    if path.is_file():
        raise GuardLogError(f"{path} is a file; pass a logger version directory (holding {CSV_NAME} or "
                            f"{EVENTS_GLOB}) or a parent of several")
    found = {p.parent for p in path.rglob(CSV_NAME)} | {p.parent for p in path.rglob(EVENTS_GLOB)}
    return sorted(found)


def _wanted(tag: str) -> bool:
    """The tags the dashboard reads: every ``guard/*`` metric and the validation action metric."""
    return tag.startswith("guard/") or tag in (ACTION_MAE_KEY, ACTION_VS_MEAN_KEY)


def read_csv_scalars(path: Path) -> dict[str, list[tuple[int, float]]]:
    """tag -> [(step, value)] for every non-empty ``guard/*`` (and action metric) cell of a CSVLogger file."""
    out: dict[str, list[tuple[int, float]]] = {}
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None or "step" not in reader.fieldnames:
            raise GuardLogError(f"{path} has no 'step' column: it is not a Lightning CSVLogger metrics file")
        for row in reader:
            for key, cell in row.items():
                if key and _wanted(key) and cell not in (None, ""):
                    out.setdefault(key, []).append((int(float(row["step"])), float(cell)))
    return out


def read_tensorboard_scalars(log_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """tag -> [(step, value)] for every ``guard/*`` (and action metric) scalar in the event files of ``log_dir``."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})  # 0: keep every event, not a reservoir
    acc.Reload()
    return {tag: [(int(e.step), float(e.value)) for e in acc.Scalars(tag)]
            for tag in acc.Tags().get("scalars", []) if _wanted(tag)}


def _series(points: list[tuple[int, float]]) -> tuple[np.ndarray, np.ndarray]:
    points = sorted(dict(points).items())  # one value per step (a resumed run may log a step twice: keep the last)
    return np.array([p[0] for p in points], dtype=np.int64), np.array([p[1] for p in points], dtype=np.float64)


def lambda_from_config(log_dir: Path) -> tuple[float | None, str]:
    """``lambda_cv`` from ``hparams.yaml`` (top level) or ``config.yaml`` (``model.lambda_cv``) in ``log_dir``."""
    import yaml

    for name, keys in (("hparams.yaml", ("lambda_cv",)), ("config.yaml", ("model", "lambda_cv"))):
        path = log_dir / name
        if not path.exists():
            continue
        data = yaml.safe_load(path.read_text()) or {}
        for key in keys:
            data = data.get(key) if isinstance(data, dict) else None
        if data is not None:
            return float(data), f"lambda_cv = {float(data):g} in {path}"
    return None, "no guard/reference logged and no lambda_cv in hparams.yaml or config.yaml"


def read_guard_run(log_dir: Path, label: str | None = None) -> GuardRun | None:
    """The guard series of one log directory (CSV preferred over TensorBoard there); None when it has none."""
    log_dir = Path(log_dir)
    csv_path = log_dir / CSV_NAME
    scalars, source = {}, "csv"
    if csv_path.exists():
        scalars = read_csv_scalars(csv_path)
    if GUARD_KEY not in scalars and any(log_dir.glob(EVENTS_GLOB)):
        scalars, source = read_tensorboard_scalars(log_dir), "tensorboard"
    if GUARD_KEY not in scalars:
        return None
    steps, values = _series(scalars[GUARD_KEY])
    per_sigma = {tag[len(SIGMA_PREFIX):]: _series(points) for tag, points in scalars.items()
                 if tag.startswith(SIGMA_PREFIX)}
    per_sigma = dict(sorted(per_sigma.items(), key=lambda kv: float(kv[0])))
    lam, lam_source = lambda_from_config(log_dir)
    if REFERENCE_KEY in scalars:
        reference, ref_source = float(_series(scalars[REFERENCE_KEY])[1][-1]), f"logged {REFERENCE_KEY}"
    elif lam is not None:
        reference, ref_source = 1.0 / (1.0 + 4.0 * lam), lam_source
    else:
        reference, ref_source = None, lam_source
    action = {key: _series(scalars[key]) for key in (ACTION_MAE_KEY, ACTION_VS_MEAN_KEY) if key in scalars}
    return GuardRun(label=label or f"{log_dir.parent.name}/{log_dir.name}", log_dir=log_dir, source=source,
                    steps=steps, values=values, per_sigma=per_sigma, reference=reference,
                    reference_source=ref_source, lambda_cv=lam, action=action, grid=grid_description(log_dir,
                                                                                                      per_sigma))


def grid_description(log_dir: Path, per_sigma: dict[str, Any]) -> str:
    """"sigma grid 1.82 ... 379 (8 levels): <source>", from the run's ``guard_grid.json`` (CovariantGuard) or, for
    older runs, from the logged per-sigma keys."""
    import json

    path = Path(log_dir) / "guard_grid.json"
    if path.is_file():
        record = json.loads(path.read_text())
        sigmas, source = [float(x) for x in record["sigmas"]], str(record.get("source") or "")
    else:
        sigmas, source = sorted(float(k) for k in per_sigma), "read from the logged per-sigma keys"
    if not sigmas:
        return "sigma grid unknown"
    return f"sigma grid {sigmas[0]:g} ... {sigmas[-1]:g} ({len(sigmas)} levels): {source}"


def _same_series(a: GuardRun, b: GuardRun) -> bool:
    return (a.steps.shape == b.steps.shape and bool(np.array_equal(a.steps, b.steps))
            and bool(np.allclose(a.values, b.values, rtol=1e-6, atol=1e-7)))


def load_guard_runs(run_dirs: Sequence[Path | str], skipped: list[Path] | None = None) -> list[GuardRun]:
    """Every guard run found at or below each RUN_DIR, in argument order.

    Raises :class:`GuardLogError` when a RUN_DIR holds no log files or none with the guard metric (naming the files
    searched and the callback to add). Log directories without the guard below a RUN_DIR that has some are appended
    to ``skipped`` (when given) so the caller can say so."""
    runs: list[GuardRun] = []
    for run_dir in run_dirs:
        run_dir = Path(run_dir)
        log_dirs = find_log_dirs(run_dir)
        if not log_dirs:
            raise GuardLogError(f"no logs under {run_dir}: expected {CSV_NAME} (CSVLogger) or {EVENTS_GLOB} "
                                "(TensorBoardLogger) in it or in a version_N directory below it")
        found = []
        for log_dir in log_dirs:
            run = read_guard_run(log_dir)
            if run is None:
                if skipped is not None:
                    skipped.append(log_dir)
                continue
            duplicate = next((r for r in found if r.source != run.source and _same_series(r, run)), None)
            if duplicate is not None:  # one run written by both loggers: list it once, CSV first
                keep, drop = (duplicate, run) if duplicate.source == "csv" else (run, duplicate)
                keep.also_logged_in.append(drop.log_dir)
                if keep is run:
                    found[found.index(duplicate)] = run
                continue
            found.append(run)
        if not found:
            searched = [str(d / CSV_NAME) for d in log_dirs if (d / CSV_NAME).exists()]
            searched += [str(p) for d in log_dirs for p in sorted(d.glob(EVENTS_GLOB))]
            raise GuardLogError(f"no {GUARD_KEY} metric under {run_dir}; searched {searched}. {CALLBACK_HINT}")
        runs += found
    return runs


# ---- the figure -------------------------------------------------------------------------------------------------
def _ylim(runs: Sequence[GuardRun], series: Sequence[np.ndarray]) -> tuple[float, float]:
    refs = [r.reference for r in runs if r.reference is not None]
    top = max([1.1] + [float(np.nanmax(s)) * 1.05 for s in series if s.size] + [x * 1.05 for x in refs])
    return 0.0, top


def guard_figure(runs: Sequence[GuardRun], per_sigma: bool = False, title: str | None = None):
    """The guard against step, one colour per run, its 1/(1+4 lambda) dashed in the same colour.

    ``per_sigma`` adds one panel per run with the ratio at each grid sigma. When the runs logged the validation
    action metric, a panel shows ``val/action_mae_vs_mean`` against step with the mean-action predictor's level 1:
    a run whose sampled actions stay above it will not drive the robot, whatever its guard."""
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    if not runs:
        raise ValueError("no guard runs to plot")
    if per_sigma and not any(r.per_sigma for r in runs):
        raise GuardLogError("--per-sigma: no guard/covariant_ratio/sigma_<s> metric in these logs")
    with_action = any(ACTION_VS_MEAN_KEY in r.action for r in runs)
    num_panels = 1 + int(with_action) + (len(runs) if per_sigma else 0)
    num_cols = min(num_panels, 3)
    num_rows = math.ceil(num_panels / num_cols)
    fig = Figure(figsize=(5.2 * num_cols, 3.8 * num_rows), dpi=100, layout="constrained")
    axes = fig.subplots(num_rows, num_cols, squeeze=False).ravel()
    colours = colormaps["tab10"]
    ax = axes[0]
    for i, run in enumerate(runs):
        colour = colours(i % 10)
        ax.plot(run.steps, run.values, "o-", color=colour, label=f"{run.label} (last {run.last:.3f})")
        if run.reference is not None:
            ax.axhline(run.reference, color=colour, ls="--", lw=1.0, alpha=0.8,
                       label=f"1/(1+4$\\lambda$) = {run.reference:.3f}")
    ax.set_ylim(*_ylim(runs, [r.values for r in runs]))
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("held-out covariant guard R")
    grids = sorted({r.grid for r in runs if r.grid})
    ax.set_title((title or "covariant guard (pooled over the sigma grid)")
                 + ("\n" + "; ".join(grids) if grids else ""), fontsize=9 if grids else None)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    if with_action:
        aax = axes[1]
        for i, run in enumerate(runs):
            if ACTION_VS_MEAN_KEY in run.action:
                steps, values = run.action[ACTION_VS_MEAN_KEY]
                aax.plot(steps, values, "s-", color=colours(i % 10), label=f"{run.label} (last {values[-1]:.3f})")
        aax.axhline(1.0, color="k", ls="--", lw=1.0, label="mean-action predictor")
        aax.set_ylim(0.0, max(1.1, *(float(np.nanmax(r.action[ACTION_VS_MEAN_KEY][1])) * 1.05 for r in runs
                                     if ACTION_VS_MEAN_KEY in r.action)))
        aax.set_xlabel("optimizer step")
        aax.set_ylabel("sampled action MAE / mean predictor's")
        aax.set_title("validation action metric (val/action_mae_vs_mean)", fontsize=9)
        aax.grid(alpha=0.3)
        aax.legend(fontsize=7, loc="best")
    if per_sigma:
        first = 1 + int(with_action)
        for i, run in enumerate(runs):
            pax = axes[first + i]
            shades = colormaps["viridis"]
            num_sigmas = max(len(run.per_sigma), 1)
            for j, (sigma, (steps, values)) in enumerate(run.per_sigma.items()):
                pax.plot(steps, values, ".-", color=shades(j / max(num_sigmas - 1, 1)), label=f"$\\sigma$={sigma}")
            if run.reference is not None:
                pax.axhline(run.reference, color="k", ls="--", lw=1.0, label="1/(1+4$\\lambda$)")
            pax.set_ylim(*_ylim([run], [v for _, v in run.per_sigma.values()]))
            pax.set_title(f"{run.label}: per sigma", fontsize=9)
            pax.set_xlabel("optimizer step")
            pax.grid(alpha=0.3)
            pax.legend(fontsize=6, ncol=2)
    for extra in axes[num_panels:]:
        extra.set_visible(False)
    return fig


def figure_png(fig) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    return buffer.getvalue()


def last_values_table(runs: Sequence[GuardRun]) -> list[dict[str, str]]:
    """One row per run: what the HTML table and the terminal print show."""
    rows = []
    for run in runs:
        rows.append({
            "run": run.label, "source": run.source, "evaluations": str(run.values.size),
            "last step": str(int(run.steps[-1])), "last guard": f"{run.last:.4f}",
            "1/(1+4 lambda)": "unknown" if run.reference is None else f"{run.reference:.4f}",
            "reference from": run.reference_source, "sigma grid": run.grid,
            **{f"sigma {s}": f"{v[-1]:.4f}" for s, (_, v) in run.per_sigma.items()},
            **{f"last {key}": f"{v[-1]:.4f}" for key, (_, v) in run.action.items()},
            "log dir": str(run.log_dir) + "".join(f" (also {p.name}, tensorboard)" for p in run.also_logged_in),
        })
    return rows


def html_page(runs: Sequence[GuardRun], png: bytes, title: str = "SCVC covariant guard") -> str:
    """A self-contained page: the PNG embedded as base64 and a table of the last values."""
    rows = last_values_table(runs)
    columns = list(dict.fromkeys(k for row in rows for k in row))
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(row.get(c, ''))}</td>" for c in columns) + "</tr>"
                   for row in rows)
    image = base64.b64encode(png).decode("ascii")
    return (f"<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>{html.escape(title)}</title>"
            "<style>body{font-family:sans-serif;margin:1.5em}table{border-collapse:collapse;font-size:0.85em}"
            "td,th{border:1px solid #bbb;padding:0.25em 0.5em;text-align:left}</style></head><body>"
            f"<h1>{html.escape(title)}</h1>"
            "<p>Held-out covariant guard R = ||&Pi;<sub>C</sub>(D<sub>0</sub> - D<sub>p</sub>)|| / "
            "||&Pi;<sub>C</sub>(x<sub>0</sub> - x<sub>p</sub>)||. Near 1 the future scene stays view-specific; "
            "wrong-coordinate consistency drives it toward 1/(1+4&lambda;) (Proposition 2).</p>"
            f"<img alt=\"guard against step\" src=\"data:image/png;base64,{image}\">"
            f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></body></html>\n")


def plot_guard(runs: Sequence[GuardRun], out: Path | str, per_sigma: bool = False, title: str | None = None) -> Path:
    """Write the figure as ``.png`` or as a self-contained ``.html`` page; returns the path."""
    out = Path(out)
    if out.suffix.lower() not in (".png", ".html"):
        raise ValueError(f"--out must end in .png or .html, got {out.name!r}")
    png = figure_png(guard_figure(runs, per_sigma=per_sigma, title=title))
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".png":
        out.write_bytes(png)
    else:
        out.write_text(html_page(runs, png, title or "SCVC covariant guard"))
    return out


# ---- command line -----------------------------------------------------------------------------------------------
