"""Distributed and mixed-precision training through Lightning: DDP on 2 CPU processes, the FSDP and bf16 configs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from lightning.pytorch.cli import LightningCLI

from scale_fixtures import DENOISER_ARGS
from scvc_lightning.cli import lightning_cli
from scvc_lightning.data.datamodule import PairDataModule
from scvc_lightning.data.shards import load_index
from scvc_lightning.module import SCVCModule

REPO = Path(__file__).resolve().parents[2]
METHOD = REPO / "configs" / "method.yaml"


def small_config(path: Path, shard_dir: Path, **trainer) -> Path:
    """An additive config: the small denoiser for 16 x 16 shards, no loggers/checkpoints, given trainer keys."""
    cfg = {
        "trainer": {"default_root_dir": str(path.parent),  # where LightningCLI saves its config.yaml
                    "logger": False, "enable_checkpointing": False, "enable_progress_bar": False,
                    "enable_model_summary": False, "limit_val_batches": 0, "num_sanity_val_steps": 0,
                    "callbacks": [], **trainer},
        "model": {"codec": {"class_path": "scvc_lightning.latents.SpaceToDepthCodec", "init_args": {"factor": 2}},
                  "denoiser": {"class_path": "scvc_lightning.denoisers.ReferenceDenoiser",
                               "init_args": DENOISER_ARGS}},
        "data": {"shards": str(shard_dir), "batch_size": 4, "num_workers": 0},
    }
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.mark.slow
def test_ddp_two_cpu_processes_uneven_shards(shard_dir: Path, tmp_path: Path) -> None:
    """`scvc fit` with strategy=ddp on 2 gloo processes and 3 shards (10, 8, 6 samples): no hang, disjoint shards
    per rank, equal batch counts across an epoch boundary, identical parameters afterwards."""
    out = tmp_path / "ranks"
    cfg = small_config(tmp_path / "ddp.yaml", shard_dir, accelerator="cpu", devices=2, strategy="ddp", max_steps=4,
                       callbacks=[{"class_path": "scale_callbacks.RankRecorder", "init_args": {"out_dir": str(out)}}])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1", "MASTER_PORT": str(29500 + os.getpid() % 2000)}
    proc = subprocess.run([sys.executable, "-m", "scvc_lightning.cli", "fit", "--config", str(METHOD),
                           "--config", str(cfg)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    records = [json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [r["world_size"] for r in records] == [2, 2] and [r["global_step"] for r in records] == [4, 4]
    # 24 samples // 2 ranks // batch 4 = 3 batches per rank and epoch; 4 steps cross into the second epoch.
    assert [len(r["batches"]) for r in records] == [4, 4]
    assert records[0]["param_sha256"] == records[1]["param_sha256"]
    shard_of = {k: e["name"] for e in load_index(shard_dir).entries("train") for k in e["keys"]}
    epoch0 = [{shard_of[k] for b in r["batches"][:3] for k in b} for r in records]
    assert not epoch0[0] & epoch0[1], f"ranks shared shards in epoch 0: {epoch0}"
    assert epoch0[0] | epoch0[1] == set(shard_of.values())  # every shard read by exactly one rank
    keys0 = [{k for b in r["batches"][:3] for k in b} for r in records]
    assert not keys0[0] & keys0[1]


class _ParseOnly(LightningCLI):
    """LightningCLI that instantiates the config's classes (strategy, model, data) but not the Trainer: FSDP
    refuses to build a Trainer without CUDA, and this test checks the config, not the hardware."""

    def instantiate_classes(self) -> None:
        self.config_init = self.parser.instantiate(self.config)


def test_fsdp_config_builds_the_documented_strategy() -> None:
    from lightning.pytorch.strategies import FSDPStrategy
    from torch.distributed.fsdp import ShardingStrategy
    from torch.distributed.fsdp.wrap import ModuleWrapPolicy

    cli = _ParseOnly(SCVCModule, PairDataModule, run=False, parser_kwargs={"parser_mode": "omegaconf"},
                     seed_everything_default=0,
                     args=["--config", str(METHOD), "--config", str(REPO / "configs" / "scale" / "fsdp.yaml")])
    trainer = cli.config_init.trainer
    assert trainer.precision == "bf16-mixed" and trainer.accelerator == "gpu"
    strategy = trainer.strategy
    assert isinstance(strategy, FSDPStrategy)
    assert strategy.sharding_strategy == ShardingStrategy.FULL_SHARD and strategy._state_dict_type == "full"
    for policy in (strategy.kwargs["auto_wrap_policy"], strategy._activation_checkpointing_kwargs["auto_wrap_policy"]):
        assert isinstance(policy, ModuleWrapPolicy)
        assert policy._module_classes == {torch.nn.TransformerEncoderLayer}
    # the wrapped class is really the reference denoiser's block
    assert any(isinstance(m, torch.nn.TransformerEncoderLayer) for m in cli.config_init.model.denoiser.modules())


@pytest.mark.slow
def test_bf16_config_runs_a_step_on_cpu(shard_dir: Path, tmp_path: Path) -> None:
    from lightning.pytorch.plugins.precision import MixedPrecision

    cfg = small_config(tmp_path / "small.yaml", shard_dir, accelerator="cpu", max_steps=1)
    cli = lightning_cli(["--config", str(METHOD), "--config", str(REPO / "configs" / "scale" / "bf16.yaml"),
                         "--config", str(cfg)], run=False)
    plugin = cli.trainer.precision_plugin
    assert isinstance(plugin, MixedPrecision) and plugin.precision == "bf16-mixed" and plugin.device == "cpu"
    seen = {}

    def record(module, args, output):
        seen["dtype"] = output.dtype

    cli.model.denoiser.network.patch_in.register_forward_hook(record)  # a Linear: bf16 under autocast
    cli.trainer.fit(cli.model, datamodule=cli.datamodule)
    assert cli.trainer.global_step == 1
    assert seen["dtype"] == torch.bfloat16  # autocast really ran the transformer in bf16
    assert all(p.dtype == torch.float32 for p in cli.model.parameters())  # master weights stay float32
    assert all(torch.isfinite(p).all() for p in cli.model.parameters())
