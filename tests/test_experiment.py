"""`scvc experiment`: the config, the plan of jobs, their skip / resume / refuse semantics, the executor (submitit's
local executor, real subprocesses) and the report's statistics on records whose answer is known."""

from __future__ import annotations

import json
import os
from pathlib import Path

from dataclasses import replace

import numpy as np
import pytest
import yaml

from scvc_lightning.evaluation.records import EpisodeRecord, append_record, make_task_id
from scvc_lightning.experiment import (Arm, ExperimentConfig, ExperimentError, Grid, Layout, StatsSettings, arm_recipe,
                                       load_experiment, plan)
from scvc_lightning.jobs import Job, JobSettingsError, PlanError, check_plan, run_job, status
from scvc_lightning.mappings import flatten

REPO = Path(__file__).resolve().parents[1]
GRID = REPO / "configs" / "experiment" / "grid_lift.yaml"
SMOKE = REPO / "configs" / "experiment" / "grid_smoke.yaml"


def test_the_shipped_grid_plans_every_fit_and_evaluation():
    config = load_experiment(GRID)
    jobs = plan(config)
    check_plan(jobs)
    layout = Layout.of(config)
    assert [j.name for j in jobs] == layout.jobs()  # one layout names the plan's jobs
    kinds = {k: sum(j.kind == k for j in jobs) for k in {j.kind for j in jobs}}
    # 4 + 2 + 2 lambdas x 3 seeds, 3 A/A control seeds; 2 checkpoints x 2 suites each; one job per evaluation
    assert kinds == {"adopt_shards": 2, "adopt_reference": 1, "fit": 27, "eval": 108, "report": 1}
    assert len(layout.arms) == 27 and layout.arms[-3:] == tuple(Arm("paper_lr", 0.0, s) for s in (3, 4, 5))
    by_name = {j.name: j for j in jobs}
    arm = Arm("authors", 0.1, 2)
    fit = by_name["fit/authors/lambda0.1/seed2"]
    assert fit.name == arm.fit_job and fit.needs == ("data/dart_rollouts", "reference")
    assert fit.settings["lambda_cv"] == 0.1 and fit.settings["seed"] == 2 and not fit.settings["single_view"]
    overlay = arm_recipe(config, arm).overlay()
    assert overlay["seed_everything"] == overlay["model"]["noise_seed"] == overlay["data"]["seed"] == 2
    nominal = by_name["eval/authors/lambda0.1/seed2/step500/nominal/part0"]
    assert nominal.name == layout.evaluation(arm, 500, "nominal").result_job
    assert nominal.needs == (fit.name,) and nominal.settings["eval"]["trials"] == 30
    buckets = by_name[layout.evaluation(arm, 1000, "buckets").result_job].settings["eval"]
    assert buckets["init_states"] == "per_cell" and buckets["trials"] == 5 and len(buckets["buckets"]) == 12
    assert set(by_name["report"].needs) >= {j.name for j in jobs if j.kind in ("fit", "eval")}


def test_the_layout_names_parts_merges_and_run_directories(tmp_path):
    """An evaluation in parts: its part jobs, the merge that joins them into one run directory (its result job),
    and every name of the plan, which is the layout's, in dependency order."""
    ev = Layout(("d",), (Arm("v", 0.5, 7),), (10,), ("buckets",), 3).evaluations()[0]
    assert ev.part_jobs == tuple(f"eval/v/lambda0.5/seed7/step10/buckets/part{i}" for i in range(3))
    assert ev.merge_job == ev.result_job == "merge/v/lambda0.5/seed7/step10/buckets"
    assert ev.run_dir(tmp_path) == tmp_path / "eval" / "v" / "lambda0.5" / "seed7" / "step10" / "buckets" / "run"
    single = Layout(("d",), (Arm("v", 2, 1),), (10,), ("nominal",), 1).evaluations()[0]
    assert single.merge_job is None and single.result_job == "eval/v/lambda2/seed1/step10/nominal/part0"
    with pytest.raises(IndexError):
        single.part_job(1)

    config = load_experiment(SMOKE)
    smoke = replace(config, eval=replace(config.eval, parts=2))
    jobs = plan(smoke)
    check_plan(jobs)
    layout = Layout.of(smoke)
    assert [j.name for j in jobs] == layout.jobs()
    merges = [j for j in jobs if j.kind == "merge"]
    assert len(merges) == 6 and all(len(j.needs) == 3 for j in merges)  # the fit and both parts
    assert set(by for j in jobs if j.kind == "report" for by in j.needs) >= {j.name for j in merges}
    assert layout.suites_by_job()[merges[0].name] == "buckets"


def test_the_first_stage_of_the_grid_is_its_paper_lr_jobs_job_for_job():
    """configs/experiment/grid_lift_paper_lr.yaml: every job but the report is a job of grid_lift.yaml with the same
    settings and inputs, so the full grid run into the same --out skips them (docs/experiment.md, stages)."""
    full = {j.name: j for j in plan(load_experiment(GRID))}
    stage = [j for j in plan(load_experiment(REPO / "configs" / "experiment" / "grid_lift_paper_lr.yaml"))
             if j.kind != "report"]
    assert sum(j.kind == "fit" for j in stage) == 12 and sum(j.kind == "eval" for j in stage) == 48
    for job in stage:
        assert job.name in full, job.name
        assert job.to_dict() == full[job.name].to_dict(), job.name



def test_the_lift_pilot_is_the_control_and_lambda_2_of_the_paper_lr_stage_job_for_job():
    """configs/experiment/pilot_lift.yaml (issue 28): its fits and evaluations are the paper_lr stage's, so the
    pilot's records are the stage's and its costs price the stage's recipe; grid_lift_10k.yaml holds the design its
    power analysis chose (docs/results.md): 3 seeds, 16 tuples x 20 states per cell, steps 5,000 and 10,000."""
    experiments = REPO / "configs" / "experiment"
    stage = {j.name: j for j in plan(load_experiment(experiments / "grid_lift_paper_lr.yaml"))}
    pilot = [j for j in plan(load_experiment(experiments / "pilot_lift.yaml")) if j.kind != "report"]
    assert sum(j.kind == "fit" for j in pilot) == 6
    assert {j.settings["lambda_cv"] for j in pilot if j.kind == "fit"} == {0.0, 2.0}
    for job in pilot:
        assert job.name in stage and job.to_dict() == stage[job.name].to_dict(), job.name
    design = load_experiment(experiments / "grid_lift_10k.yaml")
    assert design.grid.seeds == (0, 1, 2) and design.arms.steps == 10000
    assert design.arms.checkpoints == (5000, 10000) and design.grid.variants["paper_lr"].lambdas == (0.0, 0.1, 2.0)
    assert design.eval.settings["tuples_per_bucket"] == 16 and design.eval.settings["trials"] == 20


def test_the_mild_camera_grid_is_the_paper_lr_grid_on_other_shards():
    """configs/experiment/grid_lift_mild.yaml (issue 19, item 9): job for job the paper_lr stage with the variant
    renamed and the training shards swapped for the mild-camera ones; fits, evaluations and buckets unchanged."""
    paper = {j.name: j.to_dict() for j in plan(load_experiment(REPO / "configs" / "experiment" /
                                                                "grid_lift_paper_lr.yaml"))}
    mild = {j.name: j.to_dict() for j in plan(load_experiment(REPO / "configs" / "experiment" / "grid_lift_mild.yaml"))}
    renamed = {name.replace("/paper_lr/", "/mild/").replace("data/dart", "data/mild"): job
               for name, job in paper.items()}
    assert set(mild) == set(renamed)
    assert mild["data/mild"]["settings"]["shards"] == str(REPO / "data" / "lift_dart_mild")
    assert sum(job["kind"] == "fit" for job in mild.values()) == 12
    for name, job in mild.items():
        if job["kind"] in ("fit", "eval"):
            expected = json.loads(json.dumps(renamed[name]).replace("/paper_lr/", "/mild/")
                                  .replace('"data/dart"', '"data/mild"').replace('"variant": "paper_lr"',
                                                                                 '"variant": "mild"'))
            assert job == expected, name


def test_the_libero_grid_plans_the_benchmarks_own_evaluations():
    """configs/experiment/grid_libero.yaml: LIBERO-Plus evaluations of the six base tasks (nominal: their own
    initial states 0-9; buckets: one official camera tuple per base task and bucket), validated at planning."""
    from scvc_lightning.evaluation.liberoplus import LiberoEvalConfig, empty_buckets, plan_cells

    config = load_experiment(REPO / "configs" / "experiment" / "grid_libero.yaml")
    jobs = plan(config)
    check_plan(jobs)
    by_name = {j.name: j for j in jobs}
    layout = Layout.of(config)
    assert by_name["reference"].kind == "adopt_reference"  # the shipped checkpoints/libero_reference.ckpt
    arm = Arm("paper_lr", 0.1, 1)
    assert by_name[arm.fit_job].settings["batch_size"] == 16
    assert sum(j.kind == "fit" for j in jobs) == 6 and sum(j.kind == "eval" for j in jobs) == 6 * 2 * 2
    nominal = LiberoEvalConfig.from_dict(by_name[layout.evaluation(arm, 500, "nominal").result_job].settings["eval"])
    buckets = LiberoEvalConfig.from_dict(by_name[layout.evaluation(arm, 1000, "buckets").result_job].settings["eval"])
    assert nominal.trials == 10 and {c.bucket for c in plan_cells(nominal)} == {"nominal"}
    assert len(nominal.base_tasks) == 6 and len(plan_cells(nominal)) == 60
    cells = plan_cells(buckets)
    assert buckets.tuples_per == "base_task" and buckets.trials == 3 and "nominal" not in {c.bucket for c in cells}
    assert empty_buckets(buckets, cells) == ["c3_endpoint/pm2"]  # no tuple of the six base tasks there
    merged = flatten(arm_recipe(config, arm).merged())
    assert merged["data.shards"] == "data/libero_pairs" and len(merged["model.denoiser.init_args.instructions"]) == 6


def test_the_libero_grid_can_fit_its_reference_at_the_references_own_batch(tmp_path):
    """The form grid_libero.yaml's comment offers instead of the shipped checkpoint: the reference as its first job,
    20,000 steps at configs/libero/reference.yaml's batch of 32 single views (the arms: 16 pairs)."""
    grid = REPO / "configs" / "experiment" / "grid_libero.yaml"
    data = yaml.safe_load(grid.read_text())
    data["reference"] = {"overlays": ["../libero/model.yaml", "../libero/reference.yaml"], "steps": 20000,
                         "batch_size": 32}
    path = grid.parent / f"_test_{tmp_path.name}.yaml"  # beside the shipped one: its relative paths resolve
    path.write_text(yaml.safe_dump(data))
    try:
        jobs = plan(load_experiment(path))
    finally:
        path.unlink()
    check_plan(jobs)
    by_name = {j.name: j for j in jobs}
    reference = by_name["reference"]
    assert reference.kind == "fit" and reference.settings["steps"] == 20000 and reference.needs == ("data/libero",)
    assert reference.settings["batch_size"] == 32 and reference.settings["single_view"]  # its own batch, not 16 pairs
    assert reference.settings["init_job"] is None and reference.settings["lambda_cv"] == 0.0
    assert by_name[Arm("paper_lr", 0.1, 1).fit_job].settings["batch_size"] == 16
    assert sum(j.kind == "fit" for j in jobs) == 1 + 6
    assert all("reference" in by_name[Arm("paper_lr", lam, s).fit_job].needs for lam in (0.0, 0.1) for s in (0, 1, 2))


def test_the_fits_of_a_variant_differ_in_lambda_and_seed_only():
    config = load_experiment(GRID)
    for variant, spec in config.grid.variants.items():
        base = flatten(arm_recipe(config, Arm(variant, 0.0, config.grid.seeds[0])).merged())
        for lam in spec.lambdas:
            for seed in config.grid.seeds:
                other = flatten(arm_recipe(config, Arm(variant, lam, seed)).merged())
                differing = {k for k in set(base) | set(other) if base.get(k) != other.get(k)}
                assert differing <= {"model.lambda_cv", "seed_everything", "model.noise_seed", "data.seed"}
    authors = flatten(arm_recipe(config, Arm("authors", 0.1, 0)).merged())
    assert authors["data.rollout_fraction"] == 0.5 and authors["model.optimizer.init_args.lr"] == 5e-5
    assert authors["model.scheduler.class_path"] == "scvc_lightning.schedules.WarmupSchedule"


def _edited(tmp_path: Path, edit) -> Path:
    data = yaml.safe_load(SMOKE.read_text())
    edit(data)
    path = SMOKE.parent / f"_test_{tmp_path.name}.yaml"  # beside the shipped one: its relative paths resolve
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["grid"].update(seeds=[0, 1]), "at least 3 training seeds"),
    (lambda d: d["grid"]["variants"]["paper_lr"].update(lambdas=[0.5, 2.0]), "must list the control 0"),
    (lambda d: d["arms"].update(checkpoints=[2, 3]), "multiples of checkpoint_every"),
    (lambda d: d["eval"]["settings"].update(workers=2), "eval.settings.workers"),
    (lambda d: d.pop("endpoints"), "endpoints.primary"),
    (lambda d: d.update(surprise=1), "unknown key(s) ['surprise']"),
    (lambda d: d["grid"].update(aa_seeds=[1, 5, 6]), "none of them in grid.seeds"),
    (lambda d: d["grid"]["variants"]["paper_lr"].update(data="nowhere"), "'nowhere' is not one of data ['tiny']"),
    (lambda d: d["arms"].update(batch_size="4"), "arms.batch_size must be an integer >= 1, got '4'"),
    (lambda d: d["arms"].update(limit_val_batches=0), "arms.limit_val_batches must be null"),
    (lambda d: d["arms"].update(ema_decay=1.0), "arms.ema_decay must be in [0, 1)"),
    (lambda d: d["reference"].update(init="../../checkpoints/lift_reference.ckpt"), "init adopts a checkpoint as is"),
    (lambda d: d["data"]["tiny"].update(shards="../../shards"), "give either shards"),
    (lambda d: d["eval"].update(suites=["buckets", "buckets"]), "eval.suites must be drawn from"),
    (lambda d: d["eval"]["settings"].update(trials=0), "suite buckets: "),  # the driver's refusal, with the suite
    (lambda d: d["endpoints"].update(primary=["c2_azimuth/interpp"]), "['c2_azimuth/interpp'] are not buckets"),
    (lambda d: d["stats"].update(confidence=1.5), "stats.confidence must be in (0, 1)"),
    (lambda d: d["executor"].update(kind="pbs"), "executor.kind must be one of ('local', 'slurm')"),
])
def test_bad_configs_are_refused_with_the_key(tmp_path, edit, message):
    path = _edited(tmp_path, edit)
    try:
        with pytest.raises(ExperimentError) as raised:
            load_experiment(path)
        assert message in str(raised.value)
    finally:
        path.unlink()


def test_the_sections_hold_their_types_and_refuse_bad_values_built_in_code_too():
    config = load_experiment(SMOKE)
    assert config.arms.base == REPO / "configs" / "method.yaml" and config.arms.checkpoints == (4,)
    assert config.reference.kind == "fit" and config.reference.steps == 2 and config.data["tiny"].kind == "render"
    assert config.grid.variants["paper_lr"].lambdas == (0.0, 2.0) and config.eval.suites == ("buckets",)
    assert config.endpoints.interactions["c2_azimuth"].held_out == "c2_azimuth/extrap"
    with pytest.raises(ExperimentError, match="multiples of checkpoint_every=4"):
        replace(config.arms, checkpoints=(2,))
    with pytest.raises(ExperimentError, match="at least 3 training seeds"):
        Grid((0, 1), config.grid.variants)
    with pytest.raises(ExperimentError, match="stats.resamples must be an integer >= 100"):
        StatsSettings(resamples=10)
    with pytest.raises(ExperimentError, match="executor.max_parallel"):
        replace(config.executor, max_parallel=0)
    with pytest.raises(ExperimentError, match="eval.settings.seed: the evaluation seed is eval.seed"):
        replace(config.eval, settings={"seed": 3})


def test_the_command_plans_and_names_a_bad_config(tmp_path, capsys):
    from scvc_lightning.commands.experiment import main

    assert main(["plan", str(SMOKE)]) == 0
    printed = capsys.readouterr().out
    assert "fit                  7 jobs: 7 pending" in printed and "15 jobs;" in printed
    path = _edited(tmp_path, lambda d: d["grid"].update(seeds=[0, 1]))
    try:
        assert main(["plan", str(path)]) == 2
    finally:
        path.unlink()
    assert "scvc experiment: grid.seeds: a claim about the method needs at least 3" in capsys.readouterr().err


def test_the_runs_configs_are_checked_to_differ_in_lambda_and_seed_only(tmp_path):
    from scvc_lightning.report.experiment import check_saved_configs

    def saved(lam, seed, lr=5e-5, root="a", every=500):
        path = tmp_path / f"{lam}-{seed}-{lr}-{root}-{every}.yaml"
        run = f"/{root}/{lam}/{seed}"  # each run's own directories sit inside the callback and logger lists
        trainer = {"default_root_dir": run,
                   "logger": [{"class_path": "CSVLogger", "init_args": {"save_dir": run, "name": "logs"}}],
                   "callbacks": [{"class_path": "ModelCheckpoint",
                                  "init_args": {"dirpath": f"{run}/ckpt", "every_n_train_steps": every}}]}
        path.write_text(yaml.safe_dump({"seed_everything": seed, "model": {"lambda_cv": lam, "noise_seed": seed,
                                                                           "optimizer": {"lr": lr}},
                                        "data": {"seed": seed}, "trainer": trainer}))
        return path

    check_saved_configs({"v": [saved(0.0, 0), saved(2.0, 1, root="b")]})
    with pytest.raises(ValueError, match=r"differ in \['model.optimizer.lr'\]"):
        check_saved_configs({"v": [saved(0.0, 0), saved(2.0, 0, lr=3e-4)]})
    with pytest.raises(ValueError, match=r"differ in \['trainer.callbacks.0.init_args.every_n_train_steps'\]"):
        check_saved_configs({"v": [saved(0.0, 0), saved(2.0, 1, every=250)]})

    # a fit saved by a newer denoiser that writes its new argument down at the default is the same setting
    def denoiser(path, **extra):
        data = yaml.safe_load(path.read_text())
        data["model"]["denoiser"] = {"class_path": "scvc_lightning.denoisers.ReferenceDenoiser",
                                     "init_args": {"dim": 128, **extra}}
        path.write_text(yaml.safe_dump(data))
        return path

    older, newer = denoiser(saved(0.0, 0)), denoiser(saved(0.1, 1, root="b"), instruction_bias=False)
    check_saved_configs({"v": [older, newer]})
    changed = denoiser(saved(0.1, 2, root="c"), instruction_bias=True)
    with pytest.raises(ValueError, match=r"differ in \['model.denoiser.init_args.instruction_bias'\]"):
        check_saved_configs({"v": [older, changed]})
    other_default = denoiser(saved(0.1, 2, root="d"), depth=4)  # ReferenceDenoiser's default depth is 4 too
    check_saved_configs({"v": [older, other_default]})
    with pytest.raises(ValueError, match=r"differ in \['model.denoiser.init_args.depth'\]"):
        check_saved_configs({"v": [older, denoiser(saved(0.1, 3, root="e"), depth=2)]})


# ---- jobs: skip, resume, refuse ------------------------------------------------------------------------------


def test_a_job_runs_once_then_skips_and_refuses_changed_settings_or_inputs(tmp_path):
    calls = []

    def body(job, directory, inputs):
        calls.append(job.name)
        return {"value": job.settings["x"] + sum(i["value"] for i in inputs.values())}

    a, b = Job("a", "k", {"x": 1}), Job("b", "k", {"x": 10}, needs=("a",))
    check_plan([a, b])
    with pytest.raises(PlanError, match="planned at or after it"):
        check_plan([b, a])
    assert status(tmp_path, a) == "pending"
    with pytest.raises(JobSettingsError, match="needs a, which is not done"):
        run_job(b, tmp_path, body)
    assert run_job(a, tmp_path, body) == {"value": 1} and run_job(b, tmp_path, body) == {"value": 11}
    assert run_job(a, tmp_path, body) == {"value": 1} and calls == ["a", "b"]  # done: skipped
    with pytest.raises(JobSettingsError, match=r"other settings \(x: 1 -> 2\)"):
        status(tmp_path, Job("a", "k", {"x": 2}))
    (tmp_path / "a" / "done.json").unlink()
    assert status(tmp_path, a) == "started"  # cut off: runs again
    run_job(a, tmp_path, lambda job, d, i: {"value": 5})
    with pytest.raises(JobSettingsError, match=r"was done on other inputs: \['a'\]"):
        status(tmp_path, b)


def test_the_local_executor_runs_jobs_in_processes_in_order_and_resumes(tmp_path, monkeypatch):
    """submitit's local executor: at most max_parallel at a time, a job after its inputs, a failure blocks only
    its dependants, and a second run submits only what is not done."""
    from scvc_lightning.executor import ExecutionError, execute, raise_if_failed

    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(REPO / "tests" / "data"), os.environ.get("PYTHONPATH", "")]))
    from job_helpers import run_sleep_job

    jobs = [Job("a", "sleep", {"seconds": 0.5}), Job("b", "sleep", {"seconds": 0.5}),
            Job("c", "sleep", {"seconds": 0.1, "fail": True}, needs=("a",)),
            Job("d", "sleep", {"seconds": 0.1}, needs=("c",)), Job("e", "sleep", {"seconds": 0.1}, needs=("a", "b"))]
    report = execute(jobs, tmp_path, run_sleep_job, max_parallel=2, poll_seconds=0.2, log=lambda _: None)
    assert sorted(report.done) == ["a", "b", "e"] and list(report.failed) == ["c"] and report.blocked == ["d"]
    assert "RuntimeError: told to fail" in report.failed["c"] and "logs:" in report.failed["c"]
    spans = {n: json.loads((tmp_path / n / "done.json").read_text())["outputs"] for n in ("a", "b", "e")}
    assert spans["e"]["start"] >= max(spans["a"]["end"], spans["b"]["end"])  # after both inputs
    assert spans["a"]["pid"] != spans["b"]["pid"] != os.getpid()  # separate processes
    assert spans["b"]["start"] < spans["a"]["end"]  # side by side
    with pytest.raises(ExecutionError, match="c: RuntimeError: told to fail"):
        raise_if_failed(report)
    jobs[2] = Job("c", "sleep", {"seconds": 0.1}, needs=("a",))  # fixed: its settings changed, so delete it first
    (tmp_path / "c" / "settings.json").unlink()
    again = execute(jobs, tmp_path, run_sleep_job, max_parallel=2, poll_seconds=0.2, log=lambda _: None)
    assert sorted(again.skipped) == ["a", "b", "e"] and sorted(again.done) == ["c", "d"] and not again.failed


# ---- the report's statistics on known records --------------------------------------------------------------


LIFT_CELLS = {"nominal": [("Lift", [0, 0, 100, 0, 0])],
              "c2_azimuth/interp": [("Lift", [25, 0, 100, 0, 0]), ("Lift", [-25, 0, 100, 0, 0])],
              "c2_azimuth/extrap": [("Lift", [70, 0, 100, 0, 0]), ("Lift", [-70, 0, 100, 0, 0])],
              "c2_azimuth/in_dist": [("Lift", [40, 0, 100, 0, 0]), ("Lift", [-40, 0, 100, 0, 0])]}


def _write_runs(tmp_path: Path, config: ExperimentConfig, outcome, cells=LIFT_CELLS,
                trial_seed=lambda task, k: 1000 + k) -> dict[str, dict]:
    """Merged-evaluation outputs whose episodes succeed as ``outcome(variant, lam, seed, step, bucket, cell, trial)``
    says, for every result job of the plan; and fit outputs with an empty metrics file. ``cells``: bucket ->
    [(task, camera)], ``trial_seed(task, k)``: the episode seed of trial k (shared states: the same for all)."""
    inputs: dict[str, dict] = {}
    layout = Layout.of(config)
    for arm in layout.arms:
        inputs[arm.fit_job] = {"metrics": str(tmp_path / "none.csv")}
    for ev in layout.evaluations():
        variant, lam, seed, step, suite = ev.arm.variant, ev.arm.lambda_cv, ev.arm.seed, ev.step, ev.suite
        run = tmp_path / ev.result_job
        run.mkdir(parents=True)
        for bucket, cams in cells.items():
            if (bucket == "nominal") != (suite == "nominal"):
                continue
            for c, (task, cam) in enumerate(cams):
                for k in range(4):
                    append_record(run / "episodes.jsonl", EpisodeRecord(
                        make_task_id(task, cam), task, cam, bucket, k, trial_seed(task, k),
                        bool(outcome(variant, lam, seed, step, bucket, c, k)), 10))
        inputs[ev.result_job] = {"run": str(run)}
    return inputs


def _paper_lr_only(config: ExperimentConfig, resamples: int | None = None) -> ExperimentConfig:
    """The grid's paper_lr variant alone (with its A/A seeds), at ``resamples`` bootstrap resamples."""
    stats = config.stats if resamples is None else replace(config.stats, resamples=resamples)
    return replace(config, grid=replace(config.grid, variants={"paper_lr": config.grid.variants["paper_lr"]}),
                   stats=stats)


def test_the_report_recovers_known_differences_and_its_intervals_behave(tmp_path):
    from scvc_lightning.report.experiment import analyse

    config = _paper_lr_only(load_experiment(GRID), resamples=2000)

    def outcome(variant, lam, seed, step, bucket, cell, trial):
        if bucket == "c2_azimuth/extrap":  # the method always succeeds, the control never: +100 exactly
            return lam > 0
        if bucket == "c2_azimuth/interp":  # the method helps only at the last checkpoint: +50 on average
            return lam > 0 and step == 1000
        if bucket == "nominal":  # training seeds decide, the same way in both arms: Delta 0
            return seed % 2 == 0
        return (trial + seed) % 2 == 0  # in-dist: trial noise shared by the arms: Delta 0

    results = analyse(config, Layout.of(config), _write_runs(tmp_path, config, outcome))
    rows = results["variants"]["paper_lr"]["2.0"]["rows"]
    extrap, interp = rows["c2_azimuth/extrap"], rows["c2_azimuth/interp"]
    assert extrap["hierarchical"]["delta"] == 100.0 and extrap["hierarchical"]["low"] == pytest.approx(100.0)
    assert interp["hierarchical"]["delta"] == 50.0
    assert interp["per_step"]["500"]["delta"] == 0.0 and interp["per_step"]["1000"]["delta"] == 100.0
    assert rows["nominal"]["hierarchical"]["delta"] == 0.0 and rows["nominal"]["control_per_seed"] == [100, 0, 100]
    # every cell's trial k from one seed: shared initial states
    assert rows["c2_azimuth/extrap"]["shared_trials"] and rows["c2_azimuth/extrap"]["initial_states"] == "shared"
    contrast = results["variants"]["paper_lr"]["2.0"]["interactions"]["c2_azimuth"]
    assert contrast["delta"] == pytest.approx(100.0)  # extrap +100 minus in-dist 0
    assert [p["delta"] for p in extrap["per_seed"]] == [100.0, 100.0, 100.0]
    aa = results["aa"]["nominal"]  # seeds 0,1,2 against 3,4,5: 100/0/100 against 0/100/0 success
    assert aa["hierarchical"]["low"] <= 0.0 <= aa["hierarchical"]["high"]
    assert results["variants"]["paper_lr"]["2.0"]["rliable"]["c2_azimuth/extrap"]["probability_of_improvement"][
        "value"] == pytest.approx(1.0)
    assert np.isfinite(extrap["cell_only"]["delta"])


def test_the_report_tables_every_run_and_how_often_nominal_outcomes_agree(tmp_path):
    from scvc_lightning.report.experiment import per_run, per_run_markdown

    config = _paper_lr_only(load_experiment(GRID))

    def outcome(variant, lam, seed, step, bucket, cell, trial):
        if bucket == "nominal":  # control seeds 0 and 2 succeed from every state, seed 1 from trials 0-1 only;
            return trial < 2 if (seed == 1 and lam == 0) else lam < 2  # lambda 2 never succeeds
        return lam == 0

    table = per_run(config, Layout.of(config), _write_runs(tmp_path, config, outcome))
    assert table["runs"][Arm("paper_lr", 0.0, 1).fit_job]["step1000/nominal"] == {
        "successes": 2, "episodes": 4, "mean_steps": 10.0}
    assert table["runs"][Arm("paper_lr", 0.5, 0).fit_job]["step500/buckets"]["successes"] == 0
    agreement = table["nominal_agreement"]
    assert agreement["paper_lr lambda 0: seed 0 vs seed 2"] == 1.0
    assert agreement["paper_lr lambda 0: seed 0 vs seed 1"] == 0.5
    assert agreement["paper_lr lambda 2 vs lambda 0: seed 0"] == 0.0
    assert agreement["paper_lr lambda 0.1 vs lambda 0: seed 1"] == 0.5  # its own seed's control, not seed 0's
    assert "| fit/paper_lr/lambda0/seed1 | 2/4 (10) | 2/4 (10) |" in per_run_markdown(config, table)


def test_the_report_contrasts_within_each_base_task_and_groups_its_initial_states(tmp_path):
    """LIBERO-Plus-like records: two base tasks with their own initial states, each with cameras in the extrap
    and in-dist buckets. The method helps task A's extrapolation only: the contrast within A is +100, within B 0,
    and the pooled one the cell-weighted mean (2 of 3 cells); the trials are grouped by base task."""
    from scvc_lightning.report.experiment import analyse

    config = _paper_lr_only(load_experiment(GRID), resamples=2000)
    cells = {"nominal": [("task_a", [0, 0, 100, 0, 0]), ("task_b", [0, 0, 100, 0, 0])],
             "c2_azimuth/extrap": [("task_a", [70, 0, 100, 0, 0]), ("task_a", [75, 0, 100, 0, 0]),
                                   ("task_b", [-70, 0, 100, 0, 0])],
             "c2_azimuth/in_dist": [("task_a", [40, 0, 100, 0, 0]), ("task_b", [-40, 0, 100, 0, 0])],
             "c2_azimuth/interp": [("task_a", [25, 0, 100, 0, 0])]}

    def outcome(variant, lam, seed, step, bucket, cell, trial):
        return lam > 0 and bucket == "c2_azimuth/extrap" and cell < 2  # task A's two extrapolation cameras

    inputs = _write_runs(tmp_path, config, outcome, cells, trial_seed=lambda task, k: hash(task) % 1000 * 10 + k)
    results = analyse(config, Layout.of(config), inputs)["variants"]["paper_lr"]["0.1"]
    assert results["rows"]["c2_azimuth/extrap"]["initial_states"] == "shared within 2 groups"
    within = results["interactions_within_task"]["c2_azimuth"]
    assert sorted(within) == ["task_a", "task_b"]
    assert within["task_a"]["delta"] == pytest.approx(100.0) and within["task_b"]["delta"] == pytest.approx(0.0)
    assert results["interactions"]["c2_azimuth"]["delta"] == pytest.approx(200.0 / 3)


def test_the_report_sums_what_each_kind_of_job_cost(tmp_path):
    from scvc_lightning.report.experiment import costs, costs_markdown

    a, b = Arm("v", 0.0, 0), Arm("v", 2.0, 0)
    layout = Layout(("d",), (a, b), (5,), ("nominal", "buckets"), 2)
    nominal_a, buckets_a = layout.evaluation(a, 5, "nominal"), layout.evaluation(a, 5, "buckets")
    buckets_b = layout.evaluation(b, 5, "buckets")
    done = [(a.fit_job, "fit", 100.0), (b.fit_job, "fit", 300.0), (nominal_a.part_job(0), "eval", 20.0),
            (buckets_a.part_job(0), "eval", 50.0), (buckets_b.part_job(1), "eval", 70.0),
            (buckets_b.merge_job, "merge", 3.0)]  # the other parts, merges and the data never ran
    for name, kind, seconds in done:
        (tmp_path / name).mkdir(parents=True)
        (tmp_path / name / "done.json").write_text(json.dumps({"kind": kind, "seconds": seconds}))
    (tmp_path / "stray").mkdir()  # not a job of the layout: not counted
    (tmp_path / "stray" / "done.json").write_text(json.dumps({"kind": "fit", "seconds": 1e6}))
    table = costs(tmp_path, layout)
    assert table == {"eval (buckets)": {"jobs": 2, "seconds": 120.0, "median_seconds": 60.0},
                     "eval (nominal)": {"jobs": 1, "seconds": 20.0, "median_seconds": 20.0},
                     "fit": {"jobs": 2, "seconds": 400.0, "median_seconds": 200.0},
                     "merge (buckets)": {"jobs": 1, "seconds": 3.0, "median_seconds": 3.0}}
    assert "| fit | 2 | 400 | 200.0 |" in costs_markdown(table)
