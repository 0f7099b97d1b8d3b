"""The job bodies: what each kind of job of the plan does, in whatever process the executor gives it.

A body is ``body(job, context) -> outputs``. The :class:`JobContext` says where the experiment writes (its
``out``), the job's own directory, and the outputs of the jobs it needs; every other directory comes from the
:mod:`~scvc_lightning.experiment.layout` under ``out``. :func:`run_job_entry` is the one function the executor
submits; it runs a job through :func:`scvc_lightning.jobs.run_job` (skip when done, ``settings.json`` on start,
``done.json`` at the end).

==================  =============================================================================================
``adopt_shards``    rerun the leak guard on rendered shards (a held-out camera in a training row refuses them), hash
                    their ``index.json``
``render``          ``scvc render`` of the data source into the job's directory, then the same outputs
``adopt_reference`` check that the reference checkpoint is the one planned and a single-view policy
``fit``             ``scvc fit`` of the job's :class:`~scvc_lightning.experiment.fits.FitRecipe`; resumes from its
                    ``last.ckpt``; outputs every planned checkpoint with its sha256
``eval``            one part of an evaluation through the evaluation driver; resumes from its ``episodes.jsonl``
``merge``           the parts joined into the evaluation's run directory (refused while a part is missing)
``report``          :func:`scvc_lightning.report.experiment.write_report` on every result job's records
==================  =============================================================================================
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import yaml

from scvc_lightning.experiment.config import ExperimentError
from scvc_lightning.experiment.fits import LAST_CHECKPOINT, FitRecipe
from scvc_lightning.experiment.layout import Evaluation, Layout
from scvc_lightning.experiment.load import load_experiment
from scvc_lightning.jobs import Job, run_job
from scvc_lightning.mappings import deep_merge
from scvc_lightning.runs import canonical, sha256_file


@dataclass(frozen=True)
class JobContext:
    """What a body gets besides its job: the experiment's output root, the job's own directory under it, and the
    outputs of each job it needs (by name)."""

    out: Path
    directory: Path
    inputs: Mapping[str, Mapping[str, Any]]

    def input(self, name: str) -> Mapping[str, Any]:
        """The outputs of input job ``name``."""
        if name not in self.inputs:
            raise ExperimentError(f"job {self.directory.relative_to(self.out)} reads the outputs of {name}, which is "
                                  f"not among its inputs {sorted(self.inputs)}; the plan and the body disagree")
        return self.inputs[name]


Body = Callable[[Job, JobContext], dict[str, Any]]


def _resolve_carve(carve: Any, anchor: Path) -> Any:
    """A carve path as a render config names it (relative to the directory ``scvc render`` ran in): absolute as
    is; relative, the first of the working directory and ``anchor``'s parents that holds it; None and ``default``
    (the packaged spec) unchanged. Raises naming the path when no candidate holds it."""
    if carve in (None, "default") or Path(carve).is_absolute():
        return carve
    candidates = [Path.cwd() / carve, *(d / carve for d in Path(anchor).resolve().parents)]
    found = next((c.resolve() for c in candidates if c.is_file()), None)
    if found is None:
        raise ExperimentError(f"carve spec {carve!r} (cameras.carve of the render config) is in none of "
                              f"{[str(c.parent) for c in candidates[:3]]}...; name it by an absolute path")
    return str(found)


def adopt_shards(job: Job, context: JobContext) -> dict[str, Any]:
    """Rerun the leak guard on the shards of ``job.settings["shards"]`` against the carve they were rendered with."""
    from scvc_lightning.data.shards import load_index
    from scvc_lightning.protocol import CarveSpec
    from scvc_lightning.protocol.leak import assert_no_leak, read_shard_rows

    shards = Path(job.settings["shards"])
    for name in ("index.json", "render_config.json"):
        if not (shards / name).is_file():
            raise ExperimentError(f"{job.name}: {shards} has no {name}; render the shards with scvc render (or point "
                                  "data.<name>.shards at a directory it wrote)")
    render = yaml.safe_load((shards / "render_config.json").read_text()) or {}
    carve = _resolve_carve((render.get("cameras") or {}).get("carve"), shards)
    spec = CarveSpec.default() if carve in (None, "default") else CarveSpec.from_yaml(carve)
    report = assert_no_leak(spec, read_shard_rows(shards))  # raises naming every row in a held-out region
    index = load_index(shards)
    return {"shards": str(shards), "index_sha256": sha256_file(shards / "index.json"),
            "num_rows": {split: index.num_samples(split) for split in ("train", "heldout")},
            "leak_guard": {"carve": str(carve or "default"), "train_rows_checked": report.num_train}}


def render(job: Job, context: JobContext) -> dict[str, Any]:
    """``scvc render`` of the render YAML with the source's settings merged in, into ``<job dir>/shards``."""
    from scvc_lightning.sim.render import load_config, render_dataset

    source = Path(job.settings["render"])
    base = yaml.safe_load(source.read_text()) or {}
    shards = context.directory / "shards"
    data = {**deep_merge(base, job.settings["settings"]), "output_dir": str(shards),
            "work_dir": str(context.directory / "work")}
    if (data.get("cameras") or {}).get("carve") is not None:
        data["cameras"]["carve"] = _resolve_carve(data["cameras"]["carve"], source)
    (context.directory / "render.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    summary = render_dataset(load_config(context.directory / "render.yaml"), workers=job.settings["workers"],
                             show_progress=False)
    if "manifest" not in summary:
        raise ExperimentError(f"{job.name}: not every planned shard was written; run the experiment again")
    return {"shards": str(shards), "index_sha256": sha256_file(shards / "index.json"),
            "num_pairs": int(summary["num_pairs"])}


def adopt_reference(job: Job, context: JobContext) -> dict[str, Any]:
    """Check the reference checkpoint: the file planned (sha256), trained on the nominal view alone."""
    import torch

    path = Path(job.settings["ckpt"])
    if not path.is_file():
        raise ExperimentError(f"reference.init {path}: no such checkpoint")
    digest = sha256_file(path)
    if digest != job.settings["sha256"]:
        raise ExperimentError(f"reference.init {path} changed since the experiment was planned (sha256 "
                              f"{job.settings['sha256'][:12]}... -> {digest[:12]}...); plan again with the new one")
    checkpoint = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    if not (checkpoint.get("hyper_parameters") or {}).get("single_view", False):
        raise ExperimentError(f"reference.init {path}: not a single-view reference (model.single_view was false); "
                              "the arms must start from the nominal-view policy")
    return {"ckpt": str(path), "ckpt_sha256": digest, "global_step": int(checkpoint.get("global_step", 0))}


def fit(job: Job, context: JobContext) -> dict[str, Any]:
    """``scvc fit`` of the job's recipe into its directory (resumed from ``last.ckpt`` when cut off)."""
    import torch

    from scvc_lightning.fitting import launch_fit

    recipe = FitRecipe.from_settings(job.settings)
    run_dir = context.directory
    init = context.input(recipe.init_job)["ckpt"] if recipe.init_job else None
    checkpoints = recipe.checkpoint_dir(run_dir)
    last = checkpoints / LAST_CHECKPOINT
    launch_fit(recipe.configs, overlay=recipe.overlay(run_dir, shards=context.input(recipe.data_job)["shards"],
                                                      init_weights=init),
               callback_args=recipe.callback_args(run_dir), quiet=True, overlay_path=run_dir / "fit_override.yaml",
               ckpt_path=last if last.is_file() else None)
    if torch.load(last, map_location="cpu", weights_only=True, mmap=True)["global_step"] != recipe.steps:
        raise ExperimentError(f"{job.name}: {last} is not at step {recipe.steps}")
    found = {}
    for step in recipe.checkpoints:
        paths = sorted(checkpoints.glob(f"*-step={step}.ckpt")) or ([last] if step == recipe.steps else [])
        if not paths:
            raise ExperimentError(f"{job.name}: no checkpoint of step {step} in {checkpoints}")
        found[str(step)] = {"path": str(paths[0]), "sha256": sha256_file(paths[0])}
    return {"ckpt": str(last), "checkpoints": found, "metrics": str(recipe.metrics_csv(run_dir))}


def _evaluation(job: Job, context: JobContext) -> tuple[Evaluation, Any, str]:
    """The job's evaluation, its validated eval config, and the checkpoint it evaluates."""
    from scvc_lightning.evaluation import driver

    s = job.settings
    num_parts = s["part"][1] if job.kind == "eval" else s["parts"]
    ev = Evaluation.from_dict({"arm": s["arm"], "step": s["step"], "suite": s["suite"], "num_parts": num_parts})
    ckpt = context.input(ev.arm.fit_job)["checkpoints"][str(ev.step)]["path"]
    return ev, driver.load_eval_config(dict(s["eval"]), job.name), ckpt


def evaluate(job: Job, context: JobContext) -> dict[str, Any]:
    """One part of an evaluation; an evaluation in one part is run into its run directory itself."""
    from scvc_lightning.evaluation import driver

    ev, config, ckpt = _evaluation(job, context)
    index, num_parts = job.settings["part"]
    run = ev.run_dir(context.out)
    if num_parts == 1:  # the whole evaluation: no part directory, nothing to merge
        driver.evaluate(config, ckpt, run, show_progress=False)
        part = run
    else:
        driver.evaluate(config, ckpt, run, shard_index=index, num_shards=num_parts, show_progress=False)
        part = driver.part_dir(run, index, num_parts)
    return {"run": str(part), "episodes_sha256": sha256_file(part / "episodes.jsonl")}


def merge(job: Job, context: JobContext) -> dict[str, Any]:
    """The parts of an evaluation joined into its run directory (the driver refuses a missing or foreign part)."""
    from scvc_lightning.evaluation import driver

    ev, config, ckpt = _evaluation(job, context)
    run = ev.run_dir(context.out)
    summary = driver.merge(config, ckpt, run, ev.num_parts)
    return {"run": str(run), "episodes_sha256": sha256_file(run / "episodes.jsonl"),
            "buckets": {b: {k: v[k] for k in ("successes", "trials")} for b, v in summary["buckets"].items()}}


def report(job: Job, context: JobContext) -> dict[str, Any]:
    """The report of the experiment the job's settings describe, written under ``out``."""
    from scvc_lightning.report.experiment import write_report

    planned = job.settings["experiment"]
    config = load_experiment(planned["config"])
    if canonical(config.to_dict()) != canonical(planned):
        raise ExperimentError(f"{planned['config']} changed since the experiment was planned; run the experiment "
                              "again (its plan reads the config anew)")
    return write_report(config, Layout.of(config), context.out, context.inputs)


BODIES: dict[str, Body] = {"adopt_shards": adopt_shards, "render": render, "adopt_reference": adopt_reference,
                           "fit": fit, "eval": evaluate, "merge": merge, "report": report}


def run_body(job: Job, out: str | Path, body: Body | None = None) -> dict[str, Any]:
    """Run ``job`` (unless done) with its body under the experiment root ``out``; returns its outputs."""
    body = body or BODIES[job.kind]
    out = Path(out)
    return run_job(job, out, lambda j, directory, inputs: body(j, JobContext(out, Path(directory), inputs)))


def run_job_entry(job_dict: dict[str, Any], out: str) -> dict[str, Any]:
    """What an executor process runs: one job, with one torch thread unless its fit recipe says otherwise."""
    threads = str((job_dict.get("settings") or {}).get("threads", 1))
    os.environ.setdefault("OMP_NUM_THREADS", threads)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(int(threads))
    return run_body(Job.from_dict(job_dict), out)
