"""The fit profile of `scvc bench`: its arithmetic against a hand-made record, and a real `scvc fit` timed."""

from __future__ import annotations

from pathlib import Path

import pytest

from scvc_lightning.benchmarks import fit_profile

REPO = Path(__file__).resolve().parents[2]


def _record(gaps: list[float], validation_at: int, validation_s: float) -> dict:
    starts, t = [0.0], 0.0
    for i, gap in enumerate(gaps):
        t += gap + (validation_s if i == validation_at else 0.0)
        starts.append(t)
    n = len(starts)
    return {"step_starts": starts, "warmup": 1, "validations": [validation_s], "val_check_interval": 50,
            "durations": {"run_training_batch": [0.5] + [0.06] * (n - 1),
                          "[Strategy]SingleDeviceStrategy.training_step": [0.2] + [0.025] * (n - 1),
                          "[Strategy]SingleDeviceStrategy.backward": [0.2] + [0.02] * (n - 1),
                          "[LightningModule]SCVCModule.optimizer_step": [0.45] + [0.055] * (n - 1),
                          "[_TrainingEpochLoop].train_dataloader_next": [0.3] + [0.01] * (n - 1),
                          "[Callback]WarmupEMA.on_train_batch_end": [0.0] + [0.004] * (n - 1),
                          "[Callback]ModelCheckpoint{'monitor': None}.on_train_batch_end": [0.0] * n,
                          "[Callback]CovariantGuard.on_validation_epoch_end": [2.0]}}


def test_summary_of_a_known_record() -> None:
    """Steps of 0.1 s (0.06 compute, 0.01 data, 0.004 EMA), a 5 s validation after step 3 every 50 steps."""
    gaps = [1.0] + [0.1] * 8  # the first step is the warm-up
    profile = fit_profile.summarise(_record(gaps, validation_at=3, validation_s=5.0))
    assert profile.steps == 8 - 1  # the gap holding the validation is timed as the validation
    assert profile.step_s == pytest.approx(0.1) and profile.compute_s == pytest.approx(0.06)
    assert profile.data_s == pytest.approx(0.01) and profile.loop_logging_s == pytest.approx(0.026)
    assert profile.amortised_step_s == pytest.approx(0.1 + 5.0 / 50)
    shares = profile.shares()
    assert shares["validation (incl. guard)"] == pytest.approx(0.5) and shares["guard"] == pytest.approx(0.2)
    assert shares["compute"] == pytest.approx(0.3)
    # compute splits into the forward, the backward and the optimizer (the optimizer_step around the two)
    assert (profile.forward_s, profile.backward_s, profile.optimizer_s) == pytest.approx((0.025, 0.02, 0.01))
    parts = ("forward", "backward", "optimizer", "guard")  # inside compute, or inside validation
    assert sum(v for k, v in shares.items() if k not in parts) == pytest.approx(1.0)


def test_too_short_a_profile_is_refused() -> None:
    with pytest.raises(ValueError, match="profile at least 4"):
        fit_profile.summarise(_record([0.1, 0.1], validation_at=-1, validation_s=1.0))


@pytest.mark.slow
def test_a_real_fit_is_profiled(tmp_path, monkeypatch) -> None:
    """configs/method.yaml on the shipped shards: the phases fit inside the step, validation ran twice and the
    guard is part of it, amortised at the config's val_check_interval (100)."""
    monkeypatch.chdir(REPO)
    profile = fit_profile.profile_fit(["configs/method.yaml"], "shards", steps=8, warmup=2, work_dir=tmp_path)
    assert profile.val_every == 100 and profile.steps >= 4
    assert 0 < profile.compute_s < profile.step_s and 0 < profile.data_s < profile.step_s
    assert 0 < profile.guard_s < profile.validation_s
    # the phases are timed inside the same steps as the wall clock, so they fit inside it with the loop's own
    # time left over (a phase taken from other steps than the wall clock could exceed it)
    inside = profile.compute_s + profile.data_s + profile.ema_s + profile.checkpoint_s
    assert 0 < profile.loop_logging_s < 0.5 * profile.step_s and inside < profile.step_s
    split = profile.forward_s + profile.backward_s + profile.optimizer_s
    assert 0 < profile.forward_s and 0 < profile.backward_s and 0 < profile.optimizer_s
    assert 0.8 * profile.compute_s < split <= 1.01 * profile.compute_s  # the split accounts for compute
    rows = {name: (fwd, bwd) for name, fwd, bwd in profile.modules.rows()}
    assert {"network.blocks.0", "network.blocks.3", "network.patch_in", "network.patch_out"} <= set(rows)
    assert all(f > 0 for f, _ in rows.values()) and rows["network.blocks.0"][1] > 0  # backward hooks fired
    assert sum(f for f, _ in rows.values()) == pytest.approx(profile.modules.forward["denoiser"], rel=1e-6)
    assert profile.modules.forward["denoiser"] < profile.forward_s  # the objective and assembly are outside it
    assert not list(tmp_path.iterdir())  # the profile's run directory is removed
