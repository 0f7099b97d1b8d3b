"""`scvc fit|validate|test|predict` through LightningCLI on the shipped shards, from every shipped config."""

from __future__ import annotations

import csv
import importlib
from pathlib import Path

import pytest
import torch
import yaml

from scvc_lightning.cli import TOOL_SUBCOMMANDS, main

REPO = Path(__file__).resolve().parents[1]
METHOD = REPO / "configs" / "method.yaml"
OVERLAYS = ["control", "wrong_coordinate", "independent_noise", "derangement"]  # configs/arms/<name>.yaml
ARM_KEYS = {"lambda_cv", "ramp_fraction", "frames", "noise", "pairing"}  # the `# arm` lines of method.yaml


def arm_configs(name: str) -> list[Path]:
    """The --config files of an arm: method.yaml, then the arm's overlay."""
    return [METHOD] + ([] if name == "method" else [REPO / "configs" / "arms" / f"{name}.yaml"])


def arm_model(name: str) -> dict:
    """The arm's ``model`` section: method.yaml's with the overlay's keys on top."""
    model: dict = {}
    for config in arm_configs(name):
        model.update(yaml.safe_load(config.read_text()).get("model", {}))
    return model


def overrides(tmp_path: Path, max_steps: int = 2, every: int = 1) -> list[str]:
    """Point logs and checkpoints into tmp_path and keep the run to a few steps."""
    cfg = {"trainer": {
        "default_root_dir": str(tmp_path),
        "logger": [{"class_path": "lightning.pytorch.loggers.CSVLogger",
                    "init_args": {"save_dir": str(tmp_path), "name": "run", "version": 0}}],
        "callbacks": [
            {"class_path": "lightning.pytorch.callbacks.EMAWeightAveraging", "init_args": {"decay": 0.9}},
            {"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
             "init_args": {"dirpath": str(tmp_path / "ckpt"), "every_n_train_steps": every, "save_top_k": -1,
                           "save_last": True}},
        ],
        "enable_progress_bar": False,
    }}
    path = tmp_path / "override.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return ["--config", str(path), "--trainer.max_steps", str(max_steps), "--trainer.limit_val_batches", "1",
            "--trainer.val_check_interval", str(max_steps), "--trainer.log_every_n_steps", "1",
            "--data.num_workers", "0", "--data.batch_size", "4", "--data.shards", str(REPO / "shards")]


def _help_text(argv: list[str], capsys) -> str:
    try:
        assert main(argv) == 0
    except SystemExit as exit_:  # argparse's --help
        assert exit_.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("name", sorted(TOOL_SUBCOMMANDS))
def test_every_tool_is_a_command_module_with_build_parser_and_main(name, capsys):
    module_name = TOOL_SUBCOMMANDS[name][0]
    assert module_name == f"scvc_lightning.commands.{name}"
    module = importlib.import_module(module_name)
    if name == "report":  # a dispatcher over one command module per report
        modules = [importlib.import_module(m) for m, _ in module.SUBCOMMANDS.values()]
        for sub, m in zip(module.SUBCOMMANDS, modules):
            assert callable(m.build_parser) and callable(m.main)
            assert f"scvc report {sub}" in _help_text(["report", sub, "--help"], capsys)
    else:
        assert callable(module.build_parser) and callable(module.main)
    assert f"scvc {name}" in _help_text([name, "--help"], capsys)


def read_metrics(tmp_path: Path) -> list[dict]:
    with open(tmp_path / "run" / "version_0" / "metrics.csv") as f:
        return list(csv.DictReader(f))


def flatten(d, prefix=""):
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        out.update(flatten(v, key + ".") if isinstance(v, dict) else {key: v})
    return out


@pytest.mark.parametrize("name", OVERLAYS)
def test_arm_overlays_change_only_arm_lines_of_the_method(name):
    method = flatten(yaml.safe_load(METHOD.read_text()))
    overlay = flatten(yaml.safe_load((REPO / "configs" / "arms" / f"{name}.yaml").read_text()))
    assert overlay and set(overlay) <= {f"model.{k}" for k in ARM_KEYS}
    assert all(overlay[k] != method[k] for k in overlay)  # each key it states is a change
    arm_lines = {line.split(":")[0].strip() for line in METHOD.read_text().splitlines() if line.endswith("# arm")}
    assert arm_lines == ARM_KEYS


@pytest.mark.parametrize("subcommand", ["fit", "validate", "test"])
@pytest.mark.parametrize("name", ["method", *OVERLAYS])
def test_the_run_name_follows_the_overlay(name, subcommand, capsys):
    """As a user types it: the subcommand, then the configs; the loggers' names resolve from the merged model."""
    args = [a for c in arm_configs(name) for a in ("--config", str(c))]
    with pytest.raises(SystemExit) as exit_:
        main([subcommand, *args, "--print_config"])
    assert exit_.value.code == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    merged = arm_model(name)
    expected = f"{merged['frames']}-{merged['noise']}-{merged['pairing']}-lambda{merged['lambda_cv']}"
    assert [logger["init_args"]["name"] for logger in printed["trainer"]["logger"]] == [expected, expected]


@pytest.mark.slow
def test_one_run_one_folder_and_the_fit_says_where(tmp_path):
    """Both loggers write one version folder, a second run the next one, and the fit's last lines name them."""
    import subprocess
    import sys

    command = [sys.executable, "-m", "scvc_lightning.cli", "fit", "--config", str(METHOD), "--config",
               str(REPO / "configs" / "arms" / "control.yaml"), "--data.shards", str(REPO / "shards"),
               "--trainer.max_steps", "2", "--trainer.limit_val_batches", "1", "--trainer.log_every_n_steps", "1",
               "--data.num_workers", "0"]
    for version in (0, 1):
        proc = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr[-3000:]
        run = Path("runs") / "invariant-shared-matched-lambda0.0" / f"version_{version}"
        lines = proc.stdout.strip().splitlines()
        assert lines[-2:] == [f"fit run directory: {run}", f"last checkpoint: {run / 'checkpoints' / 'last.ckpt'}"]
        folder = tmp_path / run
        assert (folder / "metrics.csv").is_file() and list(folder.glob("events.out.tfevents.*"))
        assert (folder / "checkpoints" / "last.ckpt").is_file() and (folder / "config.yaml").is_file()
    assert sorted(p.name for p in (tmp_path / run).parent.iterdir()) == ["version_0", "version_1"]
    assert "Epoch 0/-" not in proc.stdout + proc.stderr


@pytest.mark.slow
@pytest.mark.parametrize("name", ["method", *OVERLAYS])
def test_fit_a_few_steps_from_every_shipped_config(name, tmp_path):
    main(["fit", *[a for c in arm_configs(name) for a in ("--config", str(c))], *overrides(tmp_path)])
    rows = read_metrics(tmp_path)
    logged = {k for row in rows for k, v in row.items() if v != ""}
    for key in ("train/loss", "train/loss_supervised", "train/loss_consistency", "train/lambda_cv",
                "train/pair_fraction", "val/loss"):
        assert key in logged, f"{name}: {key} not logged ({sorted(logged)})"
    losses = [float(r["train/loss"]) for r in rows if r.get("train/loss")]
    assert len(losses) == 2 and all(torch.isfinite(torch.tensor(losses)))
    lam = [float(r["train/lambda_cv"]) for r in rows if r.get("train/lambda_cv")]
    expected = arm_model(name)["lambda_cv"]
    # ramp over 2% of 2 steps is shorter than one step: step 0 has lambda 0, step 1 the full value
    assert lam == [0.0, expected]
    assert (tmp_path / "ckpt" / "last.ckpt").exists()


@pytest.mark.slow
def test_checkpoint_holds_blockspec_and_statistics_and_resumes(tmp_path):
    main(["fit", "--config", str(REPO / "configs" / "method.yaml"), *overrides(tmp_path, max_steps=2)])
    ckpt_path = tmp_path / "ckpt" / "last.ckpt"
    ckpt = torch.load(ckpt_path, weights_only=True)
    assert ckpt["scvc"]["block_spec"]["frames"][5]["role"] == "covariant"
    assert set(ckpt["scvc"]["normalization"]) == {"proprio", "proprio_future", "actions", "value"}
    assert ckpt["global_step"] == 2
    # resume to step 4 from the step-2 checkpoint
    resumed = tmp_path / "resumed"
    resumed.mkdir()
    main(["fit", "--config", str(REPO / "configs" / "method.yaml"), *overrides(resumed, max_steps=4),
          "--ckpt_path", str(ckpt_path)])
    again = torch.load(resumed / "ckpt" / "last.ckpt", weights_only=True)
    assert again["global_step"] == 4
    assert "current_model_state" in again  # EMA: state_dict is the average, the raw weights are kept beside it
    from scvc_lightning.module import SCVCModule

    module = SCVCModule.load_for_inference(str(resumed / "ckpt" / "last.ckpt"))
    assert module.normalizer is not None and module.frame_shape == (192, 8, 8)
    ema = again["state_dict"]
    name = next(k for k in ema if k.endswith("patch_in.weight"))
    assert torch.equal(module.state_dict()[name], ema[name])


@pytest.mark.slow
def test_validate_test_and_predict_subcommands(tmp_path):
    main(["fit", "--config", str(REPO / "configs" / "method.yaml"), *overrides(tmp_path, max_steps=1)])
    ckpt = str(tmp_path / "ckpt" / "last.ckpt")
    for sub in ("validate", "test", "predict"):
        out = tmp_path / sub
        out.mkdir()
        overrides(out)  # writes out/override.yaml (loggers into tmp)
        main([sub, "--config", str(REPO / "configs" / "method.yaml"), "--config", str(out / "override.yaml"),
              "--data.shards", str(REPO / "shards"), "--data.num_workers", "0", "--data.batch_size", "4",
              "--trainer.limit_val_batches", "1", "--trainer.limit_test_batches", "1",
              "--trainer.limit_predict_batches", "1", "--ckpt_path", ckpt])
        if sub != "predict":
            rows = read_metrics(out)
            key = "val/loss" if sub == "validate" else "test/loss"
            assert any(r.get(key) for r in rows), f"{sub} logged no {key}"


@pytest.mark.slow
def test_fit_without_an_optimizer_entry_uses_the_default_adamw(tmp_path):
    config = yaml.safe_load((REPO / "configs" / "method.yaml").read_text())
    del config["model"]["optimizer"]
    path = tmp_path / "no_optimizer.yaml"
    path.write_text(yaml.safe_dump(config))
    main(["fit", "--config", str(path), *overrides(tmp_path, max_steps=1)])
    rows = read_metrics(tmp_path)
    assert any(r.get("train/loss") for r in rows)
