"""The report of a seeds x lambdas x recipes experiment (``scvc experiment``'s last job).

From every merged evaluation it builds, per suite (``nominal``, ``buckets``) and bucket, the outcome arrays
``(seeds, cells, trials)`` of each (variant, lambda) and each evaluated checkpoint, and reports, for every lambda
against its variant's control (lambda 0) with the same seeds:

* per bucket: both arms' success, the difference averaged over the checkpoints with the paired hierarchical
  interval (:func:`scvc_lightning.stats.hierarchical_bootstrap`: training seeds, cells, initial states with the
  trials inside) beside today's cell-only interval (:func:`scvc_lightning.stats.paired_task_bootstrap` on cell
  means), and the difference at each checkpoint;
* the per-seed differences, the control-to-control spread and, with ``grid.aa_seeds``, the A/A comparison of the
  control against itself under other seeds (its interval should cover zero);
* the endpoints fixed in the config: the primary buckets and, per axis, the interaction contrast (held-out minus
  in-distribution difference, which a uniform shift cancels);
* rliable's estimates where they fit (the mean over runs and tasks with its stratified bootstrap interval and the
  probability of improvement): rliable resamples each algorithm's runs independently, so it ignores that both arms
  share seeds, cells and initial states; the paired hierarchical interval is the one the claims rest on;
* the held-out guard of every fit at its last validation.

Outputs: ``report.md``, ``results.json`` (every number), ``dose_response.png``, ``endpoints.png`` and, with
several checkpoints, ``budget.png`` (each endpoint's difference against the arm's training step).

The experiment hands the report its config (:class:`scvc_lightning.experiment.ExperimentConfig`: the grid, the
checkpoints, the endpoints, the statistics' settings) and its layout (:class:`scvc_lightning.experiment.Layout`:
each arm's fit job, the job holding each evaluation's records, every job's name). The report reads them and
imports nothing of the experiment, which runs it.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from scvc_lightning.cameras import NOMINAL_BUCKET
from scvc_lightning.errors import SCVCError
from scvc_lightning.mappings import flatten
from scvc_lightning.runs import write_atomic, write_json_atomic
from scvc_lightning.stats import hierarchical_bootstrap, paired_task_bootstrap


class ReportDataError(SCVCError, ValueError):
    """Evaluations that cannot be put on one grid (missing cells or trials)."""


class SavedConfigError(SCVCError, ValueError):
    """The saved configs of two fits of one variant differ in more than lambda and the training seed."""


def _records(run_dir: str) -> list[Any]:
    from scvc_lightning.evaluation.records import read_records

    return read_records(Path(run_dir) / "episodes.jsonl")


def outcome_table(layout: Any, inputs: Mapping[str, Mapping[str, Any]],
                  evaluations: Sequence[Any] | None = None) -> dict[tuple, dict[str, Any]]:
    """(variant, lambda, seed, step, bucket) -> {"cells": [...], "tasks": [...] (each cell's simulator or base task),
    "y": (C, K) 0/1, "seeds": (C, K) episode seeds}, from the records of every evaluation's result job (of
    ``evaluations`` only, when given)."""
    table: dict[tuple, dict[str, Any]] = {}
    for ev in layout.evaluations() if evaluations is None else evaluations:
        by_bucket: dict[str, dict[str, dict[int, Any]]] = defaultdict(lambda: defaultdict(dict))
        for r in _records(inputs[ev.result_job]["run"]):
            by_bucket[r.bucket][r.task_id][r.trial] = r
        for bucket, cells in by_bucket.items():
            names = sorted(cells)
            trials = sorted(cells[names[0]])
            if any(sorted(cells[n]) != trials for n in names):
                raise ReportDataError(f"{ev.result_job}: the cells of {bucket} ran different trials")
            table[(ev.arm.variant, ev.arm.lambda_cv, ev.arm.seed, ev.step, bucket)] = {
                "cells": names, "tasks": [cells[n][trials[0]].env_task for n in names],
                "y": np.array([[float(cells[n][k].success) for k in trials] for n in names]),
                "seeds": np.array([[cells[n][k].seed for k in trials] for n in names])}
    return table


def arm_array(table: Mapping, variant: str, lam: float, seeds: tuple[int, ...], steps: list[int], bucket: str,
              task: str | None = None) -> tuple[np.ndarray, list[str], list[tuple[int, ...]]]:
    """(S, C, K) success averaged over the checkpoints, the cells, and each cell's trial group: the episode seeds
    of its trials, so that cells whose trial k starts from the same initial state share a label (every cell of
    the default robosuite evaluation; the camera tasks of one LIBERO-Plus base task; none with per-cell states).
    ``task`` keeps the cells of one simulator or base task only."""
    entries = [[table[(variant, lam, s, step, bucket)] for step in steps] for s in seeds]
    cells = entries[0][0]["cells"]
    if any(e["cells"] != cells for row in entries for e in row):
        raise ReportDataError(f"{variant} {lam}: the runs evaluated different cells in {bucket}")
    keep = [i for i, t in enumerate(entries[0][0]["tasks"]) if task is None or t == task]
    if not keep:
        raise ReportDataError(f"{bucket} has no cell of task {task}")
    y = np.stack([np.mean([e["y"] for e in row], axis=0) for row in entries])[:, keep]  # (S, C, K)
    groups = [tuple(int(x) for x in entries[0][0]["seeds"][i]) for i in keep]
    return y, [cells[i] for i in keep], groups


def bucket_tasks(table: Mapping, bucket: str) -> set[str]:
    """The simulator or base tasks with a cell in ``bucket``."""
    return {t for key, entry in table.items() if key[4] == bucket for t in entry["tasks"]}


def _sharing(groups: list[tuple[int, ...]]) -> str:
    n = len(set(groups))
    return "shared" if n == 1 else "per cell" if n == len(groups) else f"shared within {n} groups"


def compare(table: Mapping, variant: str, lam: float, control_seeds: tuple[int, ...], method_seeds: tuple[int, ...],
            steps: list[int], bucket: str, stats: Any, control_lambda: float = 0.0) -> dict[str, Any]:
    """One row: method (lambda ``lam``, ``method_seeds``) against the control, paired seed by seed (control seed i
    with method seed i). ``stats``: the experiment's ``resamples``, ``seed`` and ``confidence``."""
    yc, cells, groups = arm_array(table, variant, control_lambda, control_seeds, steps, bucket)
    ym, _, _ = arm_array(table, variant, lam, method_seeds, steps, bucket)
    d = 100.0 * (ym - yc)
    kw = {"num_resamples": stats.resamples, "seed": stats.seed, "confidence": stats.confidence}
    hier = hierarchical_bootstrap([d], trial_groups=[groups], **kw)
    cell = paired_task_bootstrap(100 * yc.mean((0, 2)), 100 * ym.mean((0, 2)), **kw)
    per_step = {}
    for step in steps:
        c1, _, _ = arm_array(table, variant, control_lambda, control_seeds, [step], bucket)
        m1, _, _ = arm_array(table, variant, lam, method_seeds, [step], bucket)
        per_step[str(step)] = hierarchical_bootstrap([100 * (m1 - c1)], trial_groups=[groups], **kw).__dict__
    per_seed = [{"control_seed": int(sc), "method_seed": int(sm), "control": float(100 * yc[i].mean()),
                 "method": float(100 * ym[i].mean()),
                 **{k: v for k, v in hierarchical_bootstrap([d[i:i + 1]], trial_groups=[groups],
                                                            levels=("cells", "trials"), **kw).__dict__.items()
                    if k in ("delta", "low", "high")}}
                for i, (sc, sm) in enumerate(zip(control_seeds, method_seeds))]
    return {"bucket": bucket, "num_cells": len(cells), "num_trials": int(yc.shape[2]),
            "shared_trials": len(set(groups)) == 1, "initial_states": _sharing(groups),
            "control": float(100 * yc.mean()), "method": float(100 * ym.mean()), "hierarchical": hier.__dict__,
            "cell_only": {"delta": cell.delta, "low": cell.low, "high": cell.high}, "per_step": per_step,
            "per_seed": per_seed, "control_per_seed": [float(100 * x) for x in yc.mean((1, 2))]}


def contrast(table: Mapping, variant: str, lam: float, seeds: tuple[int, ...], steps: list[int], held_out: str,
             in_dist: str, stats: Any, task: str | None = None) -> dict[str, Any]:
    """The interaction contrast: (held-out difference) - (in-distribution difference), seeds resampled jointly;
    with ``task``, within that task's cells (a LIBERO-Plus base task with tuples in both buckets)."""
    arrays, groups = [], []
    for bucket in (held_out, in_dist):
        yc, _, g = arm_array(table, variant, 0.0, seeds, steps, bucket, task)
        ym, _, _ = arm_array(table, variant, lam, seeds, steps, bucket, task)
        arrays.append(100.0 * (ym - yc))
        groups.append(g)
    result = hierarchical_bootstrap(arrays, [1.0, -1.0], trial_groups=groups, num_resamples=stats.resamples,
                                    seed=stats.seed, confidence=stats.confidence)
    return {"held_out": held_out, "in_dist": in_dist, **({"task": task} if task else {}), **result.__dict__}


def rliable_estimates(table: Mapping, variant: str, lam: float, seeds: tuple[int, ...], steps: list[int],
                      bucket: str, reps: int = 2000) -> dict[str, Any] | None:
    """rliable's mean (stratified bootstrap over runs) per arm and the probability of improvement, or None."""
    try:
        from rliable import library as rly
        from rliable import metrics
    except ImportError:
        return None
    yc, _, _ = arm_array(table, variant, 0.0, seeds, steps, bucket)
    ym, _, _ = arm_array(table, variant, lam, seeds, steps, bucket)
    scores = {"control": 100 * yc.mean(2), "method": 100 * ym.mean(2)}  # (runs, tasks) = (seeds, cells)
    rng = np.random.RandomState(0)
    point, interval = rly.get_interval_estimates(scores, lambda x: np.array([metrics.aggregate_mean(x)]), reps=reps,
                                                 random_state=rng)
    p_point, p_interval = rly.get_interval_estimates({"method>control": (scores["method"], scores["control"])},
                                                     metrics.probability_of_improvement, reps=reps, random_state=rng)
    first = lambda x: float(np.ravel(x)[0])  # noqa: E731  (rliable returns (1,) and (2, 1) arrays)
    p_low, p_high = np.ravel(p_interval["method>control"])[:2]
    return {arm: {"mean": first(point[arm]), "low": first(interval[arm][0]), "high": first(interval[arm][1])}
            for arm in scores} | {"probability_of_improvement": {
                "value": first(p_point["method>control"]), "low": float(p_low), "high": float(p_high)}}


def final_guard(metrics_csv: str) -> dict[str, float]:
    import csv

    last: dict[str, float] = {}
    if not Path(metrics_csv).is_file():
        return last
    with open(metrics_csv, newline="") as f:
        for row in csv.DictReader(f):
            for key, value in row.items():
                if key and (key.startswith("guard/") or key.startswith("val/action_mae")) and value not in (None, ""):
                    last[key] = float(value)
    return last


# keys two fits of one variant may differ in: lambda, the training seed, and where each run writes
ALLOWED_DIFFERENCES = ("model.lambda_cv", "seed_everything", "model.noise_seed", "data.seed")
RUN_PATH_MARKERS = ("default_root_dir", "save_dir", "dirpath", "init_weights")


def _absent_at_default(key: str, first: Mapping[str, Any], other: Mapping[str, Any]) -> bool:
    """A class argument saved by one fit and absent from the other's config, at the class's default: the same
    setting, written down by a newer version of the class (which LightningCLI saves with all its arguments)."""
    if (key in first) == (key in other) or ".init_args." not in key:
        return False
    present = first if key in first else other
    prefix, _, name = key.rpartition(".init_args.")
    class_path = present.get(f"{prefix}.class_path")
    if "." in name or not isinstance(class_path, str) or class_path != (first if key in other else other).get(
            f"{prefix}.class_path"):
        return False
    import importlib
    import inspect

    module, _, attr = class_path.rpartition(".")
    try:
        parameter = inspect.signature(getattr(importlib.import_module(module), attr)).parameters.get(name)
    except (ImportError, AttributeError, ValueError, TypeError):
        return False
    return parameter is not None and parameter.default is not inspect.Parameter.empty and \
        parameter.default == present[key]


def check_saved_configs(configs_by_variant: Mapping[str, list[Path]]) -> None:
    """The configs LightningCLI saved for the fits of each variant differ in lambda and seed only (besides the
    run's own directories, and class arguments one config leaves out at their default); raises
    :class:`SavedConfigError` naming the first pair that differs in anything else."""
    import yaml

    for variant, paths in configs_by_variant.items():
        # lists flattened too: each run's own directories sit inside the callback and logger lists
        loaded = [(p, flatten(yaml.safe_load(Path(p).read_text()) or {}, lists=True)) for p in paths]
        first_path, first = loaded[0]
        for path, other in loaded[1:]:
            differing = sorted(k for k in set(first) | set(other) if first.get(k) != other.get(k)
                               and k not in ALLOWED_DIFFERENCES and not any(m in k for m in RUN_PATH_MARKERS)
                               and not _absent_at_default(k, first, other))
            if differing:
                raise SavedConfigError(f"variant {variant}: the fits {first_path} and {path} differ in {differing}, "
                                       "beyond lambda and the training seed")


def saved_configs(layout: Any, inputs: Mapping[str, Mapping[str, Any]]) -> dict[str, list[Path]]:
    """Per variant, the ``config.yaml`` LightningCLI saved beside each fit's metrics."""
    found: dict[str, list[Path]] = defaultdict(list)
    for arm in layout.arms:
        path = Path(inputs[arm.fit_job]["metrics"]).parent / "config.yaml"
        if path.is_file():
            found[arm.variant].append(path)
    return dict(found)


def analyse(config: Any, layout: Any, inputs: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Every number of the report (``results.json``)."""
    table = outcome_table(layout, inputs)
    saved = saved_configs(layout, inputs)
    check_saved_configs(saved)
    steps, stats, seeds = list(config.arms.checkpoints), config.stats, config.grid.seeds
    buckets = sorted({key[4] for key in table}, key=lambda b: (b != NOMINAL_BUCKET, b))
    results: dict[str, Any] = {"buckets": buckets, "variants": {}, "guard": {},
                               "configs_checked": {v: len(p) for v, p in saved.items()}}
    interactions = {a: c for a, c in config.endpoints.interactions.items()
                    if c.held_out in buckets and c.in_dist in buckets}
    for variant, spec in config.grid.variants.items():
        out: dict[str, Any] = {}
        for lam in [x for x in spec.lambdas if x != 0.0]:
            rows = {b: compare(table, variant, lam, seeds, seeds, steps, b, stats) for b in buckets}
            contrasts = {axis: contrast(table, variant, lam, seeds, steps, c.held_out, c.in_dist, stats)
                         for axis, c in interactions.items()}
            # within each task that has tuples on both sides (LIBERO-Plus base tasks; one task: the same as above)
            within = {axis: {task: contrast(table, variant, lam, seeds, steps, c.held_out, c.in_dist, stats, task)
                             for task in sorted(bucket_tasks(table, c.held_out) & bucket_tasks(table, c.in_dist))}
                      for axis, c in interactions.items()}
            within = {axis: by_task for axis, by_task in within.items()
                      if len(by_task) > 1 or len(bucket_tasks(table, NOMINAL_BUCKET)) > 1}
            out[str(lam)] = {"rows": rows, "interactions": contrasts, "interactions_within_task": within,
                             "rliable": {b: rliable_estimates(table, variant, lam, seeds, steps, b,
                                                              reps=min(2000, stats.resamples))
                                         for b in [NOMINAL_BUCKET, *config.endpoints.primary] if b in buckets}}
        results["variants"][variant] = out
    if config.grid.aa_seeds:  # the first variant's control under seeds 0.. against itself under the A/A seeds
        first = next(iter(config.grid.variants))
        results["aa"] = {b: compare(table, first, 0.0, seeds, config.grid.aa_seeds, steps, b, stats)
                         for b in buckets}
    for arm in layout.arms:
        results["guard"][arm.fit_job] = final_guard(inputs[arm.fit_job]["metrics"])
    return results


def _pm(row: Mapping[str, Any]) -> str:
    return f"{row['delta']:+.1f} ({row['low']:+.1f}, {row['high']:+.1f})"


def markdown(config: Any, results: Mapping[str, Any]) -> str:
    primary = list(config.endpoints.primary)
    checkpoints = list(config.arms.checkpoints)
    lines = ["# Held-out viewpoint experiment: seeds x lambdas x recipes", "",
             f"- config: `{config.path}`; seeds {list(config.grid.seeds)}"
             + (f"; A/A control seeds {list(config.grid.aa_seeds)}" if config.grid.aa_seeds else ""),
             f"- checkpoints evaluated: steps {checkpoints} of {config.arms.steps} "
             "(differences are averaged over them; each is also reported alone)",
             f"- primary endpoints (fixed in the config): {', '.join(primary)}; interactions: "
             + (", ".join(f"{a} ({c.held_out} - {c.in_dist})"
                          for a, c in config.endpoints.interactions.items()) or "none"),
             f"- intervals: {int(100 * config.stats.confidence)}% percentile intervals, "
             f"{config.stats.resamples} resamples; 'hierarchical' resamples training seeds (paired), cells and "
             "initial states with their trials; 'cell-only' resamples cells of pooled rates (the task bootstrap)",
             ""]
    for variant, by_lambda in results["variants"].items():
        for lam, data in by_lambda.items():
            lines += [f"## {variant}: lambda {lam} against lambda 0", "",
                      "| bucket | cells x trials (initial states) | control % | method % | Delta, hierarchical | "
                      "Delta, cell-only | "
                      + " | ".join(f"step {s}" for s in checkpoints) + " |",
                      "|---|---|---:|---:|---|---|" + "---|" * len(checkpoints)]
            for bucket, row in data["rows"].items():
                mark = "**" if bucket in primary else ""
                lines.append(f"| {mark}{bucket}{mark} | {row['num_cells']} x {row['num_trials']} "
                             f"({row.get('initial_states', 'shared' if row['shared_trials'] else 'per cell')}) | "
                             f"{row['control']:.1f} | "
                             f"{row['method']:.1f} | {_pm(row['hierarchical'])} | {_pm(row['cell_only'])} | "
                             + " | ".join(_pm(row["per_step"][str(s)]) for s in checkpoints) + " |")
            lines += ["", "Per seed (difference averaged over checkpoints; interval over cells and trials only):", "",
                      "| bucket | " + " | ".join(f"seed {p['method_seed']}" for p in
                                                  next(iter(data["rows"].values()))["per_seed"]) + " |",
                      "|---|" + "---|" * len(config.grid.seeds)]
            for bucket in [NOMINAL_BUCKET, *primary]:
                if bucket in data["rows"]:
                    lines.append(f"| {bucket} | " + " | ".join(_pm(p) for p in data["rows"][bucket]["per_seed"])
                                 + " |")
            if data["interactions"]:
                lines += ["", "| interaction contrast | Delta(held-out) - Delta(in-dist), hierarchical |", "|---|---|"]
                for axis, c in data["interactions"].items():
                    lines.append(f"| {axis}: {c['held_out']} - {c['in_dist']} | {_pm(c)} |")
                for axis, by_task in (data.get("interactions_within_task") or {}).items():
                    for task, c in by_task.items():
                        lines.append(f"| {axis} within {task} | {_pm(c)} |")
            estimates = {b: e for b, e in data["rliable"].items() if e}
            if estimates:
                lines += ["", "rliable (unpaired: each arm's runs resampled on their own):", "",
                          "| bucket | control mean | method mean | P(method > control) |", "|---|---|---|---|"]
                for b, e in estimates.items():
                    p = e["probability_of_improvement"]
                    lines.append(f"| {b} | {e['control']['mean']:.1f} ({e['control']['low']:.1f}, "
                                 f"{e['control']['high']:.1f}) | {e['method']['mean']:.1f} ({e['method']['low']:.1f},"
                                 f" {e['method']['high']:.1f}) | {p['value']:.2f} ({p['low']:.2f}, {p['high']:.2f}) |")
            lines.append("")
    if "aa" in results:
        lines += ["## A/A: the control against itself under other seeds", "",
                  "| bucket | control seeds % | A/A seeds % | Delta, hierarchical | covers 0 | Delta, cell-only |",
                  "|---|---:|---:|---|---|---|"]
        for bucket, row in results["aa"].items():
            h = row["hierarchical"]
            lines.append(f"| {bucket} | {row['control']:.1f} | {row['method']:.1f} | {_pm(h)} | "
                         f"{'yes' if h['low'] <= 0 <= h['high'] else 'NO'} | {_pm(row['cell_only'])} |")
        lines.append("")
    lines += ["## Guard at the last validation (held-out pairs)", "", "| fit | covariant ratio | reference | "
              "invariant disagreement: action | val/action_mae |", "|---|---:|---:|---:|---:|"]
    for name, g in results["guard"].items():
        lines.append(f"| {name} | {g.get('guard/covariant_ratio', float('nan')):.4f} | "
                     f"{g.get('guard/reference', float('nan')):.3f} | "
                     f"{g.get('guard/invariant_disagreement/action', float('nan')):.4g} | "
                     f"{g.get('val/action_mae', float('nan')):.4f} |")
    return "\n".join(lines) + "\n"


def figures(config: Any, results: Mapping[str, Any], out: Path) -> dict[str, str]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    shown = [NOMINAL_BUCKET, *config.endpoints.primary]
    fig = Figure(figsize=(4.2 * len(shown), 3.4), layout="constrained")
    axes = fig.subplots(1, len(shown), squeeze=False)[0]
    for ax, bucket in zip(axes, shown):
        for variant, by_lambda in results["variants"].items():
            lams = [float(x) for x in by_lambda if bucket in by_lambda[x]["rows"]]
            rows = [by_lambda[str(x)]["rows"][bucket]["hierarchical"] for x in lams]
            if rows:
                ax.errorbar(lams, [r["delta"] for r in rows], yerr=[[r["delta"] - r["low"] for r in rows],
                                                                    [r["high"] - r["delta"] for r in rows]],
                            fmt="o-", capsize=3, label=variant)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xscale("symlog", linthresh=0.1)
        ax.margins(x=0.08)  # the largest lambda's interval is not cut at the axis edge
        ax.set_title(bucket, fontsize=9)
        ax.set_xlabel("lambda")
        ax.set_ylabel("method - control (points)")
        if ax.get_legend_handles_labels()[1]:  # a bucket no suite evaluated stays an empty panel
            ax.legend(fontsize=7)
    FigureCanvasAgg(fig)
    dose = out / "dose_response.png"
    fig.savefig(dose, dpi=110)
    rows = [(f"{v} l={lam} {b}", data["rows"][b]) for v, by in results["variants"].items()
            for lam, data in by.items() for b in shown if b in data["rows"]]
    fig = Figure(figsize=(7.5, 0.32 * len(rows) + 1.2), layout="constrained")
    ax = fig.subplots()
    for i, (label, row) in enumerate(rows):
        h, c = row["hierarchical"], row["cell_only"]
        ax.plot([h["low"], h["high"]], [i, i], color="C0", lw=3, label="hierarchical" if i == 0 else None)
        ax.plot([c["low"], c["high"]], [i + 0.25, i + 0.25], color="C1", lw=1.5, label="cell-only" if i == 0 else None)
        ax.plot([h["delta"]], [i], "ko", ms=3)
    ax.set_yticks(range(len(rows)), [r[0] for r in rows], fontsize=7)
    ax.axvline(0, color="k", lw=0.8)
    ax.invert_yaxis()
    ax.set_xlabel("method - control, points (95% intervals)")
    ax.legend(fontsize=7, loc="lower right")
    FigureCanvasAgg(fig)
    forest = out / "endpoints.png"
    fig.savefig(forest, dpi=110)
    written = {"dose_response": str(dose), "endpoints": str(forest)}
    if len(config.arms.checkpoints) > 1:
        written["budget"] = str(_budget_figure(results, shown, out / "budget.png"))
    return written


def budget_series(results: Mapping[str, Any], bucket: str) -> list[dict[str, Any]]:
    """The difference on ``bucket`` at each evaluated checkpoint, per variant and lambda: ``label``, ``steps`` and
    each step's hierarchical ``delta``, ``low``, ``high`` (the report's ``per_step`` columns)."""
    series = []
    for variant, by_lambda in results["variants"].items():
        for lam, data in by_lambda.items():
            per_step = data["rows"].get(bucket, {}).get("per_step") or {}
            steps = sorted(per_step, key=int)
            if steps:
                series.append({"label": f"{variant} lambda {lam}", "steps": [int(st) for st in steps],
                               **{k: [per_step[st][k] for st in steps] for k in ("delta", "low", "high")}})
    return series


def _budget_figure(results: Mapping[str, Any], shown: list[str], path: Path) -> Path:
    """Each endpoint's difference at each evaluated checkpoint (its own hierarchical interval), one line per
    variant and lambda: how the method-minus-control difference moves with the training budget."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.2 * len(shown), 3.4), layout="constrained")
    axes = fig.subplots(1, len(shown), squeeze=False)[0]
    for ax, bucket in zip(axes, shown):
        series = budget_series(results, bucket)
        for k, line in enumerate(series):
            dodge = (k - (len(series) - 1) / 2) * 0.01 * line["steps"][-1]  # overlapping intervals side by side
            d, lo, hi = np.asarray(line["delta"]), np.asarray(line["low"]), np.asarray(line["high"])
            ax.errorbar(np.asarray(line["steps"]) + dodge, d, yerr=[d - lo, hi - d], fmt="o-", capsize=3,
                        label=line["label"])
        ax.axhline(0, color="k", lw=0.8)
        if series:
            ax.set_xticks(sorted({st for line in series for st in line["steps"]}))
        ax.set_title(bucket, fontsize=9)
        ax.set_xlabel("arm training step")
        ax.set_ylabel("method - control (points, 95%)")
        if ax.get_legend_handles_labels()[1]:
            ax.legend(fontsize=7)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110)
    return path


def per_run(config: Any, layout: Any, inputs: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Each run's successes, episodes and mean episode length per checkpoint and suite, and how often two runs'
    nominal outcomes agree on the same initial states (control seed against control seed, each lambda against the
    control of its seed), at the last checkpoint."""
    runs: dict[str, dict[str, dict[str, float]]] = {}
    nominal: dict[tuple, dict[tuple, bool]] = {}
    last = config.arms.checkpoints[-1]
    for ev in layout.evaluations():
        arm = ev.arm
        records = _records(inputs[ev.result_job]["run"])
        runs.setdefault(arm.fit_job, {})[f"step{ev.step}/{ev.suite}"] = {
            "successes": int(sum(r.success for r in records)), "episodes": len(records),
            "mean_steps": float(np.mean([r.steps for r in records])) if records else float("nan")}
        if ev.suite == "nominal" and ev.step == last:
            nominal[(arm.variant, arm.lambda_cv, arm.seed)] = {(r.task_id, r.trial): bool(r.success) for r in records}

    def agree(a: Mapping[tuple, bool], b: Mapping[tuple, bool]) -> float:
        keys = sorted(set(a) & set(b))
        return float(np.mean([a[k] == b[k] for k in keys])) if keys else float("nan")

    agreement: dict[str, float] = {}
    for variant, spec in config.grid.variants.items():
        controls = [s for s in config.grid.seeds if (variant, 0.0, s) in nominal]
        for i, a in enumerate(controls):
            for b in controls[i + 1:]:
                agreement[f"{variant} lambda 0: seed {a} vs seed {b}"] = agree(nominal[(variant, 0.0, a)],
                                                                              nominal[(variant, 0.0, b)])
        for lam in spec.lambdas:
            for s in config.grid.seeds if float(lam) != 0.0 else []:
                if (variant, float(lam), s) in nominal and (variant, 0.0, s) in nominal:
                    agreement[f"{variant} lambda {lam:g} vs lambda 0: seed {s}"] = agree(
                        nominal[(variant, float(lam), s)], nominal[(variant, 0.0, s)])
    return {"runs": runs, "nominal_agreement": agreement, "agreement_step": last}


def per_run_markdown(config: Any, table: Mapping[str, Any]) -> str:
    keys = [f"step{step}/{suite}" for suite in config.eval.suites for step in config.arms.checkpoints]
    lines = ["## Per run: successes / episodes (mean episode length in steps)", "",
             "| fit | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    for fit, cells in table["runs"].items():
        lines.append(f"| {fit} | " + " | ".join(
            f"{cells[k]['successes']}/{cells[k]['episodes']} ({cells[k]['mean_steps']:.0f})" if k in cells else "-"
            for k in keys) + " |")
    if table["nominal_agreement"]:
        lines += ["", f"Nominal outcomes that agree on the same initial states (step {table['agreement_step']}):",
                  "", "| runs | agreement |", "|---|---:|"]
        lines += [f"| {name} | {100 * value:.1f}% |" for name, value in table["nominal_agreement"].items()]
    return "\n".join(lines) + "\n"


def costs(out: Path, layout: Any) -> dict[str, dict[str, float]]:
    """Per job kind (evaluations and merges per suite), over every job of the layout done under ``out``: how many
    jobs, and the seconds their last run took (``done.json``), in all and per job."""
    import json

    suites = layout.suites_by_job()
    by_kind: dict[str, list[float]] = defaultdict(list)
    for name in layout.jobs():
        done = Path(out) / name / "done.json"
        if done.is_file():
            record = json.loads(done.read_text())
            kind = record["kind"]
            by_kind[f"{kind} ({suites[name]})" if name in suites else kind].append(float(record.get("seconds", 0.0)))
    return {kind: {"jobs": len(v), "seconds": float(sum(v)), "median_seconds": float(np.median(v))}
            for kind, v in sorted(by_kind.items())}


def costs_markdown(table: Mapping[str, Mapping[str, float]]) -> str:
    lines = ["## What each kind of job cost (the last run of each, from its done.json)", "",
             "| kind | jobs | seconds in all | median seconds per job |", "|---|---:|---:|---:|"]
    lines += [f"| {kind} | {c['jobs']} | {c['seconds']:.0f} | {c['median_seconds']:.1f} |" for kind, c in table.items()]
    return "\n".join(lines) + "\n"


def write_report(config: Any, layout: Any, out: Path, inputs: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Analyse, then write ``report.md``, ``results.json`` and the figures under ``out`` (the experiment's root);
    returns their paths."""
    out = Path(out)
    results = analyse(config, layout, inputs)
    results["costs"] = costs(out, layout)
    results["per_run"] = per_run(config, layout, inputs)
    write_json_atomic(out / "results.json", results)
    paths = figures(config, results, out)
    write_atomic(out / "report.md", markdown(config, results) + "\n" + per_run_markdown(config, results["per_run"])
                 + "\n" + costs_markdown(results["costs"])
                 + f"\n![dose response]({Path(paths['dose_response']).name})\n\n"
                   f"![endpoints]({Path(paths['endpoints']).name})\n"
                 + (f"\n![the difference against the training step]({Path(paths['budget']).name})\n"
                    if "budget" in paths else ""))
    return {"report": str(out / "report.md"), "results": str(out / "results.json"), **paths}


__all__ = ["analyse", "budget_series", "compare", "contrast", "markdown", "outcome_table", "write_report"]
