"""`scvc experiment run`: config validation, stage skipping and refusal, and the smoke experiment end to end."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import yaml
from liberoplus_data import TASK_CLASSIFICATION as OFFICIAL_TASKS

from scvc_lightning import experiment
from scvc_lightning.commands import experiment as experiment_command
from scvc_lightning.experiment import (STAGES, ExperimentError, check_stage, deep_merge, load_experiment,
                                       run_stage)

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "configs" / "experiment" / "heldout_smoke.yaml"
FULL = REPO / "configs" / "experiment" / "heldout.yaml"
NUM_BUCKETS = 13  # nominal + the 12 buckets of the packaged carve spec


def _variant(tmp_path: Path, edit: dict, name: str = "variant.yaml") -> Path:
    """A copy of the smoke config with ``edit`` deep-merged in; relative paths rewritten to stay valid."""
    data = yaml.safe_load(SMOKE.read_text())
    root = SMOKE.parent

    def absolute(value: str) -> str:
        return str((root / value).resolve())

    data["render"]["base"] = absolute(data["render"]["base"])
    data["render"]["settings"]["cameras"]["carve"] = absolute(data["render"]["settings"]["cameras"]["carve"])
    data["eval"]["base"] = absolute(data["eval"]["base"])
    data["train"]["base"] = absolute(data["train"]["base"])
    for key in ("reference", "control", "method"):
        if data["train"][key] is not None:
            data["train"][key] = absolute(data["train"][key])
    path = tmp_path / name
    path.write_text(yaml.safe_dump(deep_merge(data, edit)))
    return path


@pytest.mark.parametrize("path", [SMOKE, FULL])
def test_shipped_configs_load_and_plan_every_bucket(path):
    config = load_experiment(path, str(OFFICIAL_TASKS))
    settings = experiment.eval_settings(config, "x.ckpt", "0")
    buckets = settings["eval"]["buckets"]
    assert len(buckets) == NUM_BUCKETS and buckets[0] == "nominal" and "c2_azimuth/extrap" in buckets
    assert settings["eval"]["tasks"] == config.render["settings"]["tasks"]
    # the evaluation buckets come from the same carve file the render trains from
    assert settings["eval"]["carve"] == config.render["settings"]["cameras"]["carve"]
    assert config.train["reference_steps"] % config.train["checkpoint_every"] == 0


def test_deep_merge_replaces_leaves_and_keeps_siblings():
    base = {"a": {"b": 1, "c": [1, 2]}, "d": 3}
    assert deep_merge(base, {"a": {"c": [9]}, "e": 4}) == {"a": {"b": 1, "c": [9]}, "d": 3, "e": 4}
    assert base == {"a": {"b": 1, "c": [1, 2]}, "d": 3}


@pytest.mark.parametrize("edit, message", [
    ({"train": {"checkpoint_every": 3}}, "must divide train.reference_steps"),
    ({"train": {"batch_size": 0}}, "train.batch_size must be an integer >= 1"),
    ({"train": {"epochs": 3}}, "unknown key(s) ['epochs']"),
    ({"eval": {"settings": {"tasks": ["Stack"]}}}, "eval.settings.tasks"),
    ({"render": {"base": "/nonexistent/render.yaml"}}, "render.base: no file"),
    ({"surprise": 1}, "unknown key(s) ['surprise']"),
])
def test_bad_configs_are_refused_with_the_key(tmp_path, edit, message):
    with pytest.raises(ExperimentError, match=None) as info:
        load_experiment(_variant(tmp_path, edit), str(OFFICIAL_TASKS))
    assert message in str(info.value)


def test_arms_that_differ_beyond_lambda_are_refused(tmp_path):
    wrong = REPO / "configs" / "arms" / "wrong_coordinate.yaml"
    with pytest.raises(ExperimentError, match=r"differ in model.lambda_cv only, but differ in \['model.frames', "
                                              r"'model.lambda_cv'\]"):
        load_experiment(_variant(tmp_path, {"train": {"method": str(wrong)}}), str(OFFICIAL_TASKS))
    swapped = {"train": {"control": None, "method": str(REPO / "configs" / "arms" / "control.yaml")}}
    with pytest.raises(ExperimentError, match="needs model.lambda_cv 0"):
        load_experiment(_variant(tmp_path, swapped), str(OFFICIAL_TASKS))


def test_each_fit_is_the_base_then_its_overlays(tmp_path):
    config = load_experiment(SMOKE, str(OFFICIAL_TASKS))
    method, control = REPO / "configs" / "method.yaml", REPO / "configs" / "arms" / "control.yaml"
    assert experiment.fit_configs(config.train, "method") == [str(method)]
    assert experiment.fit_configs(config.train, "control") == [str(method), str(control)]
    assert experiment.fit_configs(config.train, "reference") == [str(method), str(control)]
    settings = experiment.fit_settings(config, "control", "shards", "0", None)
    assert settings["configs"] == [str(method), str(control)] and len(settings["configs_sha256"]) == 2
    listed = load_experiment(_variant(tmp_path, {"train": {"method": [], "control": [str(control)]}}),
                             str(OFFICIAL_TASKS))
    assert listed.train["method"] == [] and listed.train["control"] == [str(control)]
    with pytest.raises(ExperimentError, match="train.method must be an overlay path"):
        load_experiment(_variant(tmp_path, {"train": {"method": 3}}), str(OFFICIAL_TASKS))


def test_a_stage_runs_once_then_skips_and_refuses_changed_settings(tmp_path):
    calls = []

    def body(stage_dir: Path) -> dict:
        calls.append(stage_dir)
        return {"value": 1}

    timings: dict = {}
    first = run_stage(tmp_path, "compare", {"seed": 0}, body, timings)
    assert calls == [tmp_path / "compare"] and first["outputs"] == {"value": 1} and not timings["compare"]["skipped"]
    again = run_stage(tmp_path, "compare", {"seed": 0}, body, timings)
    assert len(calls) == 1 and again == first and timings["compare"]["skipped"]
    with pytest.raises(ExperimentError, match=r"stage 'compare'.*seed: 0 -> 1.*guard, report"):
        run_stage(tmp_path, "compare", {"seed": 1}, body, timings)
    assert len(calls) == 1


def test_a_started_stage_with_other_settings_is_refused(tmp_path):
    (tmp_path / "render").mkdir()
    (tmp_path / "render" / "settings.json").write_text(json.dumps({"stage": "render", "settings": {"n": 1}}))
    assert check_stage(tmp_path, "render", {"n": 1}) is False  # started, same settings: resume
    with pytest.raises(ExperimentError, match="stage 'render' .* started with other settings"):
        check_stage(tmp_path, "render", {"n": 2})


@pytest.mark.slow
@pytest.mark.sim
def test_smoke_experiment_writes_a_complete_report_and_a_rerun_skips_every_stage(tmp_path, capsys):
    out = tmp_path / "exp"
    argv = ["run", str(SMOKE), "--out", str(out), "--official-tasks", str(OFFICIAL_TASKS)]
    assert experiment_command.main(argv) == 0
    first = capsys.readouterr().out
    for stage in STAGES:
        done = json.loads((out / stage / "done.json").read_text())
        assert done["stage"] == stage and done["seconds"] >= 0
        assert f"] {stage}: finished in" in first

    config = yaml.safe_load(SMOKE.read_text())
    # the reference and both arms end at their step budget; the arms start from the reference's weights
    for stage, steps in (("reference", config["train"]["reference_steps"]), ("control", config["train"]["arm_steps"]),
                         ("method", config["train"]["arm_steps"])):
        ckpt = torch.load(out / stage / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
        assert ckpt["global_step"] == steps
        assert ckpt["hyper_parameters"]["single_view"] is (stage == "reference")
    control_hp = torch.load(out / "control" / "checkpoints" / "last.ckpt", weights_only=False)["hyper_parameters"]
    method_hp = torch.load(out / "method" / "checkpoints" / "last.ckpt", weights_only=False)["hyper_parameters"]
    assert control_hp["lambda_cv"] == 0.0 and method_hp["lambda_cv"] == 2.0
    assert control_hp["init_weights"] == method_hp["init_weights"] == str(out / "reference" / "checkpoints" /
                                                                          "last.ckpt")

    # both arms evaluated on identical cells with identical seeds (paired)
    cells = {}
    for arm in ("control", "method"):
        lines = (out / f"eval_{arm}" / "run" / "episodes.jsonl").read_text().splitlines()
        records = [json.loads(line) for line in lines]
        cells[arm] = sorted((r["task_id"], r["trial"], r["seed"], r["bucket"]) for r in records)
        assert len({r["bucket"] for r in records}) == NUM_BUCKETS
    assert cells["control"] == cells["method"]

    comparison = json.loads((out / "compare" / "comparison.json").read_text())
    assert len(comparison["rows"]) == NUM_BUCKETS
    for name in ("table.md", "table.csv", "forest.png", "comparison.json"):
        assert (out / "compare" / name).stat().st_size > 0
    assert (out / "guard" / "guard.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    report = (out / "report.md").read_text()
    for needle in ("git commit (when this report was written):", "## Wall time per stage", "| reference |",
                   "in-distribution preservation", "C2 azimuth", "compare/forest.png", "guard/guard.png",
                   "scvc experiment run", "## Guard at the final validation", "invariant disagreement: action"):
        assert needle in report, needle
    for link in ("compare/forest.png", "guard/guard.png", "eval_control/run/summary.md"):
        assert (out / link).is_file()

    mtimes = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    assert experiment_command.main(argv) == 0
    second = capsys.readouterr().out
    for stage in STAGES:
        assert f"] {stage}: done (" in second and f"] {stage}: running" not in second
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == mtimes

    # a changed setting of a finished stage is refused, naming the stage
    changed = _variant(tmp_path, {"eval": {"settings": {"trials": 2}}})
    assert experiment_command.main(["run", str(changed), "--out", str(out), "--official-tasks", str(OFFICIAL_TASKS)]) == 2
    assert "stage 'eval_control'" in capsys.readouterr().err


def test_adopting_shards_and_rendering_them_are_exclusive(tmp_path):
    shards = REPO / "shards"
    with pytest.raises(ExperimentError, match="either shards .* or settings"):
        load_experiment(_variant(tmp_path, {"render": {"shards": str(shards)}}), str(OFFICIAL_TASKS))
    (tmp_path / "empty").mkdir()
    data = yaml.safe_load(_variant(tmp_path, {}).read_text())
    data["render"] = {"shards": str(tmp_path / "empty"), "workers": 1}
    (tmp_path / "adopt.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(ExperimentError, match=r"render.shards \(index.json\)"):
        load_experiment(tmp_path / "adopt.yaml", str(OFFICIAL_TASKS))


def test_adopted_shards_are_leak_checked_and_hashed():
    shards = REPO / "shards"
    settings = {"adopt": str(shards), "render": json.loads((shards / "render_config.json").read_text())}
    outputs = experiment._adopt_shards(settings)(shards)
    index = json.loads((shards / "index.json").read_text())
    assert outputs["adopted"] and outputs["index_sha256"] == experiment.sha256_file(shards / "index.json")
    assert outputs["summary"]["num_pairs"] == sum(s["num_samples"] for s in index["shards"])


def test_an_adopted_reference_must_be_single_view(tmp_path):
    for single_view in (True, False):
        path = tmp_path / f"sv_{single_view}.ckpt"
        torch.save({"hyper_parameters": {"single_view": single_view}, "global_step": 700}, path)
        body = experiment._adopt_checkpoint({"adopt": str(path), "sha256": experiment.sha256_file(path)})
        if single_view:
            outputs = body(tmp_path)
            assert outputs["global_step"] == 700 and outputs["ckpt"] == str(path) and outputs["adopted"]
        else:
            with pytest.raises(ExperimentError, match="not a single-view reference"):
                body(tmp_path)


def test_a_fit_keeps_the_configs_callbacks_with_the_experiment_settings(tmp_path, monkeypatch):
    """The arms' callbacks: method.yaml's four, with the experiment's EMA decay, checkpoint directory and interval
    and guard batch cap; the guard keeps the config's sigma grid (so its dashboard matches plain `scvc fit`)."""
    from scvc_lightning import fitting

    config = load_experiment(SMOKE, str(OFFICIAL_TASKS))
    settings = experiment.fit_settings(config, "control", "shards", "0", ("ref.ckpt", "0"))
    launched = {}
    monkeypatch.setattr(fitting, "launch_fit", lambda configs, **kwargs: launched.update(configs=configs, **kwargs))
    with pytest.raises(ExperimentError, match="wrote no"):
        experiment._fit(settings)(tmp_path / "control")
    argv = fitting.fit_argv(launched["configs"], overlay=launched["overlay"], callback_args=launched["callback_args"],
                            overlay_path=launched["overlay_path"])
    assert argv[:5] == ["fit", "--config", settings["configs"][0], "--config", settings["configs"][1]]
    overlay = yaml.safe_load(Path(argv[6]).read_text())
    sigmas = [0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0]  # configs/method.yaml's grid
    assert overlay["trainer"]["callbacks"] == [
        {"class_path": "scvc_lightning.callbacks.WarmupEMA", "init_args": {"decay": 0.9}},
        {"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
         "init_args": {"save_last": True, "every_n_train_steps": 2, "save_top_k": -1,
                       "dirpath": str(tmp_path / "control" / "checkpoints")}},
        {"class_path": "lightning.pytorch.callbacks.LearningRateMonitor", "init_args": {"logging_interval": "step"}},
        {"class_path": "scvc_lightning.callbacks.CovariantGuard", "init_args": {"sigmas": sigmas, "max_batches": None}},
    ]
    assert overlay["model"] == {"single_view": False, "noise_seed": 0, "init_weights": "ref.ckpt"}
    assert overlay["trainer"]["max_steps"] == 4 and launched["ckpt_path"] is None
