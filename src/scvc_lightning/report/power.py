"""Power before running: the design of a held-out experiment chosen from a pilot's measured spread.

The experiment's endpoint is the paired difference ``D`` (method minus control, percentage points) on one bucket,
averaged over training seeds, camera cells, initial states (trials) and checkpoints. Its interval is the paired
hierarchical bootstrap of :func:`scvc_lightning.stats.hierarchical_bootstrap`. How wide that interval will be
depends on the design: ``S`` seeds per arm, ``C`` camera cells per bucket, ``K`` initial states per cell and ``M``
evaluated checkpoints. This module

1. estimates the **variance components** of ``D`` from a pilot's records, the crossed random-effects model

       D[s, c, k] = mu + a[s] + b[c] + ab[s, c] + e[s, c, k]

   (seed, cell, seed-by-cell, episode; the episode term holds the binomial noise of both arms and whatever the
   initial state adds), by the expected mean squares of the balanced two-way layout with ``K`` replicates
   (negative estimates are set to zero), and the correlation of an episode's residual between two checkpoints of
   one run (``M`` checkpoints shrink the episode term to ``(1 + (M - 1) rho) / M`` of one checkpoint's);
2. gives each candidate design's variance in closed form,
   ``Var = s2_seed / S + s2_cell / C + s2_seed_cell / (S C) + s2_episode(M) / (S C K)``,
   and its normal half-width ``z sqrt(Var)``;
3. **simulates** the interval itself: data sets drawn from the fitted model (Gaussian seed and cell effects, the
   episode term resampled from the pilot's own standardised residuals, so its discrete shape is kept), each put
   through the hierarchical bootstrap the report uses; the mean half-width and the coverage of the true mean say
   how the percentile interval behaves at that design (it is wider than the normal one, most with few seeds:
   resampling the cells and trials of a crossed design counts the lower levels' noise again, and the seed level
   is inflated by sqrt(S / (S - 1)); the design is chosen on the simulated width, not the closed form);
4. prices each design with the pilot's measured job costs (a fit; an evaluated episode) and chooses the cheapest
   design whose simulated half-width is at most the target within the budget, or, when none is, the narrowest
   within the budget, and says so.

What the model leaves out, stated where it is used: the initial state's effect shared by the cells of one trial
group is folded into the episode term; checkpoints change the episode term only; the costs are the pilot recipe's
(another number of steps costs in proportion).
"""

from __future__ import annotations

import itertools
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from scvc_lightning.cameras import NOMINAL_BUCKET
from scvc_lightning.errors import SCVCError
from scvc_lightning.runs import write_atomic, write_json_atomic
from scvc_lightning.stats import hierarchical_bootstrap, normal_quantile


class PilotError(SCVCError, ValueError):
    """A pilot that cannot estimate what the power simulation needs (too few seeds, missing evaluations)."""


@dataclass(frozen=True)
class Components:
    """Variance components of the paired difference, in squared percentage points, and the pilot's shape."""

    mean: float
    seed: float
    cell: float
    seed_cell: float
    episode: float                 # the residual variance of one checkpoint's episode
    checkpoint_correlation: float  # rho: the correlation of an episode's residual between two checkpoints
    pilot_shape: tuple[int, int, int, int]  # (checkpoints, seeds, cells, trials)
    cell_estimable: bool = True    # False with one cell: the cell terms are then zero and folded elsewhere
    residuals: tuple[float, ...] = field(default=(), repr=False)  # standardised episode residuals of the pilot

    def episode_at(self, checkpoints: int) -> float:
        """The episode term of the mean over ``checkpoints`` checkpoints of one run."""
        rho = self.checkpoint_correlation
        return self.episode * (1.0 + (checkpoints - 1) * rho) / checkpoints

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out.pop("residuals")
        out["pilot_shape"] = dict(zip(("checkpoints", "seeds", "cells", "trials"), self.pilot_shape))
        return out


def _mean_squares(d: np.ndarray) -> dict[str, float]:
    """The mean squares of a balanced (S, C, K) two-way layout with K replicates per (seed, cell)."""
    num_seeds, num_cells, num_trials = d.shape
    grand = d.mean()
    seed_means, cell_means, sc_means = d.mean((1, 2)), d.mean((0, 2)), d.mean(2)
    ms = {"error": float(((d - sc_means[..., None]) ** 2).sum() / (num_seeds * num_cells * (num_trials - 1)))}
    ms["seed"] = float(num_cells * num_trials * ((seed_means - grand) ** 2).sum() / (num_seeds - 1))
    if num_cells > 1:
        ms["cell"] = float(num_seeds * num_trials * ((cell_means - grand) ** 2).sum() / (num_cells - 1))
        inter = sc_means - seed_means[:, None] - cell_means[None, :] + grand
        ms["seed_cell"] = float(num_trials * (inter ** 2).sum() / ((num_seeds - 1) * (num_cells - 1)))
    return ms


def estimate_components(differences: np.ndarray) -> Components:
    """The components of :class:`Components` from a pilot's ``(M, S, C, K)`` differences (checkpoints, seeds,
    cells, trials; points). Needs at least 2 seeds and 2 trials; with 1 cell the cell terms are not estimable
    (zero, and the seed-by-cell term is folded into the seed one)."""
    d = np.asarray(differences, dtype=np.float64)
    if d.ndim != 4:
        raise PilotError(f"differences must be (checkpoints, seeds, cells, trials), got shape {d.shape}")
    num_ckpt, num_seeds, num_cells, num_trials = d.shape
    if num_seeds < 2 or num_trials < 2 or num_ckpt < 1 or num_cells < 1:
        raise PilotError(f"a pilot needs at least 2 seeds and 2 trials per cell to separate the seed spread from "
                         f"the episode noise, got {num_seeds} seeds and {num_trials} trials. Fix: run the pilot "
                         "with grid.seeds of 2 or more and eval trials of 2 or more")
    if not np.isfinite(d).all():
        raise PilotError("the pilot's differences must be finite")
    averaged = d.mean(0)
    ms = _mean_squares(averaged)
    episode_m = ms["error"]
    if num_cells > 1:
        seed_cell = max(0.0, (ms["seed_cell"] - ms["error"]) / num_trials)
        seed = max(0.0, (ms["seed"] - ms["seed_cell"]) / (num_cells * num_trials))
        cell = max(0.0, (ms["cell"] - ms["seed_cell"]) / (num_seeds * num_trials))
    else:
        seed_cell = cell = 0.0
        seed = max(0.0, (ms["seed"] - ms["error"]) / num_trials)
    episode_1 = float(np.mean([_mean_squares(d[m])["error"] for m in range(num_ckpt)]))
    if num_ckpt > 1 and episode_1 > 0:
        rho = float(np.clip((num_ckpt * episode_m / episode_1 - 1.0) / (num_ckpt - 1), 0.0, 1.0))
    else:
        rho = 1.0  # one checkpoint measured: assume more checkpoints repeat it (no gain claimed)
    resid = (averaged - averaged.mean(2, keepdims=True)).ravel()
    scale = resid.std()
    standardised = tuple((resid / scale).tolist()) if scale > 0 else (0.0,)
    return Components(mean=float(d.mean()), seed=seed, cell=cell, seed_cell=seed_cell, episode=episode_1,
                      checkpoint_correlation=rho, pilot_shape=(num_ckpt, num_seeds, num_cells, num_trials),
                      cell_estimable=num_cells > 1, residuals=standardised)


def pool_components(parts: Sequence[Components], endpoint: Components) -> Components:
    """The components averaged over several buckets' estimates (``parts``, the endpoint's among them), with the
    endpoint's mean and shape: a 3-seed pilot estimates each bucket's seed and cell spread with a few degrees of
    freedom (often zero after truncation); their mean over the buckets of one scene is steadier."""
    if not parts:
        raise PilotError("pooling needs at least one bucket's components")
    mean_of = lambda name: float(np.mean([getattr(c, name) for c in parts]))  # noqa: E731
    return Components(mean=endpoint.mean, seed=mean_of("seed"), cell=mean_of("cell"), seed_cell=mean_of("seed_cell"),
                      episode=mean_of("episode"), checkpoint_correlation=mean_of("checkpoint_correlation"),
                      pilot_shape=endpoint.pilot_shape, cell_estimable=all(c.cell_estimable for c in parts),
                      residuals=tuple(x for c in parts for x in c.residuals))


@dataclass(frozen=True, order=True)
class Design:
    """Seeds per arm, camera cells per bucket, initial states per cell, evaluated checkpoints."""

    seeds: int
    cells: int
    trials: int
    checkpoints: int = 1

    def __post_init__(self) -> None:
        if min(self.seeds, self.cells, self.trials, self.checkpoints) < 1 or self.seeds < 2:
            raise PilotError(f"a design needs at least 2 seeds and 1 cell, trial and checkpoint, got {self}")


def expected_variance(components: Components, design: Design) -> float:
    """The closed-form variance of the design's mean difference (squared points)."""
    s, c, k = design.seeds, design.cells, design.trials
    return (components.seed / s + components.cell / c + components.seed_cell / (s * c)
            + components.episode_at(design.checkpoints) / (s * c * k))


def normal_half_width(components: Components, design: Design, confidence: float = 0.95) -> float:
    return float(normal_quantile(confidence) * np.sqrt(expected_variance(components, design)))


@dataclass(frozen=True)
class Simulated:
    """What the hierarchical bootstrap gave over simulated data sets of one design."""

    mean_half_width: float
    low_half_width: float   # 10th percentile over the simulations
    high_half_width: float  # 90th percentile
    coverage: float         # share of intervals that held the true mean
    simulations: int


def simulate_design(components: Components, design: Design, *, simulations: int = 200, resamples: int = 1000,
                    confidence: float = 0.95, seed: int = 0) -> Simulated:
    """Draw ``simulations`` data sets of ``design`` from the fitted model and bootstrap each as the report does
    (seeds, cells and trials resampled; initial states per cell, the episode term being independent)."""
    rng = np.random.default_rng(seed)
    s, c, k = design.seeds, design.cells, design.trials
    pool = np.asarray(components.residuals)
    episode_sd = np.sqrt(components.episode_at(design.checkpoints))
    half, covered = [], 0
    groups = [[(0, j) for j in range(c)]]
    for i in range(simulations):
        d = (components.mean + rng.normal(0, np.sqrt(components.seed), (s, 1, 1))
             + rng.normal(0, np.sqrt(components.cell), (1, c, 1))
             + rng.normal(0, np.sqrt(components.seed_cell), (s, c, 1))
             + episode_sd * rng.choice(pool, size=(s, c, k)))
        result = hierarchical_bootstrap([d], trial_groups=groups, num_resamples=resamples, seed=i,
                                        confidence=confidence)
        half.append((result.high - result.low) / 2.0)
        covered += result.low <= components.mean <= result.high
    half_arr = np.asarray(half)
    return Simulated(mean_half_width=float(half_arr.mean()), low_half_width=float(np.quantile(half_arr, 0.1)),
                     high_half_width=float(np.quantile(half_arr, 0.9)), coverage=covered / simulations,
                     simulations=simulations)


@dataclass(frozen=True)
class Costs:
    """Job-seconds of the pilot's recipe: one arm's fit, one evaluated episode; the episodes an evaluation runs
    besides the endpoint's design (the nominal camera), the buckets it evaluates, the arms and parallel jobs."""

    fit_seconds: float
    episode_seconds: float
    buckets: int
    fixed_episodes: int = 0
    arms: int = 2
    parallel: int = 1

    def job_seconds(self, design: Design) -> float:
        episodes = design.cells * design.trials * self.buckets + self.fixed_episodes
        return self.arms * design.seeds * (self.fit_seconds + design.checkpoints * episodes * self.episode_seconds)

    def wall_hours(self, design: Design) -> float:
        return self.job_seconds(design) / self.parallel / 3600.0


def candidate_designs(seeds: Iterable[int], cells: Iterable[int], trials: Iterable[int],
                      checkpoints: Iterable[int]) -> list[Design]:
    return [Design(*x) for x in itertools.product(sorted(set(seeds)), sorted(set(cells)), sorted(set(trials)),
                                                  sorted(set(checkpoints)))]


def choose_design(components: Components, costs: Costs, designs: Sequence[Design], *, target: float,
                  budget_hours: float, simulations: int = 200, resamples: int = 1000, confidence: float = 0.95,
                  seed: int = 0, progress: bool = False) -> dict[str, Any]:
    """Every design's closed-form and simulated half-width and cost; the chosen one (cheapest at or under
    ``target`` within ``budget_hours`` of wall time, else the narrowest within it). Designs over the budget are
    listed with their closed form only."""
    rows = []
    iterator = designs
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(designs, desc="designs", unit="design")
    for design in iterator:
        row = {**asdict(design), "wall_hours": costs.wall_hours(design), "job_hours": costs.job_seconds(design) / 3600,
               "normal_half_width": normal_half_width(components, design, confidence)}
        if row["wall_hours"] <= budget_hours:
            row["simulated"] = asdict(simulate_design(components, design, simulations=simulations,
                                                      resamples=resamples, confidence=confidence, seed=seed))
        rows.append(row)
    within = [r for r in rows if "simulated" in r]
    if not within:
        raise PilotError(f"no candidate design fits in {budget_hours} h (the cheapest needs "
                         f"{min(r['wall_hours'] for r in rows):.2f} h). Fix: raise --budget-hours or offer fewer "
                         "seeds, cells, trials or checkpoints")
    meeting = [r for r in within if r["simulated"]["mean_half_width"] <= target]
    if meeting:
        chosen = min(meeting, key=lambda r: (r["wall_hours"], r["simulated"]["mean_half_width"]))
    else:
        chosen = min(within, key=lambda r: (r["simulated"]["mean_half_width"], r["wall_hours"]))
    return {"target": target, "budget_hours": budget_hours, "confidence": confidence,
            "target_reached": bool(meeting), "chosen": chosen, "designs": rows}


# ---------------------------------------------------------------------------------------------------------------
# the pilot: an experiment directory's records


def pilot_differences(config: Any, layout: Any, jobs: Mapping[str, Any], out: str | Path, *, bucket: str,
                      lambda_cv: float, variant: str | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """(M, S, C, K) method-minus-control points of ``bucket`` from the evaluations done under ``out``, and what
    they were read from. ``config``, ``layout`` and ``jobs`` (name -> job) are the pilot experiment's."""
    from scvc_lightning.jobs import outputs, status
    from scvc_lightning.report.experiment import arm_array, outcome_table

    variant = variant or next(iter(config.grid.variants))
    if variant not in config.grid.variants:
        raise PilotError(f"the pilot has no variant {variant!r}; it has {sorted(config.grid.variants)}")
    lambdas = config.grid.variants[variant].lambdas
    if 0.0 not in lambdas or lambda_cv not in lambdas or lambda_cv == 0.0:
        raise PilotError(f"variant {variant!r} has lambdas {list(lambdas)}: it needs its control (0) and "
                         f"lambda {lambda_cv}. Fix: pass --lambda with one of {[x for x in lambdas if x]}")
    wanted = [ev for ev in layout.evaluations() if ev.arm.variant == variant and ev.arm.lambda_cv in (0.0, lambda_cv)
              and ev.arm.seed in config.grid.seeds]
    missing = [ev.result_job for ev in wanted if status(out, jobs[ev.result_job]) != "done"]
    if missing:
        raise PilotError(f"{len(missing)} evaluations of the pilot are not done under {out} (first: {missing[0]}). "
                         f"Fix: finish the pilot (scvc experiment run ... --out {out}; it resumes)")
    inputs = {ev.result_job: outputs(out, ev.result_job) for ev in wanted}
    table = outcome_table(layout, inputs, wanted)
    if not any(key[4] == bucket for key in table):
        raise PilotError(f"the pilot did not evaluate bucket {bucket!r}; it has "
                         f"{sorted({key[4] for key in table})}")
    seeds, steps = tuple(config.grid.seeds), list(config.arms.checkpoints)
    per_step = []
    for step in steps:
        yc, cells, groups = arm_array(table, variant, 0.0, seeds, [step], bucket)
        ym, _, _ = arm_array(table, variant, lambda_cv, seeds, [step], bucket)
        per_step.append(100.0 * (ym - yc))
    source = {"variant": variant, "lambda": lambda_cv, "bucket": bucket, "seeds": list(seeds), "checkpoints": steps,
              "cells": cells, "trial_groups": len(set(groups)), "out": str(out),
              "buckets": sorted({key[4] for key in table if key[4] != NOMINAL_BUCKET}),
              "num_buckets": len({key[4] for key in table if key[4] != NOMINAL_BUCKET})}
    return np.stack(per_step), source


def pilot_costs(layout: Any, out: str | Path, *, buckets: int, parallel: int, arms: int,
                nominal_trials: int = 0) -> Costs:
    """The pilot's job-seconds: the median fit, and an episode as its bucket evaluations ran (their parts' and
    merges' seconds over their episodes)."""
    from scvc_lightning.evaluation.records import read_records
    from scvc_lightning.jobs import DONE_FILENAME

    fits, eval_seconds, episodes = [], 0.0, 0
    for arm in layout.arms:
        done = Path(out) / arm.fit_job / DONE_FILENAME
        if done.is_file():
            fits.append(float(json.loads(done.read_text()).get("seconds", 0.0)))
        for ev in layout.evaluations(arm):
            if ev.suite != "buckets":
                continue
            names = [*ev.part_jobs, *([ev.merge_job] if ev.merge_job else [])]
            records = [Path(out) / name / DONE_FILENAME for name in names]
            if not all(r.is_file() for r in records):
                continue
            eval_seconds += sum(float(json.loads(r.read_text()).get("seconds", 0.0)) for r in records)
            result = json.loads(records[-1].read_text())["outputs"]
            episodes += len(read_records(Path(result["run"]) / "episodes.jsonl"))
    if not fits or not episodes:
        raise PilotError(f"the pilot under {out} has no finished fit or bucket evaluation to price a design from")
    return Costs(fit_seconds=float(np.median(fits)), episode_seconds=eval_seconds / episodes, buckets=buckets,
                 fixed_episodes=nominal_trials, arms=arms, parallel=parallel)


def markdown(summary: Mapping[str, Any]) -> str:
    comp, cost, chosen = summary["components"], summary["costs"], summary["choice"]["chosen"]
    shape = comp["pilot_shape"]
    lines = [f"# Power of the paired hierarchical interval: {summary['source']['bucket']}, lambda "
             f"{summary['source']['lambda']} against its control", "",
             f"Pilot: {shape['seeds']} seeds x {shape['cells']} cells x {shape['trials']} trials x "
             f"{shape['checkpoints']} checkpoints; mean difference {comp['mean']:+.1f} points. Components: "
             + (f"the mean over {len(summary['source']['pooled_buckets'])} buckets' estimates (the endpoint's own "
                f"below)" if summary["source"].get("pooled_buckets") else "the endpoint's own") + ".", "",
             "| component | variance (points^2) | sd (points) |" + (" endpoint alone: variance |"
                                                                   if summary.get("endpoint_components") else ""),
             "|---|---:|---:|" + ("---:|" if summary.get("endpoint_components") else "")]
    own = summary.get("endpoint_components")
    for name in ("seed", "cell", "seed_cell", "episode"):
        lines.append(f"| {name} | {comp[name]:.1f} | {np.sqrt(comp[name]):.1f} |"
                     + (f" {own[name]:.1f} |" if own else ""))
    lines += ["", f"Checkpoint correlation of an episode's residual: {comp['checkpoint_correlation']:.2f}"
                  + ("" if shape["checkpoints"] > 1 else " (one checkpoint in the pilot: assumed)") + ".",
              f"Costs (job-seconds measured in the pilot): a fit of {summary['source'].get('arm_steps', '?')} steps "
              f"{cost['fit_seconds']:.0f} s, an episode {cost['episode_seconds']:.2f} s, "
              f"{cost['buckets']} buckets evaluated, {cost['arms']} arms, {cost['parallel']} jobs at a time.", "",
              f"| seeds | cells | trials | checkpoints | wall h | normal half-width | simulated half-width (10-90%) "
              f"| coverage |", "|---:|---:|---:|---:|---:|---:|---|---:|"]
    for r in summary["choice"]["designs"]:
        sim = r.get("simulated")
        mark = " **chosen**" if r is chosen or r == chosen else ""
        sim_text = (f"{sim['mean_half_width']:.1f} ({sim['low_half_width']:.1f}-{sim['high_half_width']:.1f})"
                    if sim else "over budget")
        cover = f"{sim['coverage']:.2f}" if sim else ""
        lines.append(f"| {r['seeds']} | {r['cells']} | {r['trials']} | {r['checkpoints']} | {r['wall_hours']:.2f} "
                     f"| {r['normal_half_width']:.1f} | {sim_text}{mark} | {cover} |")
    verdict = ("reaches" if summary["choice"]["target_reached"] else "does NOT reach")
    lines += ["", f"Chosen: {chosen['seeds']} seeds x {chosen['cells']} cells x {chosen['trials']} trials x "
                  f"{chosen['checkpoints']} checkpoints, {chosen['wall_hours']:.2f} h; it {verdict} the target "
                  f"half-width of {summary['choice']['target']} points within {summary['choice']['budget_hours']} h."]
    return "\n".join(lines) + "\n"


def figure(summary: Mapping[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in summary["choice"]["designs"] if "simulated" in r]
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    hours = [r["wall_hours"] for r in rows]
    ax.scatter(hours, [r["simulated"]["mean_half_width"] for r in rows], c=[r["seeds"] for r in rows],
               cmap="viridis", s=22, label="simulated (colour: seeds)")
    ax.scatter(hours, [r["normal_half_width"] for r in rows], marker="x", color="grey", s=14, label="normal")
    chosen = summary["choice"]["chosen"]
    ax.scatter([chosen["wall_hours"]], [chosen["simulated"]["mean_half_width"]], s=120, facecolors="none",
               edgecolors="red", label="chosen")
    ax.axhline(summary["choice"]["target"], color="red", ls="--", lw=1, label="target")
    ax.set_xlabel("wall hours (pilot costs)")
    ax.set_ylabel("expected half-width (points)")
    ax.set_title(f"{summary['source']['bucket']}: lambda {summary['source']['lambda']} vs control")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_power(summary: Mapping[str, Any], out_dir: str | Path) -> dict[str, str]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out_dir / "power.json", summary)
    write_atomic(out_dir / "power.md", markdown(summary))
    return {"json": str(out_dir / "power.json"), "markdown": str(out_dir / "power.md"),
            "figure": str(figure(summary, out_dir / "power.png"))}


__all__ = ["Components", "Costs", "Design", "PilotError", "Simulated", "candidate_designs", "choose_design",
           "estimate_components", "expected_variance", "normal_half_width", "pilot_costs", "pilot_differences",
           "pool_components",
           "simulate_design", "write_power"]
