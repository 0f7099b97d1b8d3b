"""`scvc_lightning.fitting`: the one fit launcher's arguments, its callback edits and an in-process fit."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from scvc_lightning.fitting import FitConfigError, callbacks_of, fit_argv, launch_fit

REPO = Path(__file__).resolve().parents[1]
GUARD = "scvc_lightning.callbacks.CovariantGuard"


def _write(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


def test_the_last_config_stating_callbacks_wins(tmp_path):
    a = _write(tmp_path / "a.yaml", {"trainer": {"callbacks": [{"class_path": "A"}]}})
    b = _write(tmp_path / "b.yaml", {"model": {"lambda_cv": 0.0}})
    c = _write(tmp_path / "c.yaml", {"trainer": {"callbacks": [{"class_path": "C"}]}})
    assert callbacks_of([a, b]) == [{"class_path": "A"}]
    assert callbacks_of([a, b, c]) == [{"class_path": "C"}]
    assert callbacks_of([b]) == []


def test_argv_orders_configs_overlay_args_and_resume(tmp_path):
    method = REPO / "configs" / "method.yaml"
    overlay_path = tmp_path / "o.yaml"
    argv = fit_argv([method], overlay={"trainer": {"max_steps": 3}}, callback_args={GUARD: {"max_batches": 1}},
                    overlay_path=overlay_path, args=["--data.batch_size", "4"], ckpt_path="last.ckpt")
    assert argv == ["fit", "--config", str(method), "--config", str(overlay_path), "--data.batch_size", "4",
                    "--ckpt_path", "last.ckpt"]
    written = yaml.safe_load(overlay_path.read_text())["trainer"]
    shipped = yaml.safe_load(method.read_text())["trainer"]["callbacks"]
    assert written["max_steps"] == 3 and len(written["callbacks"]) == len(shipped)
    for got, want in zip(written["callbacks"], shipped):
        extra = {"max_batches": 1} if want["class_path"] == GUARD else {}
        assert got == {**want, "init_args": {**want.get("init_args", {}), **extra}}
    assert fit_argv([method]) == ["fit", "--config", str(method)]  # nothing to overlay: no file written


def test_a_missing_or_repeated_callback_and_a_missing_overlay_path_are_refused(tmp_path):
    none = _write(tmp_path / "none.yaml", {"trainer": {"callbacks": []}})
    twice = _write(tmp_path / "twice.yaml", {"trainer": {"callbacks": [{"class_path": GUARD}, {"class_path": GUARD}]}})
    for config, found in ((none, 0), (twice, 2)):
        with pytest.raises(FitConfigError, match=f"expected one {GUARD} callback .* found {found}"):
            fit_argv([config], callback_args={GUARD: {"max_batches": 1}}, overlay_path=tmp_path / "o.yaml")
    with pytest.raises(FitConfigError, match="needs overlay_path"):
        fit_argv([none], overlay={"trainer": {"max_steps": 1}})
    with pytest.raises(FitConfigError, match="child-process fit only"):
        launch_fit([none], cwd=tmp_path)


@pytest.mark.slow
def test_an_in_process_fit_returns_its_checkpoint(tmp_path):
    """The bench rows' one-step fit: no shipped config, defaults plus an overlay; the checkpoint it names exists."""
    from scvc_lightning.benchmarks.evaluation import eval_checkpoint

    ckpt = eval_checkpoint(tmp_path, REPO / "shards")
    assert ckpt == tmp_path / "ckpt" / "bench.ckpt" and ckpt.is_file()
    run = launch_fit([tmp_path / "fit.yaml"], args=["--trainer.callbacks.init_args.filename", "again"], quiet=True)
    assert run.checkpoint == tmp_path / "ckpt" / "again.ckpt" and run.checkpoint.is_file()
    assert run.command[:2] == ["scvc", "fit"]
