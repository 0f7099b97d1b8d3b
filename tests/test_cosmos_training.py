"""The Cosmos backbone end to end on CPU: tiny random Cosmos-Predict2 transformer and Wan VAE through diffusers,
real Lightning training (LightningCLI, the shipped configs composed), real shards with stored latents, the
checkpoint as a policy, the guard and the ghosting report, the 2B config's loading path, bf16 and FSDP overlays."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from scvc_testing import make_batch, make_stats, write_synthetic_shards

from scvc_lightning.cli import lightning_cli
from scvc_lightning.data import schema
from scvc_lightning.data.datamodule import PairDataModule
from scvc_lightning.data.latent_shards import add_latents, codec_fingerprint, stored_latents
from scvc_lightning.data.shards import load_index, verify_shards
from scvc_lightning.wan import WanVAECodec

pytestmark = pytest.mark.usefixtures("cosmos_extra")

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
METHOD, TINY, TINY_WAN = CONFIGS / "method.yaml", CONFIGS / "cosmos" / "tiny.yaml", CONFIGS / "cosmos" / "tiny_wan.yaml"


def overlay(path: Path, shards: Path, root: Path, **model) -> Path:
    """Trainer and data settings of a seconds-long CPU run (no loggers), plus ``model`` keys."""
    cfg = {"trainer": {"accelerator": "cpu", "max_steps": 2, "default_root_dir": str(root), "logger": False,
                       "enable_progress_bar": False, "enable_model_summary": False, "num_sanity_val_steps": 0,
                       "val_check_interval": 2, "limit_val_batches": 1, "log_every_n_steps": 1,
                       "callbacks": [
                           {"class_path": "lightning.pytorch.callbacks.EMAWeightAveraging",
                            "init_args": {"decay": 0.9}},
                           {"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                            "init_args": {"dirpath": str(root / "ckpt"), "save_last": True}},
                           {"class_path": "scvc_lightning.callbacks.CovariantGuard",
                            "init_args": {"sigmas": [0.5, 2.0]}}]},
           "model": model,
           "data": {"shards": str(shards), "batch_size": 4, "num_workers": 0, "shuffle_buffer": 0}}
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.fixture(scope="module")
def latent_shards(tmp_path_factory) -> Path:
    """32 x 32 synthetic pair shards whose latents the tiny Wan VAE (configs/cosmos/tiny_wan.yaml) stored."""
    root = write_synthetic_shards(tmp_path_factory.mktemp("cosmos") / "shards", image_size=32, num_train_shards=2,
                                  per_shard=8, num_heldout=8)
    summary = add_latents(root, WanVAECodec(seed=0), init={"seed": 0})
    assert summary["num_encoded_shards"] == 3 and summary["frame_shape"] == [16, 4, 4]
    return root


@pytest.fixture(scope="module")
def wan_runs(latent_shards, tmp_path_factory) -> dict:
    """Two 2-step `scvc fit` runs (selective, wrong-coordinate) of tiny.yaml + tiny_wan.yaml on the latent shards."""
    base = tmp_path_factory.mktemp("cosmos_runs")
    runs = {}
    for arm, frames in (("selective", "invariant"), ("wrong", "invariant_and_covariant")):
        cfg = overlay(base / f"{arm}.yaml", latent_shards, base / arm, frames=frames)
        cli = lightning_cli(["--config", str(METHOD), "--config", str(TINY), "--config", str(TINY_WAN),
                             "--config", str(cfg)], run=False)
        cli.trainer.fit(cli.model, datamodule=cli.datamodule)
        guard = next(c for c in cli.trainer.callbacks if type(c).__name__ == "CovariantGuard")
        runs[arm] = {"ckpt": base / arm / "ckpt" / "last.ckpt", "guard": dict(guard.last), "module": cli.model}
    return runs


def test_stored_latents_are_the_codecs_and_the_index_records_it(latent_shards):
    codec = WanVAECodec(seed=0)
    record = stored_latents(latent_shards)
    assert record["codec"] == "scvc_lightning.wan.WanVAECodec" and record["init"] == {"seed": 0}
    assert record["fingerprint"] == codec_fingerprint(codec) and record["frame_shape"] == [16, 4, 4]
    assert all(e["latents"] == record for e in load_index(latent_shards).entries())
    assert verify_shards(latent_shards, level="full").ok  # rewritten shards: checksums and index agree
    assert add_latents(latent_shards, codec)["num_skipped_shards"] == 3  # resumable: nothing re-encoded
    dm = PairDataModule(shards=str(latent_shards), batch_size=8, num_workers=0, shuffle_buffer=0)
    assert dm.stored_latents() == record
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    stored = batch[schema.LATENT_KEYS[schema.IMAGE_CURRENT]]
    assert stored.shape == (8, 2, 16, 4, 4) and stored.dtype == torch.float32
    for view in (0, 1):  # a rollout row's perturbed slot holds its nominal view, latents like images
        torch.testing.assert_close(stored[:, view], codec.encode(batch[schema.IMAGE_CURRENT][:, view]),
                                   rtol=1e-5, atol=1e-5)


def test_the_module_takes_stored_latents_only_from_its_own_codec(latent_shards):
    from scvc_lightning.denoisers import CosmosPredict2Denoiser
    from scvc_lightning.module import SCVCModule

    def module(seed: int, **kwargs) -> SCVCModule:
        return SCVCModule(denoiser=CosmosPredict2Denoiser(frame_channels=16, missing_text="zeros"),
                          codec=WanVAECodec(seed=seed), **kwargs)

    dm = PairDataModule(shards=str(latent_shards), num_workers=0)
    own = module(0)
    own._check_stored_latents(dm.stored_latents())
    with pytest.raises(ValueError, match=r"the shards store latents made by scvc_lightning.wan.WanVAECodec .*"
                                         r"use_stored_latents: false"):
        module(1)._check_stored_latents(dm.stored_latents())
    module(1, use_stored_latents=False)  # and a module that encodes ignores them
    # a stored latent is what the codec would have produced
    own.set_normalization(make_stats())
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    rows = torch.arange(4)
    fast = own.assembler(batch).assemble(batch, torch.zeros(4, dtype=torch.long), rows)
    own.use_stored_latents = False
    slow = own.assembler(batch).assemble(batch, torch.zeros(4, dtype=torch.long), rows)
    torch.testing.assert_close(fast, slow, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_tiny_cosmos_trains_on_the_shipped_shards_in_one_batched_forward(tmp_path):
    """The CI config (method.yaml + cosmos/tiny.yaml) on the shipped shards: the loss of a fixed held-out batch
    under fixed noise falls, and every step calls the transformer once with both branches (B + P rows)."""
    cfg = overlay(tmp_path / "fit.yaml", REPO / "shards", tmp_path, optimizer={
        "class_path": "torch.optim.AdamW", "init_args": {"lr": 0.003}})
    data = yaml.safe_load(cfg.read_text())
    data["trainer"].update(max_steps=16, limit_val_batches=0, callbacks=[])
    data["data"]["batch_size"] = 4
    cfg.write_text(yaml.safe_dump(data))
    cli = lightning_cli(["--config", str(METHOD), "--config", str(TINY), "--config", str(cfg)], run=False)
    model, dm = cli.model, cli.datamodule
    dm.setup("validate")
    fixed = next(iter(dm.val_dataloader()))
    model.set_normalization(dm.normalization_stats())

    def fixed_loss() -> float:
        with torch.no_grad():
            out = model.pair_forward(fixed, generator=torch.Generator().manual_seed(0))
        return float(out["terms"].loss.mean())

    before = fixed_loss()
    rows = []
    model.denoiser.transformer.register_forward_hook(lambda m, a, kw, out: rows.append(kw["hidden_states"].shape[0]),
                                                     with_kwargs=True)
    cli.trainer.fit(model, datamodule=dm)
    assert cli.trainer.global_step == 16 and len(rows) == 16  # one transformer call per step
    assert all(4 < r <= 8 for r in rows)  # B = 4 rows plus one perturbed row per pair in the same call
    after = fixed_loss()
    print(f"fixed-batch loss {before:.4f} -> {after:.4f}")
    assert after < 0.9 * before, (before, after)


@pytest.mark.slow
def test_checkpoint_loads_as_a_policy_with_weights_only_and_plans(wan_runs):
    from scvc_lightning.evaluation.policy import Observation, SCVCPolicy

    policy = SCVCPolicy.from_checkpoint(wan_runs["selective"]["ckpt"], weights="ema")
    assert type(policy.module.codec).__name__ == "WanVAECodec" and policy.image_size == (32, 32)
    assert type(policy.module.denoiser).__name__ == "CosmosPredict2Denoiser"
    policy.reset(seed=0)
    rng = np.random.default_rng(0)
    obs = Observation(scene=rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
                      proprio=rng.normal(size=8).astype(np.float32), language="lift the red cube")
    plan = policy.plan(obs)
    assert plan.actions.shape == (16, 7) and np.isfinite(plan.actions).all()
    assert plan.future_scene.shape == (32, 32, 3) and plan.future_scene.dtype == np.uint8
    policy.reset(seed=0)
    np.testing.assert_array_equal(policy.plan(obs).actions, plan.actions)  # seeded sampler


@pytest.mark.slow
def test_guard_and_ghosting_report_with_the_vae_codec(wan_runs, latent_shards, tmp_path):
    from PIL import Image

    from scvc_lightning.commands.report import main as report_main

    for arm in ("selective", "wrong"):
        guard = wan_runs[arm]["guard"]
        assert np.isfinite(guard["guard/covariant_ratio"]) and guard["guard/covariant_ratio"] > 0
    out = tmp_path / "ghosting.png"
    assert report_main(["ghosting", "--ckpt", str(wan_runs["selective"]["ckpt"]), "--ckpt",
                        str(wan_runs["wrong"]["ckpt"]), "--pairs", str(latent_shards), "--out", str(out),
                        "--num-pairs", "2", "--scale", "2"]) == 0
    with Image.open(out) as image:
        assert image.size == (6 * 64 + 4 * 4 + 16, 54 + 2 * 64 + 4)


@pytest.mark.slow
def test_the_2b_config_loads_weights_saved_with_save_pretrained(tmp_path, monkeypatch):
    """configs/cosmos/predict2_2b.yaml with COSMOS_PREDICT2 pointing at a diffusers layout (transformer/, vae/) of
    a tiny model saved with save_pretrained: the weights arrive, text embeddings are required."""
    from scvc_lightning.denoisers import CosmosPredict2Denoiser

    source = CosmosPredict2Denoiser(seed=5)
    source.transformer.save_pretrained(tmp_path / "model" / "transformer")
    vae = WanVAECodec(seed=5)
    vae.vae.save_pretrained(tmp_path / "model" / "vae")
    monkeypatch.setenv("COSMOS_PREDICT2", str(tmp_path / "model"))
    cfg = tmp_path / "local.yaml"
    cfg.write_text(yaml.safe_dump({"trainer": {"accelerator": "cpu", "logger": False},
                                   "model": {"codec": {"init_args": {"local_files_only": True}},
                                             "denoiser": {"init_args": {"local_files_only": True}}}}))
    cli = lightning_cli(["--config", str(METHOD), "--config", str(CONFIGS / "cosmos" / "predict2_2b.yaml"),
                         "--config", str(cfg)], run=False)
    model = cli.model
    for name, value in source.transformer.state_dict().items():
        assert torch.equal(model.denoiser.transformer.state_dict()[name], value), name
    assert model.codec.fingerprint() == vae.fingerprint()
    assert model.denoiser.transformer.gradient_checkpointing and model.sampler == "euler"
    model.set_normalization(make_stats())
    batch = make_batch(batch_size=3, num_rollout=1, image_size=32)
    with pytest.raises(ValueError, match="needs precomputed text embeddings"):
        model.pair_forward(batch)
    batch["text_embeddings"] = torch.randn(3, 4, 16)
    assert torch.isfinite(model.pair_forward(batch)["terms"].loss).all()


@pytest.mark.slow
def test_bf16_and_fsdp_overlays_apply_unchanged(tmp_path):
    from lightning.pytorch.cli import LightningCLI
    from lightning.pytorch.strategies import FSDPStrategy

    from scvc_lightning.module import SCVCModule

    cfg = overlay(tmp_path / "fit.yaml", REPO / "shards", tmp_path)
    data = yaml.safe_load(cfg.read_text())
    data["trainer"].update(max_steps=1, limit_val_batches=0, callbacks=[])
    cfg.write_text(yaml.safe_dump(data))
    cli = lightning_cli(["--config", str(METHOD), "--config", str(TINY), "--config", str(CONFIGS / "scale" / "bf16.yaml"),
                         "--config", str(cfg)], run=False)
    seen = {}
    cli.model.denoiser.transformer.proj_out.register_forward_hook(lambda m, a, out: seen.update(dtype=out.dtype))
    cli.trainer.fit(cli.model, datamodule=cli.datamodule)
    assert cli.trainer.global_step == 1 and seen["dtype"] == torch.bfloat16
    assert all(torch.isfinite(p).all() for p in cli.model.parameters())

    class ParseOnly(LightningCLI):
        def instantiate_classes(self) -> None:  # FSDP builds no Trainer without CUDA; the config is what is checked
            self.config_init = self.parser.instantiate(self.config)

    parsed = ParseOnly(SCVCModule, PairDataModule, run=False, parser_kwargs={"parser_mode": "omegaconf"},
                       args=["--config", str(METHOD), "--config", str(TINY),
                             "--config", str(CONFIGS / "scale" / "fsdp.yaml")]).config_init
    assert isinstance(parsed.trainer.strategy, FSDPStrategy)
    assert type(parsed.model.denoiser).__name__ == "CosmosPredict2Denoiser"
