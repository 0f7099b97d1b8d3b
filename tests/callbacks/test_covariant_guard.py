"""CovariantGuard on real held-out shards with denoisers whose guard ratio is known in closed form."""


import pytest
import torch
from torch import nn

from scvc_testing import write_synthetic_shards
from scvc_lightning.callbacks import CovariantGuard
from scvc_lightning.data.datamodule import PairDataModule
from scvc_lightning.latents import SpaceToDepthCodec
from scvc_lightning.module import SCVCModule


class Scaled(nn.Module):
    """D(x_sigma) = a * x_sigma: with shared noise, D0 - Dp = a (x0 - xp) on every generated frame."""

    def __init__(self, a: float):
        super().__init__()
        self.a = a
        self.dummy = nn.Parameter(torch.zeros(()))

    def forward(self, x_sigma, sigma, cond):
        return self.a * x_sigma + 0 * self.dummy


@pytest.fixture(scope="module")
def heldout(tmp_path_factory):
    root = write_synthetic_shards(tmp_path_factory.mktemp("shards"), num_heldout=10)
    dm = PairDataModule(shards=str(root), batch_size=4, num_workers=0)
    dm.setup("validate")
    return dm


def module_for(dm, denoiser, **kwargs):
    module = SCVCModule(denoiser=denoiser, codec=SpaceToDepthCodec(2), **kwargs)
    module.set_normalization(dm.normalization_stats())
    return module


@pytest.mark.parametrize("a", [1.0, 0.5, 0.2])
def test_guard_ratio_equals_the_known_shrinkage(heldout, a):
    guard = CovariantGuard(sigmas=[0.1, 1.0, 5.0])
    values = guard.evaluate(module_for(heldout, Scaled(a)), heldout.val_dataloader())
    assert values["guard/covariant_ratio"] == pytest.approx(a, rel=1e-6)
    for s in ("0.1", "1", "5"):
        assert values[f"guard/covariant_ratio/sigma_{s}"] == pytest.approx(a, rel=1e-6)
    # invariant frames carry identical inputs under shared noise, so the views agree exactly there
    for frame in ("action", "future_proprio", "value"):
        assert values[f"guard/invariant_disagreement/{frame}"] == 0.0


def test_floor_is_frozen_once_and_evaluation_is_deterministic(heldout):
    guard = CovariantGuard(sigmas=[0.5, 2.0], floor_quantile=0.3)
    module = module_for(heldout, Scaled(0.7), lambda_cv=2.0)
    first = guard.evaluate(module, heldout.val_dataloader())
    floor = guard.floor
    assert floor is not None and floor > 0
    second = guard.evaluate(module, heldout.val_dataloader())
    assert guard.floor == floor and first == second
    restored = CovariantGuard(sigmas=[0.5, 2.0])
    restored.load_state_dict(guard.state_dict())
    assert restored.floor == floor
    assert CovariantGuard.reference_level(module) == pytest.approx(1 / 9)


def fit_and_read_metrics(dm, module, tmp_path, sigmas):
    import csv

    import lightning as L
    from lightning.pytorch.loggers import CSVLogger

    trainer = L.Trainer(max_steps=2, val_check_interval=1, limit_val_batches=1, logger=CSVLogger(tmp_path, "run"),
                        callbacks=[CovariantGuard(sigmas=sigmas)], enable_checkpointing=False,
                        enable_progress_bar=False, num_sanity_val_steps=0)
    trainer.fit(module, PairDataModule(shards=dm.shards, batch_size=4, num_workers=0))
    with open(tmp_path / "run" / "version_0" / "metrics.csv") as f:
        return [r for r in csv.DictReader(f) if r.get("guard/covariant_ratio")]


def test_guard_logged_during_fit_is_the_closed_form(heldout, tmp_path):
    # D = a x_sigma whatever the optimizer does (its only parameter enters multiplied by 0): the ratio is a exactly
    rows = fit_and_read_metrics(heldout, module_for(heldout, Scaled(0.3), lambda_cv=2.0), tmp_path, [0.5, 2.0])
    assert len(rows) == 2  # one per validation, val_check_interval=1 over max_steps=2
    for row in rows:
        assert float(row["guard/covariant_ratio"]) == pytest.approx(0.3, rel=1e-6)
        assert float(row["guard/covariant_ratio/sigma_0.5"]) == pytest.approx(0.3, rel=1e-6)
        assert float(row["guard/covariant_ratio/sigma_2"]) == pytest.approx(0.3, rel=1e-6)
        assert float(row["guard/reference"]) == pytest.approx(1 / 9)  # 1 / (1 + 4 * 2)


def test_guard_logged_during_fit_is_the_guard_of_the_trained_weights(heldout, tmp_path):
    from scvc_lightning.denoisers import ReferenceDenoiser

    denoiser = ReferenceDenoiser(frame_channels=12, frame_height=8, frame_width=8, patch_size=4, dim=16, depth=1,
                                 num_heads=2)
    module = SCVCModule(denoiser=denoiser, codec=SpaceToDepthCodec(2))
    rows = fit_and_read_metrics(heldout, module, tmp_path, [0.5, 2.0])
    assert len(rows) == 2
    # the last validation ran after the last optimizer step: a fresh guard on the final weights (same seed, so the
    # same noise; the floor depends on the data only) must reproduce what was logged
    fresh = CovariantGuard(sigmas=[0.5, 2.0]).evaluate(module, heldout.val_dataloader())
    assert float(rows[-1]["guard/covariant_ratio"]) == pytest.approx(fresh["guard/covariant_ratio"], rel=1e-5)
    assert float(rows[-1]["guard/covariant_ratio/sigma_0.5"]) == pytest.approx(
        fresh["guard/covariant_ratio/sigma_0.5"], rel=1e-5)
    assert float(rows[-1]["guard/reference"]) == pytest.approx(1 / 9)  # SCVCModule default lambda_cv = 2
    # a random-init denoiser is not D = x: the ratio differs from 1, and the two checkpoints differ
    assert fresh["guard/covariant_ratio"] != pytest.approx(1.0, abs=1e-3)
    assert rows[0]["guard/covariant_ratio"] != rows[1]["guard/covariant_ratio"]


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="every_n_validations"):
        CovariantGuard(every_n_validations=0)
    with pytest.raises(ValueError, match="max_batches"):
        CovariantGuard(max_batches=0)


def test_the_default_grid_follows_the_training_schedule_and_the_run_says_so(heldout, tmp_path):
    """No sigmas given: 8 levels at evenly spaced quantiles of the module's schedule over the sampler's range, kept in
    the callback state and written to guard_grid.json, which the dashboard names."""
    import json

    import lightning as L
    from lightning.pytorch.loggers import CSVLogger

    from scvc_lightning.edm import HybridSchedule
    from scvc_lightning.report.guard_dashboard import read_guard_run

    module = module_for(heldout, Scaled(0.4), lambda_cv=2.0)
    schedule = module.noise_schedule
    assert isinstance(schedule, HybridSchedule)
    expected = tuple(float(f"{schedule.quantile(q, num_frames=7):.3g}")
                     for q in [0.05 + (0.999 - 0.05) * i / 7 for i in range(8)])
    low, high = module.sample_sigma_min, module.sample_sigma_max
    assert expected[0] == pytest.approx(low, rel=1e-2) and expected[-1] == pytest.approx(high, rel=1e-2)
    guard = CovariantGuard()
    trainer = L.Trainer(max_steps=1, val_check_interval=1, limit_val_batches=1, logger=CSVLogger(tmp_path, "run"),
                        callbacks=[guard], enable_checkpointing=False, enable_progress_bar=False,
                        num_sanity_val_steps=0)
    trainer.fit(module, PairDataModule(shards=heldout.shards, batch_size=4, num_workers=0))
    assert guard.sigmas == expected and guard.state_dict()["sigmas"] == list(expected)
    log_dir = tmp_path / "run" / "version_0"
    record = json.loads((log_dir / "guard_grid.json").read_text())
    assert record["sigmas"] == list(expected) and "training schedule" in record["source"]
    run = read_guard_run(log_dir)
    assert sorted(float(s) for s in run.per_sigma) == sorted(expected)
    assert run.grid.startswith(f"sigma grid {expected[0]:g} ... {expected[-1]:g} (8 levels)")
    restored = CovariantGuard()
    restored.load_state_dict(guard.state_dict())
    assert restored.sigmas == expected
