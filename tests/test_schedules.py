"""The arms' learning-rate schedule: a linear warm-up from zero, then constant or cosine (closed forms)."""

from __future__ import annotations

import math

import pytest
import torch

from scvc_lightning.schedules import WarmupSchedule, warmup_factor


def _lrs(scheduler, optimizer, steps):
    out = []
    for _ in range(steps):
        out.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    return out


def test_warmup_then_constant_is_the_closed_form():
    optimizer = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=5e-5)
    lrs = _lrs(WarmupSchedule(optimizer, warmup_steps=4), optimizer, 8)
    assert lrs == pytest.approx([0.0, 1.25e-5, 2.5e-5, 3.75e-5, 5e-5, 5e-5, 5e-5, 5e-5])


def test_warmup_then_cosine_reaches_the_floor_at_total_steps():
    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    lrs = _lrs(WarmupSchedule(optimizer, warmup_steps=2, decay="cosine", total_steps=6, min_factor=0.1), optimizer, 8)
    expected = [0.0, 0.5] + [0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * (t - 2) / 4)) for t in range(2, 8)]
    expected[-2:] = [0.1, 0.1]  # past total_steps: the floor
    assert lrs == pytest.approx(expected)
    assert warmup_factor(0, 0) == 1.0  # no warm-up: the base rate from the first step


def test_bad_settings_are_named():
    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    with pytest.raises(ValueError, match="needs total_steps > warmup_steps"):
        WarmupSchedule(optimizer, warmup_steps=10, decay="cosine")
    with pytest.raises(ValueError, match="decay must be"):
        WarmupSchedule(optimizer, decay="linear")


def test_the_authors_recipe_overlay_configures_it_through_lightningcli(tmp_path):
    from pathlib import Path

    from scvc_lightning.cli import lightning_cli

    repo = Path(__file__).resolve().parents[1]
    cli = lightning_cli(["--config", str(repo / "configs" / "method.yaml"), "--config",
                         str(repo / "configs" / "recipes" / "authors.yaml"), "--data.shards", str(repo / "shards")],
                        run=False)
    config = cli.model.configure_optimizers()
    optimizer, scheduler = config["optimizer"], config["lr_scheduler"]["scheduler"]
    assert isinstance(optimizer, torch.optim.AdamW) and isinstance(scheduler, WarmupSchedule)
    group = optimizer.param_groups[0]
    assert group["weight_decay"] == 0.1 and group["betas"] == (0.9, 0.99) and scheduler.warmup_steps == 1000
    assert config["lr_scheduler"]["interval"] == "step"
    assert cli.model.objective.lambda_cv == 0.1 and cli.model.objective.ramp_fraction == 0.1
    assert cli.datamodule.rollout_fraction == 0.5 and cli.model.augmentation is not None
