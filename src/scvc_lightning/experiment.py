"""``scvc experiment plan|run``: the held-out viewpoint experiment as a grid of seeds x lambdas x recipes.

    scvc experiment plan configs/experiment/grid_lift.yaml [--out DIR]     # the jobs, their cost, what is done
    scvc experiment run configs/experiment/grid_lift.yaml --out DIR        # submit them (submitit), then the report

An experiment YAML (``configs/experiment/grid_lift.yaml`` documents every key) names training ``seeds`` (at least
3), recipe ``variants`` (overlays on one base fit config) with their ``lambdas`` (0 is each variant's control),
the checkpoints to evaluate, two evaluation suites (the nominal camera; the carve buckets), and the endpoints,
fixed before anything is evaluated. :func:`plan` turns it into jobs (:mod:`scvc_lightning.jobs`), in order:

==================  ============================================================================================
``data/<name>``     adopt rendered shards (leak guard rerun, index hashed) or render them
``reference``       adopt the reference checkpoint (single-view) or fit it
``fit/<v>/lambda<l>/seed<s>``   ``scvc fit`` from the reference: the variant's overlays, ``model.lambda_cv: l``,
                    seed s for data order, noise draws and anything new (``seed_everything``, ``model.noise_seed``,
                    ``data.seed``); the fits of a variant differ in lambda and seed only (checked at planning)
``eval/<v>/lambda<l>/seed<s>/step<N>/<suite>/part<i>``  ``scvc eval`` of the step-N checkpoint, one part of
                    ``eval.parts`` (a job array); the same cells and initial states in every arm
``merge/...``       the parts joined into one run directory (``scvc eval --merge``)
``report``          statistics (:mod:`scvc_lightning.report.experiment`): per-seed, per-checkpoint and averaged
                    tables, the paired hierarchical intervals beside the cell-only ones, the endpoints, rliable's
                    estimates, the guard; ``report.md``, ``results.json`` and figures
==================  ============================================================================================

:mod:`scvc_lightning.executor` submits them through submitit (``executor.kind``: ``local`` here, ``slurm`` on a
cluster). Every job keeps today's semantics: done jobs are skipped, a cut-off fit resumes from its ``last.ckpt`` and
an evaluation part from its ``episodes.jsonl``, changed settings are refused by name. Paths in an experiment YAML
are relative to it.
"""

from __future__ import annotations

import copy
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import yaml

from scvc_lightning.cameras import NOMINAL_BUCKET
from scvc_lightning.jobs import Job
from scvc_lightning.runs import sha256_file

SUITES = ("nominal", "buckets")
SEED_KEYS = ("seed_everything", "model.noise_seed", "data.seed")  # what a training seed sets
MIN_SEEDS = 3


class ExperimentError(ValueError):
    """An experiment config or run directory that cannot be used; the message names the problem and the fix."""


def deep_merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``override`` merged in: mappings recursively, everything else replaced."""
    out = copy.deepcopy(dict(base))
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def flatten(d: Mapping[str, Any], prefix: str = "", lists: bool = False) -> dict[str, Any]:
    """Nested mappings as dotted keys; with ``lists``, non-empty lists too (``trainer.callbacks.2.init_args``)."""
    out: dict[str, Any] = {}
    items = enumerate(d) if isinstance(d, list) else d.items()
    for key, value in items:
        name = f"{prefix}{key}"
        nested = (isinstance(value, Mapping) or (lists and isinstance(value, list))) and bool(value)
        out.update(flatten(value, name + ".", lists) if nested else {name: value})
    return out


def lambda_tag(value: float) -> str:
    return f"lambda{float(value):g}"


# ----------------------------------------------------------------------------------------------------------------
# Config


@dataclass(frozen=True)
class ExperimentConfig:
    """A resolved experiment YAML; paths are absolute."""

    path: Path
    data: dict[str, dict[str, Any]]  # name -> {"shards": dir} or {"render": yaml, "settings": {...}}
    reference: dict[str, Any]  # {"init": ckpt} or {"overlays": [...], "steps": n}
    arms: dict[str, Any]  # base, steps, checkpoints, batch_size, val_every, ...
    seeds: tuple[int, ...]
    aa_seeds: tuple[int, ...]
    variants: dict[str, dict[str, Any]]  # name -> {"overlays": [...], "lambdas": [...], "data": name}
    eval: dict[str, Any]  # base, settings, nominal_trials, parts, seed
    endpoints: dict[str, Any]
    stats: dict[str, Any]
    executor: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"config": str(self.path), "data": self.data, "reference": self.reference, "arms": self.arms,
                "seeds": list(self.seeds), "aa_seeds": list(self.aa_seeds), "variants": self.variants,
                "eval": self.eval, "endpoints": self.endpoints, "stats": self.stats}


_ARM_DEFAULTS = {"batch_size": 16, "val_every": 250, "limit_val_batches": None, "guard_max_batches": None,
                 "ema_decay": 0.999, "num_workers": 0, "threads": 1}
_EVAL_DEFAULTS = {"settings": {}, "nominal_trials": 30, "parts": 1, "seed": 0, "suites": list(SUITES)}


def _path(root: Path, value: Any, where: str, *, must_exist: bool = True, kind: str = "file") -> str:
    if not isinstance(value, str):
        raise ExperimentError(f"{where}: expected a path, got {value!r}")
    path = Path(value) if Path(value).is_absolute() else (root / value).resolve()
    if must_exist and not (path.is_file() if kind == "file" else path.is_dir()):
        raise ExperimentError(f"{where}: no {kind} at {path}; paths in an experiment YAML are relative to the YAML")
    return str(path)


def _paths(root: Path, value: Any, where: str) -> list[str]:
    values = [] if value is None else [value] if isinstance(value, str) else value
    if not isinstance(values, list):
        raise ExperimentError(f"{where}: expected a path or a list of paths, got {value!r}")
    return [_path(root, v, where) for v in values]


def _int(where: str, value: Any, minimum: int = 1) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ExperimentError(f"{where} must be an integer >= {minimum}, got {value!r}")
    return value


def _keys(where: str, data: Mapping[str, Any], allowed: set[str]) -> None:
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ExperimentError(f"{where}: unknown key(s) {unknown}; the keys are {sorted(allowed)}")


def load_experiment(path: str | Path) -> ExperimentConfig:
    """Parse and validate an experiment YAML (module docstring)."""
    path = Path(path).resolve()
    if not path.is_file():
        raise ExperimentError(f"experiment config {str(path)!r} does not exist; the shipped ones are in "
                              "configs/experiment/")
    raw = yaml.safe_load(path.read_text()) or {}
    if not isinstance(raw, Mapping):
        raise ExperimentError(f"{path}: an experiment config is a YAML mapping")
    _keys(str(path), raw, {"data", "reference", "arms", "grid", "eval", "endpoints", "stats", "executor"})
    root = path.parent
    data = {}
    for name, spec in dict(raw.get("data") or {}).items():
        _keys(f"data.{name}", spec, {"shards", "render", "settings", "workers"})
        if ("shards" in spec) == ("render" in spec):
            raise ExperimentError(f"data.{name}: give either shards (adopt rendered shards) or render (a render "
                                  "YAML to render them)")
        data[name] = ({"shards": _path(root, spec["shards"], f"data.{name}.shards", must_exist=False)}
                      if "shards" in spec else
                      {"render": _path(root, spec["render"], f"data.{name}.render"),
                       "settings": dict(spec.get("settings") or {}), "workers": _int(f"data.{name}.workers",
                                                                                     spec.get("workers", 1))})
    if not data:
        raise ExperimentError(f"{path}: data is empty; name at least one shard directory (data: {{default: "
                              "{shards: ...}}})")
    ref = dict(raw.get("reference") or {})
    _keys("reference", ref, {"init", "overlays", "steps", "data", "batch_size"})
    if "init" in ref:
        reference = {"init": _path(root, ref["init"], "reference.init")}
    else:
        reference = {"overlays": _paths(root, ref.get("overlays"), "reference.overlays"),
                     "steps": _int("reference.steps", ref.get("steps")), "data": ref.get("data", next(iter(data)))}
        if "batch_size" in ref:  # a single-view reference's own batch (rows), instead of the arms' (pairs)
            reference["batch_size"] = _int("reference.batch_size", ref["batch_size"])
    arms = {**_ARM_DEFAULTS, **dict(raw.get("arms") or {})}
    _keys("arms", arms, set(_ARM_DEFAULTS) | {"base", "steps", "checkpoints", "checkpoint_every"})
    arms["base"] = _path(root, arms.get("base"), "arms.base")
    arms["steps"] = _int("arms.steps", arms.get("steps"))
    checkpoints = sorted({_int("arms.checkpoints[]", s) for s in arms.get("checkpoints") or [arms["steps"]]})
    every = _int("arms.checkpoint_every", arms.get("checkpoint_every", checkpoints[0]))
    if any(s % every or s > arms["steps"] for s in checkpoints):
        raise ExperimentError(f"arms.checkpoints {checkpoints} must be multiples of checkpoint_every={every} and "
                              f"at most arms.steps={arms['steps']}")
    arms["checkpoints"], arms["checkpoint_every"] = checkpoints, every
    grid = dict(raw.get("grid") or {})
    _keys("grid", grid, {"seeds", "aa_seeds", "variants"})
    seeds = tuple(_int("grid.seeds[]", s, 0) for s in grid.get("seeds") or [])
    if len(set(seeds)) < MIN_SEEDS:
        raise ExperimentError(f"grid.seeds: a claim about the method needs at least {MIN_SEEDS} training seeds per "
                              f"arm, got {list(seeds)}")
    aa_seeds = tuple(_int("grid.aa_seeds[]", s, 0) for s in grid.get("aa_seeds") or [])
    if set(aa_seeds) & set(seeds) or (aa_seeds and len(aa_seeds) != len(seeds)):
        raise ExperimentError("grid.aa_seeds: as many extra control seeds as grid.seeds, none of them in grid.seeds "
                              "(the A/A comparison pairs seed i with aa seed i)")
    variants = {}
    for name, spec in dict(grid.get("variants") or {}).items():
        _keys(f"grid.variants.{name}", spec, {"overlays", "lambdas", "data"})
        lambdas = [float(x) for x in spec.get("lambdas") or []]
        if 0.0 not in lambdas or len(lambdas) < 2 or len(set(lambdas)) != len(lambdas):
            raise ExperimentError(f"grid.variants.{name}.lambdas must list the control 0 and at least one other "
                                  f"value, each once; got {lambdas}")
        source = spec.get("data", next(iter(data)))
        if source not in data:
            raise ExperimentError(f"grid.variants.{name}.data: {source!r} is not one of data {sorted(data)}")
        variants[name] = {"overlays": _paths(root, spec.get("overlays"), f"grid.variants.{name}.overlays"),
                          "lambdas": sorted(lambdas), "data": source}
    if not variants:
        raise ExperimentError("grid.variants is empty; name at least one recipe (overlays: [] is the base alone)")
    evaluation = deep_merge(_EVAL_DEFAULTS, dict(raw.get("eval") or {}))
    _keys("eval", evaluation, set(_EVAL_DEFAULTS) | {"base"})
    evaluation["base"] = _path(root, evaluation.get("base"), "eval.base")
    if "workers" in evaluation["settings"]:
        raise ExperimentError("eval.settings.workers: one process per job (the executor runs jobs side by side); "
                              "remove it")
    _int("eval.parts", evaluation["parts"])
    _int("eval.nominal_trials", evaluation["nominal_trials"])
    if not set(evaluation["suites"]) <= set(SUITES):
        raise ExperimentError(f"eval.suites must be drawn from {SUITES}, got {evaluation['suites']}")
    endpoints = dict(raw.get("endpoints") or {})
    _keys("endpoints", endpoints, {"primary", "interactions"})
    if not endpoints.get("primary"):
        raise ExperimentError("endpoints.primary: fix the primary endpoints before anything runs (the paper's: "
                              "[c2_azimuth/interp, c2_azimuth/extrap])")
    for axis, spec in dict(endpoints.get("interactions") or {}).items():
        if set(spec) != {"held_out", "in_dist"}:
            raise ExperimentError(f"endpoints.interactions.{axis}: give held_out and in_dist buckets")
    stats = {"resamples": 10_000, "seed": 0, "confidence": 0.95, **dict(raw.get("stats") or {})}
    executor = {"kind": "local", "max_parallel": 2, "timeout_min": 24 * 60, "slurm": {},
                **dict(raw.get("executor") or {})}
    config = ExperimentConfig(path, data, reference, arms, seeds, aa_seeds, variants, evaluation, endpoints, stats,
                              executor)
    check_fits_differ_in_lambda_and_seed(config)
    return config


# ----------------------------------------------------------------------------------------------------------------
# The plan


def fit_overlay(config: ExperimentConfig, variant: str, lam: float, seed: int) -> dict[str, Any]:
    """What the experiment sets on top of the base and the variant's overlays for one arm fit."""
    a = config.arms
    return {"seed_everything": seed, "model": {"lambda_cv": float(lam), "noise_seed": seed, "single_view": False},
            "data": {"seed": seed, "batch_size": a["batch_size"], "num_workers": a["num_workers"]},
            "trainer": {"max_steps": a["steps"], "val_check_interval": a["val_every"],
                        "check_val_every_n_epoch": None}}


def merged_fit_config(config: ExperimentConfig, variant: str, lam: float, seed: int) -> dict[str, Any]:
    merged: dict[str, Any] = {}
    for path in [config.arms["base"], *config.variants[variant]["overlays"]]:
        merged = deep_merge(merged, yaml.safe_load(Path(path).read_text()) or {})
    return deep_merge(merged, fit_overlay(config, variant, lam, seed))


def check_fits_differ_in_lambda_and_seed(config: ExperimentConfig) -> None:
    """The fits of one variant share everything but lambda and the training seed (paper Sec. V-C)."""
    for variant, spec in config.variants.items():
        runs = [(lam, s) for lam in spec["lambdas"] for s in config.seeds]
        base = flatten(merged_fit_config(config, variant, *runs[0]))
        for lam, s in runs[1:]:
            other = flatten(merged_fit_config(config, variant, lam, s))
            differing = sorted(k for k in set(base) | set(other) if base.get(k) != other.get(k))
            if not set(differing) <= {"model.lambda_cv", *SEED_KEYS}:
                raise ExperimentError(f"variant {variant}: the fits of lambda {lam}, seed {s} and lambda "
                                      f"{runs[0][0]}, seed {runs[0][1]} differ in {differing}, beyond lambda and seed")


def _eval_modules(settings: Mapping[str, Any]):
    """(config class, evaluation module) of an evaluation's settings: LIBERO-Plus for ``benchmark: liberoplus``."""
    from scvc_lightning.evaluation import driver

    return driver.config_class(settings), driver


def eval_config_dict(config: ExperimentConfig, suite: str) -> dict[str, Any]:
    """The ``scvc eval`` settings of one suite (``nominal`` or ``buckets``), validated. The base eval YAML decides
    the benchmark: robosuite's carve cells (``configs/eval.yaml``) or the official LIBERO-Plus camera tasks
    (``benchmark: liberoplus``, e.g. of given ``base_tasks``; a bucket without a tuple among them is left out and
    named by the evaluation's summary)."""
    from scvc_lightning.protocol import CarveSpec

    base = yaml.safe_load(Path(config.eval["base"]).read_text()) or {}
    config_class, _ = _eval_modules({**base, **config.eval["settings"]})
    data = config_class.from_dict(dict(base), str(config.eval["base"])).to_dict()
    data.update({k: v for k, v in config.eval["settings"].items()})
    data["seed"] = config.eval["seed"]
    data["workers"] = 1  # parallelism is the executor's: one job, one process
    if suite == "nominal":
        data.update({"buckets": [NOMINAL_BUCKET], "trials": config.eval["nominal_trials"]})
    else:
        carve = data.get("carve")
        spec = CarveSpec.from_yaml(carve) if carve else CarveSpec.default()
        data["buckets"] = list(spec.bucket_names) if data.get("buckets") in (None, "all") else [
            b for b in data["buckets"] if b != NOMINAL_BUCKET]
    config_class.from_dict(data, f"eval ({suite})")
    return data


def arm_runs(config: ExperimentConfig) -> list[tuple[str, float, int]]:
    """(variant, lambda, seed) of every fit, the A/A control seeds last."""
    runs = [(v, lam, s) for v, spec in config.variants.items() for lam in spec["lambdas"] for s in config.seeds]
    first = next(iter(config.variants))
    return runs + [(first, 0.0, s) for s in config.aa_seeds]


def fit_name(variant: str, lam: float, seed: int) -> str:
    return f"fit/{variant}/{lambda_tag(lam)}/seed{seed}"


def result_job(fit: str, step: int, suite: str, num_parts: int) -> str:
    """The job whose run directory holds the whole evaluation of one checkpoint and suite."""
    run = f"{fit.replace('fit/', 'eval/', 1)}/step{step}/{suite}"
    return run.replace("eval/", "merge/", 1) if num_parts > 1 else f"{run}/part0"


def plan(config: ExperimentConfig) -> list[Job]:
    """Every job of the experiment, in dependency order (module docstring)."""
    jobs: list[Job] = []
    for name, spec in config.data.items():
        jobs.append(Job(f"data/{name}", "adopt_shards" if "shards" in spec else "render", dict(spec)))
    if "init" in config.reference:
        jobs.append(Job("reference", "adopt_reference",
                        {"ckpt": config.reference["init"], "sha256": sha256_file(config.reference["init"])}))
    else:
        ref = config.reference
        settings = {"configs": [config.arms["base"], *ref["overlays"]], "steps": ref["steps"],
                    "overlay": {**fit_overlay(config, "", 0.0, 0), "model": {"lambda_cv": 0.0, "single_view": True,
                                                                           "noise_seed": 0}},
                    "checkpoints": [ref["steps"]], "arms": {k: config.arms[k] for k in _ARM_DEFAULTS}}
        settings["overlay"]["trainer"]["max_steps"] = ref["steps"]
        if "batch_size" in ref:
            settings["overlay"]["data"]["batch_size"] = ref["batch_size"]
        jobs.append(Job("reference", "fit", settings, needs=(f"data/{ref['data']}",), cost=f"{ref['steps']} steps"))
    suites = {suite: eval_config_dict(config, suite) for suite in config.eval["suites"]}
    num_parts = config.eval["parts"]
    for variant, lam, seed in arm_runs(config):
        spec = config.variants[variant]
        fit = fit_name(variant, lam, seed)
        configs = [config.arms["base"], *spec["overlays"]]
        jobs.append(Job(fit, "fit", {"configs": configs, "configs_sha256": [sha256_file(c) for c in configs],
                                     "overlay": fit_overlay(config, variant, lam, seed),
                                     "checkpoints": config.arms["checkpoints"],
                                     "arms": {k: config.arms[k] for k in (*_ARM_DEFAULTS, "checkpoint_every")}},
                        needs=(f"data/{spec['data']}", "reference"), cost=f"{config.arms['steps']} steps"))
        for step in config.arms["checkpoints"]:
            for suite, settings in suites.items():
                run = f"{fit.replace('fit/', 'eval/', 1)}/step{step}/{suite}"
                parts = [Job(f"{run}/part{i}", "eval", {"eval": settings, "step": step, "part": [i, num_parts]},
                             needs=(fit,), array="eval", cost=f"part {i + 1} of {num_parts}")
                         for i in range(num_parts)]
                jobs += parts
                if num_parts > 1:
                    jobs.append(Job(result_job(fit, step, suite, num_parts), "merge",
                                    {"eval": settings, "step": step, "parts": num_parts},
                                    needs=(fit, *[p.name for p in parts])))
    merges = tuple(result_job(fit_name(*r), step, suite, num_parts) for r in arm_runs(config)
                   for step in config.arms["checkpoints"] for suite in suites)
    fits = tuple(fit_name(*r) for r in arm_runs(config))
    jobs.append(Job("report", "report", {"experiment": config.to_dict()}, needs=(*fits, *merges)))
    return jobs


# ----------------------------------------------------------------------------------------------------------------
# The job bodies (run in a submitit process by run_job_entry)


def _adopt_shards(job: Job, directory: Path, inputs: dict) -> dict[str, Any]:
    from scvc_lightning.data.shards import load_index
    from scvc_lightning.protocol import CarveSpec
    from scvc_lightning.protocol.leak import assert_no_leak, read_shard_rows

    shards = Path(job.settings["shards"])
    for name in ("index.json", "render_config.json"):
        if not (shards / name).is_file():
            raise ExperimentError(f"{job.name}: {shards} has no {name}; render the shards with scvc render")
    render = yaml.safe_load((shards / "render_config.json").read_text())
    carve = (render.get("cameras") or {}).get("carve")
    spec = CarveSpec.default() if carve in (None, "default") or not Path(carve).is_file() else CarveSpec.from_yaml(carve)
    assert_no_leak(spec, read_shard_rows(shards))  # raises naming the rows in a held-out region
    index = load_index(shards)
    return {"shards": str(shards), "index_sha256": sha256_file(shards / "index.json"),
            "num_rows": {split: index.num_samples(split) for split in ("train", "heldout")}}


def _render(job: Job, directory: Path, inputs: dict) -> dict[str, Any]:
    from scvc_lightning.sim.render import load_config, render_dataset

    base = yaml.safe_load(Path(job.settings["render"]).read_text()) or {}
    data = {**deep_merge(base, job.settings["settings"]), "output_dir": str(directory / "shards"),
            "work_dir": str(directory / "work")}
    carve = (data.get("cameras") or {}).get("carve")
    if carve not in (None, "default") and not Path(carve).is_absolute():  # render YAMLs name it from the cwd
        candidates = [Path.cwd() / carve, *(d / carve for d in Path(job.settings["render"]).resolve().parents)]
        data["cameras"]["carve"] = str(next((c.resolve() for c in candidates if c.is_file()), candidates[0]))
    (directory / "render.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    summary = render_dataset(load_config(directory / "render.yaml"), workers=job.settings["workers"])
    if "manifest" not in summary:
        raise ExperimentError(f"{job.name}: not every planned shard was written; run the experiment again")
    return {"shards": str(directory / "shards"), "index_sha256": sha256_file(directory / "shards" / "index.json")}


def _adopt_reference(job: Job, directory: Path, inputs: dict) -> dict[str, Any]:
    import torch

    checkpoint = torch.load(job.settings["ckpt"], map_location="cpu", weights_only=True, mmap=True)
    if not (checkpoint.get("hyper_parameters") or {}).get("single_view", False):
        raise ExperimentError(f"reference.init {job.settings['ckpt']}: not a single-view reference "
                              "(model.single_view was false); the arms must start from the nominal-view policy")
    return {"ckpt": job.settings["ckpt"], "ckpt_sha256": job.settings["sha256"],
            "global_step": int(checkpoint.get("global_step", 0))}


def _fit(job: Job, directory: Path, inputs: dict) -> dict[str, Any]:
    import torch

    from scvc_lightning.fitting import launch_fit

    arms, ckpt_dir = job.settings["arms"], directory / "checkpoints"
    data = next(v for k, v in inputs.items() if k.startswith("data/"))
    overlay = deep_merge(job.settings["overlay"], {
        "trainer": {"default_root_dir": str(directory), "limit_val_batches": arms["limit_val_batches"],
                    "logger": [{"class_path": "lightning.pytorch.loggers.CSVLogger",
                                "init_args": {"save_dir": str(directory), "name": "logs", "version": 0}}]},
        "model": {"init_weights": inputs["reference"]["ckpt"] if "reference" in inputs else None},
        "data": {"shards": data["shards"]}})
    if overlay["trainer"]["limit_val_batches"] is None:
        del overlay["trainer"]["limit_val_batches"]
    callback_args = {
        "scvc_lightning.callbacks.WarmupEMA": {"decay": arms["ema_decay"]},
        "lightning.pytorch.callbacks.ModelCheckpoint": {
            "dirpath": str(ckpt_dir), "every_n_train_steps": arms.get("checkpoint_every", min(job.settings[
                "checkpoints"])), "save_top_k": -1, "save_last": True},
        "lightning.pytorch.callbacks.LearningRateMonitor": {"logging_interval": "step"},
        "scvc_lightning.callbacks.CovariantGuard": {"max_batches": arms["guard_max_batches"]},
    }
    last = ckpt_dir / "last.ckpt"
    launch_fit(job.settings["configs"], overlay=overlay, callback_args=callback_args, quiet=True,
               overlay_path=directory / "fit_override.yaml", ckpt_path=last if last.is_file() else None)
    steps = int(overlay["trainer"]["max_steps"])
    if torch.load(last, map_location="cpu", weights_only=True, mmap=True)["global_step"] != steps:
        raise ExperimentError(f"{job.name}: {last} is not at step {steps}")
    checkpoints = {}
    for step in job.settings["checkpoints"]:
        found = sorted(ckpt_dir.glob(f"*-step={step}.ckpt")) or ([last] if step == steps else [])
        if not found:
            raise ExperimentError(f"{job.name}: no checkpoint of step {step} in {ckpt_dir}")
        checkpoints[str(step)] = {"path": str(found[0]), "sha256": sha256_file(found[0])}
    return {"ckpt": str(last), "checkpoints": checkpoints, "metrics": str(directory / "logs" / "version_0" /
                                                                          "metrics.csv")}


def _eval_inputs(job: Job, inputs: dict) -> tuple[Any, Any, str]:
    config_class, module = _eval_modules(job.settings["eval"])
    fit = next(v for k, v in inputs.items() if k.startswith("fit/"))
    return (config_class.from_dict(dict(job.settings["eval"]), job.name), module,
            fit["checkpoints"][str(job.settings["step"])])


def _eval(job: Job, directory: Path, inputs: dict) -> dict[str, Any]:
    from scvc_lightning.evaluation.driver import part_dir

    config, module, ckpt = _eval_inputs(job, inputs)
    index, num_parts = job.settings["part"]
    run = directory.parent / "run"
    if num_parts == 1:  # the whole evaluation: no part directory, nothing to merge
        module.evaluate(config, ckpt["path"], run, show_progress=False)
        return {"run": str(run), "episodes_sha256": sha256_file(run / "episodes.jsonl")}
    module.evaluate(config, ckpt["path"], run, show_progress=False, shard_index=index, num_shards=num_parts)
    part = part_dir(run, index, num_parts)
    return {"run": str(part), "episodes_sha256": sha256_file(part / "episodes.jsonl")}


def _merge(job: Job, directory: Path, inputs: dict) -> dict[str, Any]:
    config, module, ckpt = _eval_inputs(job, inputs)
    out = directory.parents[len(Path(job.name).parts) - 1]
    run = out / job.name.replace("merge/", "eval/", 1) / "run"
    summary = module.merge(config, ckpt["path"], run, job.settings["parts"])
    return {"run": str(run), "episodes_sha256": sha256_file(run / "episodes.jsonl"),
            "buckets": {b: {k: v[k] for k in ("successes", "trials")} for b, v in summary["buckets"].items()}}


def _report(job: Job, directory: Path, inputs: dict) -> dict[str, Any]:
    from scvc_lightning.report.experiment import write_report

    return write_report(load_experiment(job.settings["experiment"]["config"]), directory.parent, inputs)


BODIES = {"adopt_shards": _adopt_shards, "render": _render, "adopt_reference": _adopt_reference, "fit": _fit,
          "eval": _eval, "merge": _merge, "report": _report}


def run_job_entry(job_dict: dict[str, Any], out: str) -> dict[str, Any]:
    """What a submitit process runs: one job (with one torch thread unless its arms say otherwise)."""
    threads = str(((job_dict.get("settings") or {}).get("arms") or {}).get("threads", 1))
    os.environ.setdefault("OMP_NUM_THREADS", threads)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(int(threads))
    from scvc_lightning.jobs import run_job

    job = Job.from_dict(job_dict)
    return run_job(job, out, BODIES[job.kind])


def run_experiment(config: ExperimentConfig, out: str | Path, log: Any = print) -> Path:
    """Submit every job that is not done (:func:`scvc_lightning.executor.execute`); returns ``report.md``."""
    from scvc_lightning.executor import execute, raise_if_failed

    e = config.executor
    report = execute(plan(config), out, run_job_entry, kind=e["kind"], max_parallel=e["max_parallel"],
                     timeout_min=e["timeout_min"], slurm=e["slurm"], log=log)
    raise_if_failed(report)
    return Path(out) / "report.md"
