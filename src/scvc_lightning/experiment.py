"""``scvc experiment run``: the held-out viewpoint experiment end to end (paper Sec. V-C, Sec. VI-D, Table II).

    scvc experiment run configs/experiment/heldout.yaml --out DIR [--official-tasks PATH]

One command wires the existing tools, one stage each, in this order:

==============  ===========================================================================================
``render``      ``scvc render``: scripted episodes -> carved pair manifest (leak-guarded) -> shards; held-out
                pairs come from held-out episodes (``DIR/render/shards``). With ``render.shards`` the stage adopts
                shards rendered earlier instead (their index hash recorded, the leak guard run again).
``reference``   ``scvc fit`` with ``model.single_view: true``: the nominal-view REFERENCE policy. With
                ``train.reference_init`` the stage adopts that checkpoint instead (e.g. the competent reference of
                ``docs/results.md``, trained on the same shards), recording its hash.
``control``     ``scvc fit`` of ``lambda_cv = 0`` from the reference's weights on the identical manifest.
``method``      ``scvc fit`` of ``lambda_cv = 2`` from the same weights: seed, data, budget and noise schedule
                as the control; the two arms (``train.base`` + each arm's overlay) are checked to differ in
                ``model.lambda_cv`` only.
``eval_control``  ``scvc eval`` of the control's final checkpoint on ``nominal`` + every carve bucket.
``eval_method``   the same for the method, with the identical cells and seeds (paired).
``compare``     ``scvc compare``: the paired task bootstrap per bucket (table, forest plot).
``guard``       ``scvc report guard``: the covariant-guard dashboard of both arms' training runs.
``report``      ``DIR/report.md``: settings, command, git commit, wall time per stage, the table, figures.
==============  ===========================================================================================

Every stage lives in ``DIR/<stage>/``. It writes ``settings.json`` (its resolved settings, including the hashes of
the upstream outputs it reads) when it starts and ``done.json`` (the same settings, wall time, outputs) when it
ends. A stage with ``done.json`` and unchanged settings is SKIPPED; changed settings are an error naming the stage
and the fix (never a silent rerun). A stage cut off before ``done.json`` resumes: render and eval resume
themselves, fit resumes from its ``last.ckpt``.

Paths inside an experiment YAML are relative to that YAML's directory.
"""

from __future__ import annotations

import copy
import json
import os
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Mapping

import yaml

from scvc_lightning.cameras import NOMINAL_BUCKET
from scvc_lightning.metric_keys import GUARD_KEY, INVARIANT_PREFIX
from scvc_lightning.runs import (canonical, first_difference, git_commit, machine_facts, sha256_file, write_atomic,
                                 write_json_atomic)

STAGES = ("render", "reference", "control", "method", "eval_control", "eval_method", "compare", "guard", "report")
ARMS = ("control", "method")
SETTINGS_FILENAME = "settings.json"
DONE_FILENAME = "done.json"
REPORT_FILENAME = "report.md"
GUARD_PNG = "guard.png"


class ExperimentError(ValueError):
    """An experiment config or run directory that cannot be used; the message names the problem and the fix."""


# ----------------------------------------------------------------------------------------------------------------
# Config


@dataclass(frozen=True)
class ExperimentConfig:
    """A resolved experiment YAML (``configs/experiment/heldout.yaml`` documents every key).

    render: ``base`` render YAML, ``settings`` deep-merged into it, ``workers``.
    train: ``base``, the fit config every fit starts from, and the three fits' overlays on it (``reference``,
        ``control``, ``method``: a path, a list of paths, or null for the base alone; every fit goes through
        :func:`scvc_lightning.fitting.launch_fit`, and the base's callbacks must include the four that
        ``configs/method.yaml`` has), ``reference_steps`` and ``arm_steps`` (the arms share one budget),
        ``batch_size``, ``val_every`` (validation + guard interval in steps), ``checkpoint_every`` (must divide
        both step counts, so the final step is checkpointed), ``limit_val_batches``, ``ema_decay``,
        ``num_workers`` (DataLoader workers).
    eval: ``base`` eval YAML and ``settings`` overriding its keys; ``buckets: all`` means ``nominal`` plus every
        bucket of the render's carve spec.
    compare: ``resamples``, ``seed`` of the paired task bootstrap.
    """

    path: Path
    seed: int
    official_tasks: Path | None
    render: dict[str, Any]
    train: dict[str, Any]
    eval: dict[str, Any]
    compare: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"config": str(self.path), "seed": self.seed,
                "official_tasks": None if self.official_tasks is None else str(self.official_tasks),
                "render": self.render, "train": self.train, "eval": self.eval, "compare": self.compare}


_TOP_KEYS = {"seed", "official_tasks", "render", "train", "eval", "compare"}
_TRAIN_DEFAULTS: dict[str, Any] = {"batch_size": 16, "limit_val_batches": None, "ema_decay": 0.995,
                                   "num_workers": 0, "guard_max_batches": None, "reference_init": None}
_TRAIN_REQUIRED = ("base", "reference", "control", "method", "reference_steps", "arm_steps", "val_every",
                   "checkpoint_every")
FITS = ("reference", *ARMS)


def deep_merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``override`` merged in: mappings recursively, everything else replaced."""
    out = copy.deepcopy(dict(base))
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _resolve(root: Path, value: str | None) -> str | None:
    if value is None:
        return None
    path = Path(value)
    return str(path if path.is_absolute() else (root / path).resolve())


def _need_file(where: str, value: str | None) -> str:
    if value is None or not Path(value).is_file():
        raise ExperimentError(f"{where}: no file at {value!r}; paths in an experiment YAML are relative to the YAML")
    return value


def _need_int(where: str, value: Any, minimum: int = 1) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ExperimentError(f"{where} must be an integer >= {minimum}, got {value!r}")
    return value


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in d.items():
        name = f"{prefix}{key}"
        out.update(_flatten(value, name + ".") if isinstance(value, Mapping) else {name: value})
    return out


def fit_configs(train: Mapping[str, Any], fit: str) -> list[str]:
    """The ``--config`` files of one fit, in order: ``train.base``, then the fit's overlays."""
    return [train["base"], *train[fit]]


def _merged_fit_config(configs: list[str]) -> dict[str, Any]:
    merged: dict[str, Any] = {}
    for config in configs:
        merged = deep_merge(merged, yaml.safe_load(Path(config).read_text()) or {})
    return merged


def _check_arms_differ_in_lambda_only(train: Mapping[str, Any]) -> None:
    """Paper Sec. V-C: the arms share data, initialisation, budget and noise schedule; only lambda_CV differs."""
    c = _flatten(_merged_fit_config(fit_configs(train, "control")))
    m = _flatten(_merged_fit_config(fit_configs(train, "method")))
    differing = sorted(k for k in set(c) | set(m) if c.get(k) != m.get(k))
    if differing != ["model.lambda_cv"]:
        raise ExperimentError(f"train.control ({train['control']}) and train.method ({train['method']}) on "
                              f"train.base ({train['base']}) must differ in model.lambda_cv only, but differ in "
                              f"{differing}; use configs/arms/control.yaml and no overlay on configs/method.yaml")
    if float(c["model.lambda_cv"]) != 0.0 or float(m["model.lambda_cv"]) <= 0.0:
        raise ExperimentError(f"train.control needs model.lambda_cv 0 and train.method a positive one, got "
                              f"{c['model.lambda_cv']} and {m['model.lambda_cv']}")


def load_experiment(path: str | Path, official_tasks: str | None = None) -> ExperimentConfig:
    """Parse and validate an experiment YAML; ``official_tasks`` (a command-line path) overrides the YAML's."""
    path = Path(path).resolve()
    if not path.is_file():
        raise ExperimentError(f"experiment config {str(path)!r} does not exist; the shipped ones are "
                              "configs/experiment/heldout.yaml and configs/experiment/heldout_smoke.yaml")
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, Mapping):
        raise ExperimentError(f"{path}: an experiment config is a YAML mapping, got {type(data).__name__}")
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise ExperimentError(f"{path}: unknown key(s) {unknown}; the keys are {sorted(_TOP_KEYS)}")
    for section in ("render", "train", "eval"):
        if not isinstance(data.get(section), Mapping):
            raise ExperimentError(f"{path}: section {section!r} is missing or not a mapping")
    root = path.parent
    seed = _need_int("seed", data.get("seed", 0), 0)

    render = dict(data["render"])
    unknown = sorted(set(render) - {"base", "settings", "workers", "shards"})
    if unknown:
        raise ExperimentError(f"render: unknown key(s) {unknown}; use base, settings, workers, shards")
    if render.get("shards") is not None:
        if render.get("settings"):
            raise ExperimentError("render: give either shards (adopt rendered shards) or settings (render them), "
                                  "not both; the adopted shards' own render_config.json says how they were made")
        render["shards"] = _resolve(root, render["shards"])
        for name in ("index.json", "render_config.json"):
            _need_file(f"render.shards ({name})", str(Path(render["shards"]) / name))
        render["base"] = str(Path(render["shards"]) / "render_config.json")
    else:
        render["shards"] = None
        render["base"] = _need_file("render.base", _resolve(root, render.get("base")))
    render["settings"] = dict(render.get("settings") or {})
    render["workers"] = _need_int("render.workers", render.get("workers", 1))
    cameras = dict(render["settings"].get("cameras") or {})
    if cameras.get("carve") not in (None, "default"):
        cameras["carve"] = _need_file("render.settings.cameras.carve", _resolve(root, cameras["carve"]))
        render["settings"]["cameras"] = cameras

    train = {**_TRAIN_DEFAULTS, **dict(data["train"])}
    unknown = sorted(set(train) - set(_TRAIN_DEFAULTS) - set(_TRAIN_REQUIRED))
    if unknown:
        raise ExperimentError(f"train: unknown key(s) {unknown}; known keys are "
                              f"{sorted(set(_TRAIN_DEFAULTS) | set(_TRAIN_REQUIRED))}")
    missing = [k for k in _TRAIN_REQUIRED if k not in train]
    if missing:
        raise ExperimentError(f"train: missing key(s) {missing}")
    train["base"] = _need_file("train.base", _resolve(root, train["base"]))
    for name in FITS:
        overlays = train[name]
        overlays = [] if overlays is None else [overlays] if isinstance(overlays, str) else overlays
        if not isinstance(overlays, list) or not all(isinstance(o, str) for o in overlays):
            raise ExperimentError(f"train.{name} must be an overlay path, a list of them or null, got {overlays!r}")
        train[name] = [_need_file(f"train.{name}", _resolve(root, o)) for o in overlays]
    if train["reference_init"] is not None:
        train["reference_init"] = _need_file("train.reference_init", _resolve(root, train["reference_init"]))
    for name in ("reference_steps", "arm_steps", "val_every", "checkpoint_every", "batch_size"):
        _need_int(f"train.{name}", train[name])
    _need_int("train.num_workers", train["num_workers"], 0)
    for name in ("reference_steps", "arm_steps"):
        if train[name] % train["checkpoint_every"]:
            raise ExperimentError(f"train.checkpoint_every={train['checkpoint_every']} must divide train.{name}="
                                  f"{train[name]}, so that the final step is the checkpoint that gets evaluated")
    _check_arms_differ_in_lambda_only(train)

    evaluation = dict(data["eval"])
    unknown = sorted(set(evaluation) - {"base", "settings"})
    if unknown:
        raise ExperimentError(f"eval: unknown key(s) {unknown}; use base and settings")
    evaluation["base"] = _need_file("eval.base", _resolve(root, evaluation.get("base")))
    evaluation["settings"] = dict(evaluation.get("settings") or {})
    for key in ("tasks", "official_tasks", "carve"):
        if key in evaluation["settings"]:
            raise ExperimentError(f"eval.settings.{key}: set by the experiment (the render's tasks and carve, the "
                                  "top-level official_tasks); remove it")

    compare = {"resamples": 10_000, "seed": 0, **dict(data.get("compare") or {})}
    unknown = sorted(set(compare) - {"resamples", "seed"})
    if unknown:
        raise ExperimentError(f"compare: unknown key(s) {unknown}; use resamples and seed")
    _need_int("compare.resamples", compare["resamples"])
    _need_int("compare.seed", compare["seed"], 0)

    tasks_path = official_tasks if official_tasks is not None else _resolve(root, data.get("official_tasks"))
    if tasks_path is None:  # the packaged copy of the benchmark's task_classification.json
        from scvc_lightning.protocol.tasks import packaged_classification

        tasks_path = packaged_classification()
    if tasks_path is not None:
        tasks_path = Path(tasks_path).resolve()
        if not tasks_path.is_file():
            raise ExperimentError(f"official_tasks {str(tasks_path)!r} does not exist; pass --official-tasks with "
                                  "LIBERO-Plus's libero/libero/benchmark/task_classification.json")
    return ExperimentConfig(path, seed, tasks_path, render, train, evaluation, compare)


# ----------------------------------------------------------------------------------------------------------------
# Stage bookkeeping


def check_stage(out: Path, stage: str, settings: Mapping[str, Any]) -> bool:
    """True when ``stage`` is finished with these settings (skip it); raises when it ran with other settings."""
    settings = canonical(settings)
    for name in (DONE_FILENAME, SETTINGS_FILENAME):
        path = out / stage / name
        if path.is_file():
            stored = json.loads(path.read_text())["settings"]
            if stored != settings:
                later = STAGES[STAGES.index(stage) + 1:]
                raise ExperimentError(
                    f"stage {stage!r} in {out} {'finished' if name == DONE_FILENAME else 'started'} with other "
                    f"settings ({first_difference(stored, settings)}). Restore the old setting, use another --out, "
                    f"or delete {out / stage}" + (f" and the stages after it ({', '.join(later)})" if later else "")
                    + " to rerun")
            if name == DONE_FILENAME:
                return True
    return False


def run_stage(out: Path, stage: str, settings: Mapping[str, Any], body: Callable[[Path], dict[str, Any]],
              timings: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Run (or skip) one stage with a banner and its timing; returns its ``done.json`` contents."""
    stage_dir = out / stage
    number = STAGES.index(stage) + 1
    if check_stage(out, stage, settings):
        done = json.loads((stage_dir / DONE_FILENAME).read_text())
        print(f"==> [{number}/{len(STAGES)}] {stage}: done ({done['seconds']:.1f} s earlier), skipped", flush=True)
        timings[stage] = {"seconds": done["seconds"], "skipped": True, "git_commit": done.get("git_commit")}
        return done
    print(f"==> [{number}/{len(STAGES)}] {stage}: running", flush=True)
    write_json_atomic(stage_dir / SETTINGS_FILENAME, {"stage": stage, "settings": canonical(settings)})
    start = time.perf_counter()
    outputs = body(stage_dir)
    seconds = time.perf_counter() - start
    done = {"stage": stage, "settings": canonical(settings), "seconds": round(seconds, 2),
            "finished_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "git_commit": commit_label(), "outputs": outputs}
    write_json_atomic(stage_dir / DONE_FILENAME, done)
    print(f"==> [{number}/{len(STAGES)}] {stage}: finished in {seconds:.1f} s", flush=True)
    timings[stage] = {"seconds": done["seconds"], "skipped": False, "git_commit": done["git_commit"]}
    return done


# ----------------------------------------------------------------------------------------------------------------
# Stages


def render_settings(config: ExperimentConfig) -> dict[str, Any]:
    if config.render["shards"] is not None:  # adopted: the shards' own record of how they were rendered
        shards = Path(config.render["shards"])
        return {"render": json.loads((shards / "render_config.json").read_text()), "adopt": str(shards),
                "index_sha256": sha256_file(shards / "index.json")}
    base = yaml.safe_load(Path(config.render["base"]).read_text()) or {}
    merged = deep_merge(base, config.render["settings"])
    merged["seed"] = config.seed
    merged.pop("output_dir", None)
    merged.pop("work_dir", None)
    return {"render": merged, "workers": config.render["workers"]}


def _adopt_shards(settings: Mapping[str, Any]) -> Callable[[Path], dict[str, Any]]:
    def body(stage_dir: Path) -> dict[str, Any]:
        from scvc_lightning.data.shards import load_index
        from scvc_lightning.protocol import CarveSpec
        from scvc_lightning.protocol.leak import assert_no_leak, read_shard_rows

        shards = Path(settings["adopt"])
        carve = settings["render"].get("cameras", {}).get("carve")
        spec = CarveSpec.default() if carve in (None, "default") else CarveSpec.from_yaml(carve)
        assert_no_leak(spec, read_shard_rows(shards))  # raises naming the rows that fall in a held-out region
        index = load_index(shards)
        return {"shards": str(shards), "index_sha256": sha256_file(shards / "index.json"), "adopted": True,
                "summary": {"num_pairs": sum(index.num_samples(split) for split in ("train", "heldout")),
                            "kinds": "adopted (see the shards' manifest)"}}

    return body


def _render(settings: Mapping[str, Any]) -> Callable[[Path], dict[str, Any]]:
    def body(stage_dir: Path) -> dict[str, Any]:
        from scvc_lightning.sim.render import load_config, render_dataset

        data = {**settings["render"], "output_dir": str(stage_dir / "shards"), "work_dir": str(stage_dir / "work")}
        config_path = stage_dir / "render.yaml"
        config_path.write_text(yaml.safe_dump(data, sort_keys=False))
        summary = render_dataset(load_config(config_path), workers=settings["workers"])
        if "manifest" not in summary:
            raise ExperimentError(f"render: not every planned shard was written under {stage_dir / 'shards'}; "
                                  "rerun the same command to finish it")
        return {"shards": str(stage_dir / "shards"), "summary": summary,
                "index_sha256": sha256_file(stage_dir / "shards" / "index.json")}

    return body


def fit_settings(config: ExperimentConfig, stage: str, shards: str, index_sha: str,
                 init: tuple[str, str] | None) -> dict[str, Any]:
    t = config.train
    steps = t["reference_steps"] if stage == "reference" else t["arm_steps"]
    configs = fit_configs(t, stage)
    return {"configs": configs, "configs_sha256": [sha256_file(c) for c in configs],
            "single_view": stage == "reference",
            "max_steps": steps, "seed": config.seed, "batch_size": t["batch_size"], "val_every": t["val_every"],
            "checkpoint_every": t["checkpoint_every"], "limit_val_batches": t["limit_val_batches"],
            "ema_decay": t["ema_decay"], "num_workers": t["num_workers"],
            "guard_max_batches": t["guard_max_batches"], "shards": shards, "index_sha256": index_sha,
            "init_weights": None if init is None else {"path": init[0], "sha256": init[1]}}


def _fit(settings: Mapping[str, Any]) -> Callable[[Path], dict[str, Any]]:
    def body(stage_dir: Path) -> dict[str, Any]:
        import torch

        from scvc_lightning.fitting import launch_fit

        ckpt_dir = stage_dir / "checkpoints"
        # the configs' callbacks, each with the experiment's settings; the guard keeps its configured sigma grid
        callback_args = {
            "scvc_lightning.callbacks.WarmupEMA": {"decay": settings["ema_decay"]},
            "lightning.pytorch.callbacks.ModelCheckpoint": {
                "dirpath": str(ckpt_dir), "every_n_train_steps": settings["checkpoint_every"], "save_top_k": -1,
                "save_last": True},
            "lightning.pytorch.callbacks.LearningRateMonitor": {"logging_interval": "step"},
            "scvc_lightning.callbacks.CovariantGuard": {"max_batches": settings["guard_max_batches"]},
        }
        overlay = {"trainer": {
            "default_root_dir": str(stage_dir),
            "logger": [{"class_path": "lightning.pytorch.loggers.CSVLogger",
                        "init_args": {"save_dir": str(stage_dir), "name": "logs", "version": 0}}],
            "max_steps": settings["max_steps"],
            "val_check_interval": settings["val_every"],
            "check_val_every_n_epoch": None,
            "limit_val_batches": settings["limit_val_batches"],
        },
            "seed_everything": settings["seed"],
            "model": {"single_view": settings["single_view"], "noise_seed": settings["seed"],
                      "init_weights": None if settings["init_weights"] is None else settings["init_weights"]["path"]},
            "data": {"shards": settings["shards"], "batch_size": settings["batch_size"],
                     "num_workers": settings["num_workers"], "seed": settings["seed"]},
        }
        if overlay["trainer"]["limit_val_batches"] is None:
            del overlay["trainer"]["limit_val_batches"]
        last = ckpt_dir / "last.ckpt"
        resume = last.is_file()
        if resume:  # cut off mid-fit: resume from the last checkpoint instead of starting over
            print(f"    resuming {stage_dir.name} from {last}", flush=True)
        launch_fit(settings["configs"], overlay=overlay, callback_args=callback_args,
                   overlay_path=stage_dir / "fit_override.yaml", ckpt_path=last if resume else None)
        if not last.is_file():
            raise ExperimentError(f"{stage_dir.name}: the fit wrote no {last}")
        step = torch.load(last, map_location="cpu", weights_only=False)["global_step"]
        if step != settings["max_steps"]:
            raise ExperimentError(f"{stage_dir.name}: {last} is at step {step}, not max_steps={settings['max_steps']}")
        return {"ckpt": str(last), "ckpt_sha256": sha256_file(last),
                "metrics": str(stage_dir / "logs" / "version_0" / "metrics.csv")}

    return body


def _adopt_checkpoint(settings: Mapping[str, Any]) -> Callable[[Path], dict[str, Any]]:
    def body(stage_dir: Path) -> dict[str, Any]:
        import torch

        checkpoint = torch.load(settings["adopt"], map_location="cpu", weights_only=True)
        hparams = checkpoint.get("hyper_parameters") or {}
        if not hparams.get("single_view", False):
            raise ExperimentError(f"train.reference_init {settings['adopt']}: not a single-view reference "
                                  "(model.single_view was false); the arms must start from the nominal-view policy")
        return {"ckpt": settings["adopt"], "ckpt_sha256": settings["sha256"], "adopted": True,
                "global_step": int(checkpoint.get("global_step", 0)), "metrics": None}

    return body


def eval_buckets(config: ExperimentConfig, requested: Any) -> list[str]:
    """``all`` -> ``nominal`` + every bucket of the render's carve spec, in the spec's order."""
    if requested != "all":
        if not isinstance(requested, list) or not requested:
            raise ExperimentError(f"eval.settings.buckets must be 'all' or a list of buckets, got {requested!r}")
        return list(requested)
    from scvc_lightning.protocol import CarveSpec

    carve = render_settings(config)["render"].get("cameras", {}).get("carve")
    spec = CarveSpec.default() if carve in (None, "default") else CarveSpec.from_yaml(carve)
    return [NOMINAL_BUCKET, *spec.bucket_names]


def eval_settings(config: ExperimentConfig, ckpt: str, ckpt_sha: str) -> dict[str, Any]:
    from scvc_lightning.evaluation.bucketed import EvalConfig

    render = render_settings(config)["render"]
    carve = render.get("cameras", {}).get("carve")
    data = EvalConfig.from_yaml(config.eval["base"]).to_dict()
    data.update(config.eval["settings"])
    data["buckets"] = eval_buckets(config, data["buckets"])
    data["tasks"] = list(render["tasks"])
    data["official_tasks"] = None if config.official_tasks is None else str(config.official_tasks)
    data["carve"] = None if carve in (None, "default") else carve
    official = [b for b in data["buckets"] if b != NOMINAL_BUCKET]
    if official and config.official_tasks is None:
        raise ExperimentError(f"eval buckets {official[:3]}... need the official LIBERO-Plus task list: pass "
                              "--official-tasks PATH/task_classification.json or set official_tasks in the YAML")
    EvalConfig.from_dict(data, "eval.settings")  # validate now, before hours of training
    sha = None if config.official_tasks is None else sha256_file(config.official_tasks)
    return {"eval": data, "official_tasks_sha256": sha, "ckpt": ckpt, "ckpt_sha256": ckpt_sha}


def _eval(settings: Mapping[str, Any]) -> Callable[[Path], dict[str, Any]]:
    def body(stage_dir: Path) -> dict[str, Any]:
        from scvc_lightning.evaluation.bucketed import EvalConfig, evaluate

        summary = evaluate(EvalConfig.from_dict(dict(settings["eval"]), "eval.settings"), settings["ckpt"],
                           stage_dir / "run")
        return {"run": str(stage_dir / "run"), "num_episodes": summary["num_episodes"],
                "episodes_sha256": sha256_file(stage_dir / "run" / "episodes.jsonl"),
                "buckets": {name: {k: b[k] for k in ("successes", "trials", "rate")}
                            for name, b in summary["buckets"].items()}}

    return body


def _compare(settings: Mapping[str, Any]) -> Callable[[Path], dict[str, Any]]:
    def body(stage_dir: Path) -> dict[str, Any]:
        from scvc_lightning.evaluation.compare import CellMismatchError, compare_dirs
        from scvc_lightning.evaluation.records import RecordError
        from scvc_lightning.report.tables import markdown_table

        try:
            rows, paths, mismatches = compare_dirs(settings["control"], settings["method"], stage_dir,
                                                   num_resamples=settings["resamples"], seed=settings["seed"])
        except (FileNotFoundError, RecordError, CellMismatchError) as err:
            raise ExperimentError(f"compare: {err}") from err
        if mismatches:
            print(f"compare: warning: {mismatches} cells ran with different episode seeds in the two arms; the "
                  "comparison stays paired by task, but initial states may differ", file=sys.stderr)
        print(markdown_table(rows, seed=settings["seed"]), end="")
        return {name: str(path) for name, path in paths.items()}

    return body


def final_invariant_disagreement(metrics_csv: str | Path) -> dict[str, float]:
    """The last logged ``guard/invariant_disagreement/<frame>`` values: what the consistency term should shrink."""
    import csv

    last: dict[str, float] = {}
    with open(metrics_csv, newline="") as f:
        for row in csv.DictReader(f):
            for key, value in row.items():
                if key.startswith(INVARIANT_PREFIX) and value not in (None, ""):
                    last[key] = float(value)
    return last


def _guard(settings: Mapping[str, Any]) -> Callable[[Path], dict[str, Any]]:
    def body(stage_dir: Path) -> dict[str, Any]:
        from scvc_lightning.report.guard_dashboard import plot_guard, read_guard_run

        runs = []
        for arm in ARMS:
            log_dir = Path(settings[arm]["metrics"]).parent
            run = read_guard_run(log_dir, label=arm)
            if run is None:
                raise ExperimentError(f"guard: {log_dir} has no {GUARD_KEY} values; the {arm} run logged no "
                                      "guard evaluation (train.val_every must fit into the step budget)")
            runs.append(run)
        path = plot_guard(runs, stage_dir / GUARD_PNG, per_sigma=True,
                          title="Held-out covariant guard: control vs method")
        return {"figure": str(path), "final": {
            run.label: {"step": int(run.steps[-1]), "covariant_ratio": float(run.values[-1]),
                        "reference": run.reference, **final_invariant_disagreement(settings[run.label]["metrics"])}
            for run in runs}}

    return body


def commit_label() -> str:
    """This checkout's commit as ``done.json`` and ``report.md`` record it (``<sha>[-dirty]``)."""
    commit = git_commit(Path(__file__).parent)
    return "unknown (not a git checkout)" if commit is None else str(commit)


def report_markdown(config: ExperimentConfig, out: Path, command: str, dones: Mapping[str, Mapping[str, Any]],
                    timings: Mapping[str, Mapping[str, Any]], commit: str, machine: Mapping[str, Any]) -> str:
    ev = dones["eval_control"]["settings"]["eval"]
    t = config.train
    render = render_settings(config)["render"]
    summary = dones["render"]["outputs"]["summary"]
    table = Path(dones["compare"]["outputs"]["table.md"]).read_text().strip()
    total = sum(v["seconds"] for v in timings.values())
    rel = lambda p: os.path.relpath(p, out)  # noqa: E731  (links relative to report.md)
    lines = [
        "# Held-out viewpoint experiment (Table II analogue)", "",
        f"- command: `{command}`",
        f"- config: `{config.path}`",
        f"- git commit (when this report was written): `{commit}`",
        f"- machine: {machine['platform']}, {machine['cpu_count']} CPU cores, CUDA {machine['cuda']}, "
        f"Python {machine['python']}, torch {machine['torch']}",
        f"- written: {datetime.now(timezone.utc).isoformat(timespec='seconds')}", "",
        "## Settings", "",
        f"- tasks: {', '.join(render['tasks'])}; seed {config.seed}",
        f"- render: {render['episodes']['num_train']} training + {render['episodes']['num_heldout']} held-out demo "
        f"episodes and {render['episodes']['num_rollout']} rollouts per task, {render['pairs']['per_episode']} pairs "
        f"per demo episode, {render['render']['image_size']} px; carve `{render['cameras']['carve']}` "
        f"(leak guard passed); {summary.get('num_pairs', 0)} rows rendered this run, kinds {summary.get('kinds')}",
        (f"- reference: adopted `{t['reference_init']}` (single-view, step "
         f"{dones['reference']['outputs']['global_step']})" if t["reference_init"] is not None else
         f"- reference: `{' + '.join(fit_configs(t, 'reference'))}` with model.single_view true, "
         f"{t['reference_steps']} steps"),
        f"- arms: control `{' + '.join(fit_configs(t, 'control'))}` (lambda 0) and method "
        f"`{' + '.join(fit_configs(t, 'method'))}`, {t['arm_steps']} steps each "
        f"from the reference's final (EMA) weights, batch {t['batch_size']}, identical manifest, seed and noise "
        "schedule",
        f"- eval: {len(ev['buckets'])} buckets ({', '.join(ev['buckets'])}), {ev['tuples_per_bucket']} official "
        f"tuple(s) per bucket, {ev['trials']} trial(s) per (task, camera) cell, base seed {ev['seed']} for both "
        f"arms, step limits {ev['max_steps']}, weights {ev['weights']}",
        f"- compare: paired task bootstrap, {config.compare['resamples']} resamples, seed {config.compare['seed']}",
        "",
        "## Wall time per stage", "", "| stage | seconds | this call | git commit when it ran |",
        "|---|---:|---|---|",
    ]
    for stage in STAGES[:-1]:
        lines.append(f"| {stage} | {timings[stage]['seconds']:.1f} | "
                     f"{'skipped (done earlier)' if timings[stage]['skipped'] else 'ran'} | "
                     f"`{timings[stage].get('git_commit') or 'not recorded'}` |")
    lines += [f"| total (without report) | {total:.1f} | | |", "",
              "## Held-out viewpoint buckets", "",
              "Success in % (mean over (task, camera) cells of the cell success rate); Delta = method - control "
              "in points with the 95% paired task-bootstrap interval. The nominal row is in-distribution "
              "preservation; in-dist buckets are a distribution-matched ceiling, not an OOD claim.", "",
              table, "",
              "## Figures and files", "",
              f"- forest plot: [{rel(dones['compare']['outputs']['forest.png'])}]"
              f"({rel(dones['compare']['outputs']['forest.png'])})",
              f"- guard dashboard: [{rel(dones['guard']['outputs']['figure'])}]"
              f"({rel(dones['guard']['outputs']['figure'])})",
              ]
    for arm in ARMS:
        run = Path(dones[f"eval_{arm}"]["outputs"]["run"])
        lines.append(f"- {arm}: per-bucket Wilson summary [{rel(run / 'summary.md')}]({rel(run / 'summary.md')}), "
                     f"episodes [{rel(run / 'episodes.jsonl')}]({rel(run / 'episodes.jsonl')}), "
                     f"checkpoint `{rel(dones[arm]['outputs']['ckpt'])}`")
    final = dones["guard"]["outputs"]["final"]
    frames = sorted({k for arm in ARMS for k in final[arm] if k.startswith(INVARIANT_PREFIX)})
    lines += ["", "## Guard at the final validation (held-out pairs)", "",
              "Covariant ratio near 1: the future scene stays view-specific; 1/(1+4 lambda) is where wrong-coordinate "
              "consistency would drive it. Invariant disagreement: RMS cross-view difference of each invariant "
              "frame's prediction, which the consistency term shrinks.", "",
              "| arm | step | covariant ratio | 1/(1+4 lambda) | "
              + " | ".join(f"invariant disagreement: {k[len(INVARIANT_PREFIX):]}" for k in frames) + " |",
              "|---|---:|---:|---:|" + "---:|" * len(frames)]
    for arm in ARMS:
        f = final[arm]
        reference = "n/a" if f["reference"] is None else f"{f['reference']:.3f}"
        lines.append(f"| {arm} | {f['step']} | {f['covariant_ratio']:.4f} | {reference} | "
                     + " | ".join(f"{f[k]:.4g}" if k in f else "n/a" for k in frames) + " |")
    return "\n".join(lines) + "\n"


def run_experiment(config: ExperimentConfig, out: str | Path, command: str | None = None) -> Path:
    """Run (or resume) every stage into ``out``; returns the path of ``report.md``."""
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    command = command or f"scvc experiment run {config.path} --out {out}"
    start = time.perf_counter()
    timings: dict[str, dict[str, Any]] = {}
    dones: dict[str, dict[str, Any]] = {}

    settings = render_settings(config)
    body = _adopt_shards(settings) if "adopt" in settings else _render(settings)
    dones["render"] = run_stage(out, "render", settings, body, timings)
    shards, index_sha = dones["render"]["outputs"]["shards"], dones["render"]["outputs"]["index_sha256"]
    # validate the evaluation settings before any training (a bad bucket should not cost the training time)
    eval_settings(config, "<not trained yet>", "")

    if config.train["reference_init"] is not None:
        settings = {"adopt": config.train["reference_init"], "sha256": sha256_file(config.train["reference_init"])}
        dones["reference"] = run_stage(out, "reference", settings, _adopt_checkpoint(settings), timings)
    else:
        settings = fit_settings(config, "reference", shards, index_sha, None)
        dones["reference"] = run_stage(out, "reference", settings, _fit(settings), timings)
    init = (dones["reference"]["outputs"]["ckpt"], dones["reference"]["outputs"]["ckpt_sha256"])
    for arm in ARMS:
        settings = fit_settings(config, arm, shards, index_sha, init)
        dones[arm] = run_stage(out, arm, settings, _fit(settings), timings)
    for arm in ARMS:
        settings = eval_settings(config, dones[arm]["outputs"]["ckpt"], dones[arm]["outputs"]["ckpt_sha256"])
        dones[f"eval_{arm}"] = run_stage(out, f"eval_{arm}", settings, _eval(settings), timings)

    settings = {**config.compare, **{arm: dones[f"eval_{arm}"]["outputs"]["run"] for arm in ARMS},
                **{f"{arm}_episodes_sha256": dones[f"eval_{arm}"]["outputs"]["episodes_sha256"] for arm in ARMS}}
    dones["compare"] = run_stage(out, "compare", settings, _compare(settings), timings)
    settings = {arm: {"metrics": dones[arm]["outputs"]["metrics"],
                      "metrics_sha256": sha256_file(dones[arm]["outputs"]["metrics"])} for arm in ARMS}
    dones["guard"] = run_stage(out, "guard", settings, _guard(settings), timings)

    settings = {"experiment": config.to_dict(), "inputs": {s: dones[s]["settings"] for s in STAGES[:-1]}}

    def write_report(stage_dir: Path) -> dict[str, Any]:
        text = report_markdown(config, out, command, dones, timings, commit_label(), machine_facts())
        path = out / REPORT_FILENAME
        write_atomic(path, text)
        (stage_dir / "experiment.yaml").write_text(yaml.safe_dump(config.to_dict(), sort_keys=False))
        return {"report": str(path)}

    run_stage(out, "report", settings, write_report, timings)
    print(f"==> experiment: {out / REPORT_FILENAME} ({time.perf_counter() - start:.1f} s this call)", flush=True)
    return out / REPORT_FILENAME
