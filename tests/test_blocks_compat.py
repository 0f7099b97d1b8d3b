"""Blocks beyond frames change nothing for frame layouts: the shipped checkpoints load with the block spec they were
written with (the same dict, key for key), and every shipped fit and experiment config still parses."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml

from scvc_lightning.blocks import BlockSpec

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
FIT_KEYS = {"model", "trainer", "data", "seed_everything"}


def fit_configs() -> list[Path]:
    """Every shipped config LightningCLI reads (top-level keys of a fit config only), method.yaml included."""
    out = []
    for path in sorted(CONFIGS.rglob("*.yaml")):
        keys = set(yaml.safe_load(path.read_text()) or {})
        if keys and keys <= FIT_KEYS:
            out.append(path)
    return out


@pytest.mark.parametrize("name", ["lift_reference.ckpt", "libero_reference.ckpt"])
def test_shipped_checkpoints_load_with_their_block_spec_unchanged(name):
    from scvc_lightning.module import SCVCModule

    path = REPO / "checkpoints" / name
    stored = torch.load(path, map_location="cpu", weights_only=True)["scvc"]["block_spec"]
    assert "blocks" not in stored
    spec = BlockSpec.from_dict(stored)
    assert spec.to_dict() == stored and spec.blocks == ()
    module = SCVCModule.load_for_inference(str(path))
    assert module.block_spec == spec and module.block_layout() is None
    assert module.latent_shape(2) == (2, spec.num_frames, *module.frame_shape)


def test_every_fit_config_still_parses(monkeypatch, tmp_path):
    """Each fit config over method.yaml parses as `scvc fit` parses it (the package's CLI class, omegaconf+ mode,
    relative interpolation), without building the model: pretrained configs need weights."""
    from scvc_lightning.data.datamodule import PairDataModule
    from scvc_lightning.lightning_cli import SCVCLightningCLI, relative_interpolation
    from scvc_lightning.module import SCVCModule

    class ParseOnly(SCVCLightningCLI):
        def instantiate_classes(self) -> None:  # pretrained configs need weights; the parse is what is checked
            pass

    for variable in ("COSMOS_PREDICT2", "COSMOS3_NANO"):
        monkeypatch.setenv(variable, str(tmp_path / "weights"))
    method = CONFIGS / "method.yaml"
    configs = fit_configs()
    assert {CONFIGS / "cosmos3" / "tiny.yaml", CONFIGS / "cosmos3" / "nano.yaml", method} <= set(configs)
    for path in configs:
        args = ["--config", str(method)] + ([] if path == method else ["--config", str(path)])
        with relative_interpolation():
            cli = ParseOnly(SCVCModule, PairDataModule, run=False, parser_kwargs={"parser_mode": "omegaconf+"},
                            args=args)
        spec = BlockSpec.coerce(cli.config.model.block_spec)
        expected = "cosmos3_policy" if path.parent.name == "cosmos3" else None
        if expected is not None:
            assert spec == BlockSpec.preset(expected), path
        else:
            assert spec.blocks == (), path


def test_every_experiment_config_still_plans():
    from scvc_lightning.experiment import load_experiment, plan

    for path in sorted((CONFIGS / "experiment").glob("*.yaml")):
        assert plan(load_experiment(path)), path
