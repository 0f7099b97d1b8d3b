"""Every shipped Cosmos Policy config parses: the 2B fit configs through LightningCLI's --print_config (they cannot
run here: no GPU, no weights), the render and eval configs through their loaders. A tiny variant with the same keys
runs end to end in tests/sim/liberoplus/test_cosmos_rehearsal.py."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from scvc_lightning.cli import main

REPO = Path(__file__).resolve().parents[1]
COSMOS = REPO / "configs" / "cosmos"
FIT = [("policy_libero_reference.yaml",), ("policy_libero_arm.yaml",), ("policy_libero_arm.yaml", "../arms/control.yaml")]


@pytest.mark.parametrize("overlays", FIT, ids=lambda o: "+".join(Path(x).stem for x in o))
def test_the_recipe_parses_with_each_overlay(overlays, monkeypatch, capsys):
    monkeypatch.setenv("COSMOS_PREDICT2", "/models/Cosmos-Predict2-2B-Video2World")
    args = ["fit", "--config", str(REPO / "configs" / "method.yaml"), "--config", str(COSMOS / "policy_libero.yaml")]
    for overlay in overlays:
        args += ["--config", str((COSMOS / overlay).resolve())]
    with pytest.raises(SystemExit) as done:
        main([*args, "--print_config"])
    assert done.value.code in (0, None)
    config = yaml.safe_load(capsys.readouterr().out)
    trainer, model, data = config["trainer"], config["model"], config["data"]
    assert (trainer["precision"], trainer["max_steps"]) == ("bf16-mixed", 10000)
    assert trainer["devices"] * data["batch_size"] * trainer["accumulate_grad_batches"] == 720
    assert trainer["strategy"]["init_args"]["auto_wrap_policy"] == [
        "diffusers.models.transformers.transformer_cosmos.CosmosTransformerBlock"]
    assert model["optimizer"]["init_args"]["lr"] == 5e-5
    assert model["scheduler"]["init_args"]["warmup_steps"] == 1000
    assert any(c["class_path"].endswith("WarmupEMA") for c in trainer["callbacks"])
    denoiser = model["denoiser"]["init_args"]
    assert (denoiser["pretrained"], denoiser["fps"], denoiser["gradient_checkpointing"]) == (
        "models/cosmos_policy_libero", None, True)
    assert model["codec"]["init_args"]["pretrained"] == "/models/Cosmos-Predict2-2B-Video2World"
    assert (data["text_cache"], data["normalization"]) == (
        "text/libero_t5.safetensors", "Cosmos-Policy-LIBERO-Predict2-2B/libero_dataset_statistics.json")
    assert model["block_spec"] == "cosmos_scene_only"
    if overlays == ("policy_libero_reference.yaml",):
        assert model["single_view"] and model["lambda_cv"] == 0.0 and model["init_weights"] is None
    else:
        assert model["init_weights"] == "runs/cosmos_libero_reference/version_0/checkpoints/last.ckpt"
        assert model["lambda_cv"] == (0.0 if "../arms/control.yaml" in overlays else 2.0)


@pytest.mark.parametrize("name", ["eval_liberoplus.yaml", "eval_released.yaml"])
def test_the_eval_configs_carry_the_releases_conventions(name):
    from scvc_lightning.data.conventions import ImageConvention
    from scvc_lightning.evaluation.driver import load_eval_config

    config = load_eval_config(COSMOS / name)
    assert config.image_convention == ImageConvention.cosmos_policy(center_crop=name == "eval_released.yaml")
    assert (config.num_execute_steps, config.num_sample_steps, config.proprio_layout) == (16, 5, "cosmos_policy")
    assert config.text_cache == "text/libero_t5.safetensors"


def test_the_instruction_list_is_the_camera_tracks_forty_base_tasks():
    from scvc_lightning.sim.liberoplus.tasks import catalogue, instruction

    listed = (COSMOS / "libero_instructions.txt").read_text().splitlines()
    assert listed == sorted({instruction(t.base_task) for t in catalogue().base_tasks()}) and len(listed) == 40
