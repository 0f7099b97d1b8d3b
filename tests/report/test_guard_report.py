"""`scvc report guard`: reads the guard back from real CSV and TensorBoard logs and draws it with 1/(1+4 lambda)."""

from __future__ import annotations

import base64
import io
import re
import time

import numpy as np
import pytest
from PIL import Image

from scvc_lightning.report import guard_dashboard as G
from scvc_lightning.commands.report import main as report_main


def test_runs_are_found_under_a_parent_and_each_listed_once(tiny_runs):
    runs = G.load_guard_runs([tiny_runs["root"]])
    # two arms, each written by CSVLogger and TensorBoardLogger into one version_0: one entry per arm
    assert sorted(r.label for r in runs) == ["selective/version_0", "wrong/version_0"]
    for run in runs:
        assert run.source == "csv" and not (run.log_dir.parent / "version_1").exists()
        assert list(run.log_dir.glob(G.EVENTS_GLOB))
        assert run.steps.tolist() == [0, 1]  # one guard evaluation after each of the two steps
        assert np.all((run.values > 0) & (run.values < 10))
        assert sorted(run.per_sigma) == ["0.5", "2"]


def test_reference_level_is_one_over_one_plus_four_lambda(tiny_runs):
    for arm in ("selective", "wrong"):
        (run,) = G.load_guard_runs([tiny_runs[arm]["dir"] / "version_0"])
        lam = tiny_runs[arm]["lambda"]
        assert run.reference == pytest.approx(1.0 / (1.0 + 4.0 * lam), rel=1e-6)
        assert run.reference_source == "logged guard/reference"


def test_tensorboard_log_holds_the_same_guard_as_the_csv_log(tiny_runs):
    log_dir = tiny_runs["selective"]["dir"] / "version_0"  # both loggers write this one folder
    csv_run = G.read_guard_run(log_dir)
    scalars = G.read_tensorboard_scalars(log_dir)
    steps, values = G._series(scalars[G.GUARD_KEY])
    np.testing.assert_array_equal(steps, csv_run.steps)
    np.testing.assert_allclose(values, csv_run.values, rtol=1e-6)
    assert G._series(scalars[G.REFERENCE_KEY])[1][-1] == pytest.approx(1 / 9, rel=1e-6)


def test_figure_draws_each_runs_reference_line(tiny_runs):
    runs = G.load_guard_runs([tiny_runs["selective"]["dir"], tiny_runs["wrong"]["dir"]])
    fig = G.guard_figure(runs, per_sigma=True)
    main_axes = fig.axes[0]
    flat = sorted(line.get_ydata()[0] for line in main_axes.lines if len(set(np.ravel(line.get_ydata()))) == 1
                  and line.get_linestyle() == "--")
    assert flat == pytest.approx([1 / 9, 1 / 3])
    series = [line for line in main_axes.lines if line.get_linestyle() == "-"]
    np.testing.assert_allclose(series[0].get_ydata(), runs[0].values)
    with_action = any(G.ACTION_VS_MEAN_KEY in run.action for run in runs)
    # main panel, the action panel when the runs logged the validation action metric, one per-sigma panel per run
    assert sum(ax.get_visible() for ax in fig.axes) == 1 + int(with_action) + len(runs)


def test_cli_writes_png_and_self_contained_html(tiny_runs, tmp_path, capsys):
    png, page = tmp_path / "guard.png", tmp_path / "guard.html"
    assert report_main(["guard", str(tiny_runs["root"]), "--out", str(png), "--per-sigma"]) == 0
    with Image.open(png) as image:
        assert image.format == "PNG" and image.size[0] > 500
    assert report_main(["guard", str(tiny_runs["root"]), "--out", str(page)]) == 0
    text = page.read_text()
    embedded = re.search(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    assert embedded is not None and "<table>" in text
    with Image.open(io.BytesIO(base64.b64decode(embedded.group(1)))) as image:
        assert image.format == "PNG"
    runs = G.load_guard_runs([tiny_runs["root"]])
    for run in runs:
        assert f"{run.last:.4f}" in text and f"{run.reference:.4f}" in text
    assert "wrong/version_0" in capsys.readouterr().out


def test_the_action_panel_draws_the_logged_ratio_against_the_mean_predictors_level(tmp_path):
    run_dir = tmp_path / "run" / "version_0"
    run_dir.mkdir(parents=True)
    (run_dir / "metrics.csv").write_text(
        "epoch,guard/covariant_ratio,guard/reference,step,val/action_mae,val/action_mae_vs_mean\n"
        "0,0.9,0.111,9,0.30,1.20\n0,0.8,0.111,19,0.10,0.40\n")
    (run,) = G.load_guard_runs([tmp_path])
    steps, values = run.action[G.ACTION_VS_MEAN_KEY]
    assert steps.tolist() == [9, 19] and values.tolist() == [1.2, 0.4]
    assert run.action[G.ACTION_MAE_KEY][1].tolist() == [0.3, 0.1]
    fig = G.guard_figure([run])
    action_axes = fig.axes[1]
    assert "action" in action_axes.get_title() and sum(ax.get_visible() for ax in fig.axes) == 2
    drawn = [line for line in action_axes.lines if line.get_linestyle() == "-"]
    np.testing.assert_allclose(drawn[0].get_ydata(), [1.2, 0.4])
    assert [line.get_ydata()[0] for line in action_axes.lines if line.get_linestyle() == "--"] == [1.0]
    (row,) = G.last_values_table([run])
    assert row["last val/action_mae_vs_mean"] == "0.4000" and row["last val/action_mae"] == "0.1000"
    # a log without the action metric keeps the one-panel figure
    (run_dir / "metrics.csv").write_text("epoch,guard/covariant_ratio,step\n0,0.9,9\n")
    (bare,) = G.load_guard_runs([tmp_path])
    assert bare.action == {} and sum(ax.get_visible() for ax in G.guard_figure([bare]).axes) == 1


def test_reference_falls_back_to_lambda_in_hparams(tmp_path):
    run_dir = tmp_path / "old" / "version_0"
    run_dir.mkdir(parents=True)
    (run_dir / "metrics.csv").write_text("epoch,guard/covariant_ratio,step,train/loss\n0,,0,1.0\n0,0.9,9,\n0,0.5,19,\n")
    (run_dir / "hparams.yaml").write_text("lambda_cv: 1.5\nframes: invariant_and_covariant\n")
    (run,) = G.load_guard_runs([tmp_path])
    assert run.reference == pytest.approx(1 / 7) and "hparams.yaml" in run.reference_source
    assert run.steps.tolist() == [9, 19] and run.values.tolist() == [0.9, 0.5]


def test_missing_guard_names_the_file_searched_and_the_callback(tmp_path, capsys):
    run_dir = tmp_path / "noguard" / "version_0"
    run_dir.mkdir(parents=True)
    (run_dir / "metrics.csv").write_text("epoch,step,train/loss\n0,9,1.0\n")
    with pytest.raises(G.GuardLogError, match=r"metrics\.csv.*CovariantGuard"):
        G.load_guard_runs([tmp_path])
    assert report_main(["guard", str(tmp_path), "--out", str(tmp_path / "g.png")]) == 2
    assert "CovariantGuard" in capsys.readouterr().err
    with pytest.raises(G.GuardLogError, match="no logs under"):
        G.load_guard_runs([_empty(tmp_path)])
    with pytest.raises(FileNotFoundError, match="does not exist"):
        G.load_guard_runs([tmp_path / "missing"])
    assert report_main(["guard", str(tmp_path), "--out", str(tmp_path / "g.pdf")]) == 2
    assert ".png or .html" in capsys.readouterr().err


def _empty(root):
    path = root / "empty"
    path.mkdir()
    return path


def _summary(run, key: str) -> float:
    # once the wandb service has applied define_metric(summary="last") the entry reads {"last": value}; before
    # that it is the plain last value
    value = run.summary[key]
    return float(value if isinstance(value, (int, float)) else value["last"])


def test_wandb_offline_fit_defines_the_guard_metrics(tiny_runs, tmp_path, monkeypatch):
    """A 2-step fit with WandbLogger(offline=True): the callback defines guard/* and records guard_reference."""
    import lightning as L
    from lightning.pytorch.loggers import WandbLogger

    import wandb
    from scvc_lightning.callbacks import CovariantGuard
    from scvc_lightning.data.datamodule import PairDataModule
    from scvc_lightning.denoisers import ReferenceDenoiser
    from scvc_lightning.latents import SpaceToDepthCodec
    from scvc_lightning.module import SCVCModule

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    denoiser = ReferenceDenoiser(frame_channels=12, frame_height=8, frame_width=8, patch_size=4, dim=16, depth=1,
                                 num_heads=2)
    module = SCVCModule(denoiser=denoiser, codec=SpaceToDepthCodec(2), lambda_cv=2.0)
    dm = PairDataModule(shards=str(tiny_runs["shards"]), batch_size=4, num_workers=0, shuffle_buffer=0)
    logger = WandbLogger(offline=True, save_dir=str(tmp_path), project="scvc-test")
    trainer = L.Trainer(max_steps=2, val_check_interval=1, limit_val_batches=1, check_val_every_n_epoch=None,
                        logger=logger, callbacks=[CovariantGuard(sigmas=[0.5, 2.0])], enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0)
    try:
        trainer.fit(module, dm)
        run = logger.experiment
        assert run.settings.mode == "offline" or run.offline
        assert run.config["guard_reference"] == pytest.approx(1 / 9)
        guard_callback = trainer.callbacks[[type(c) for c in trainer.callbacks].index(CovariantGuard)]
        assert _summary(run, "guard/covariant_ratio") == pytest.approx(guard_callback.last["guard/covariant_ratio"],
                                                                       rel=1e-6)
        assert _summary(run, "guard/reference") == pytest.approx(1 / 9)
        run_dir = run.dir
    finally:
        wandb.finish()
    offline = sorted((tmp_path / "wandb").glob("offline-run-*"))
    assert offline, "no offline run directory was written"
    deadline = time.monotonic() + 30.0  # the wandb service process may still be writing its transaction log
    while True:
        records = b"".join(p.read_bytes() for p in offline[0].glob("*.wandb"))
        if b"guard/*" in records or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert b"guard/*" in records  # the define_metric record of the guard panel
    assert str(offline[0]) in str(run_dir)
