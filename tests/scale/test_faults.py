"""Faults through a real ``Trainer.fit``: NaN/inf data and an inf loss stop training naming step and samples;
checkpoints (with the loader's resume state) load with ``weights_only=True``. The shard faults themselves
(truncation, corrupted header/payload, missing key, pickle members) are tested in tests/data (docs/faults.md)."""

from __future__ import annotations

from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from torch import nn

from scale_fixtures import DENOISER_ARGS, small_module, write_shards
from scvc_lightning.data import schema
from scvc_lightning.data.datamodule import PairDataModule
from scvc_lightning.data.samples import encode_sample
from scvc_lightning.data.shards import ShardError, load_index, update_index, write_shard_atomic
from scvc_lightning.module import NonFiniteError, SCVCModule


def _sample_with_actions(key: str, actions: np.ndarray, split: str) -> dict[str, bytes]:
    rng = np.random.default_rng(7)
    img = lambda: rng.integers(0, 256, size=(16, 16, 3), dtype=np.uint8)  # noqa: E731
    meta = {"task": "task_0", "language": "do task 0", "episode": 99, "timestep": 0, "kind": schema.KIND_DEMO,
            "split": split, "camera_nominal": list(schema.NOMINAL_CAMERA), "camera_perturbed": [5.0, 0.0, 100.0, 0, 0]}
    return encode_sample(key, nominal_current=img(), nominal_future=img(), perturbed_current=img(),
                         perturbed_future=img(), proprio=rng.normal(size=8), proprio_future=rng.normal(size=8),
                         actions=actions, value=0.0, meta=meta)


def _bad_actions(value: float) -> np.ndarray:
    actions = np.zeros((4, 7))
    actions[2, 5] = value
    return actions


def _trainer(**kwargs) -> L.Trainer:
    defaults = dict(accelerator="cpu", max_steps=4, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                    enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0)
    return L.Trainer(**{**defaults, **kwargs})


def test_nan_action_in_a_training_shard_is_refused_naming_shard_and_sample(tmp_path: Path) -> None:
    root = tmp_path / "shards"
    write_shards(root, [8])
    update_index(root, write_shard_atomic(root / "train-0009.tar", [_sample_with_actions("bad00001", _bad_actions(
        np.nan), "train")], "train"))
    with pytest.raises(ShardError, match=r"(?s)train-0009\.tar: 'actions' in samples \['bad00001'\].*Fix: "):
        _trainer().fit(small_module(), datamodule=PairDataModule(str(root), batch_size=4, num_workers=0))


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_batch_stops_fit_naming_step_and_keys(tmp_path: Path, value: float) -> None:
    """Statistics fixed beforehand (e.g. a fine-tune that keeps the checkpoint's), so the batch check is what
    fires: training stops at the step whose batch carries the bad action, naming that sample."""
    clean, dirty = tmp_path / "clean", tmp_path / "dirty"
    write_shards(clean, [8])
    write_shards(dirty, [7])
    samples = [_sample_with_actions("bad00001", _bad_actions(value), "train")]
    # the bad sample in its own shard, read second: steps 0 and 1 (shard train-0000) are clean
    entry = write_shard_atomic(dirty / "train-0001.tar", samples, "train")
    entry["stats"] = load_index(clean).entries("train")[0]["stats"]  # keep the index's sums finite
    update_index(dirty, entry)
    module = small_module()
    module.set_normalization(PairDataModule(str(clean)).normalization_stats())
    steps = []

    class Steps(L.Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
            steps.append((trainer.global_step, list(batch[schema.KEY])))

    dm = PairDataModule(str(dirty), batch_size=4, num_workers=0, shuffle_buffer=0, samples_per_epoch=8)
    with pytest.raises(NonFiniteError) as info:
        _trainer(callbacks=[Steps()]).fit(module, datamodule=dm)
    step, keys = next((s, k) for s, k in steps if "bad00001" in k)
    assert str(info.value) == f"step {step}: NaN/inf in batch entry 'actions' of samples ['bad00001']"
    assert steps[-1][0] == step  # nothing trained past the bad batch


class InfAtCall(nn.Module):
    """A user denoiser that returns inf on its n-th forward call (a diverged network, deterministically)."""

    def __init__(self, inner: nn.Module, call: int) -> None:
        super().__init__()
        self.inner, self.call, self.num_calls = inner, call, 0

    def forward(self, x_sigma, sigma, cond):
        out = self.inner(x_sigma, sigma, cond)
        self.num_calls += 1
        return out * float("inf") if self.num_calls == self.call else out


def test_inf_loss_stops_fit_naming_step_and_keys(shard_dir: Path) -> None:
    module = small_module()
    module.denoiser = InfAtCall(module.denoiser, call=3)
    seen = {}

    class Keys(L.Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
            seen[trainer.global_step] = batch[schema.KEY]

    trainer = _trainer(callbacks=[Keys()])
    with pytest.raises(NonFiniteError, match=r"^train step 2: non-finite loss (inf|nan) from samples \[") as info:
        trainer.fit(module, datamodule=PairDataModule(str(shard_dir), batch_size=4, num_workers=0))
    assert all(key in str(info.value) for key in seen[2])
    assert trainer.global_step == 2  # the bad step took no optimizer step


def test_checkpoint_with_loader_state_loads_weights_only(shard_dir: Path, tmp_path: Path) -> None:
    trainer = _trainer(max_steps=2, enable_checkpointing=True,
                       callbacks=[ModelCheckpoint(dirpath=str(tmp_path / "ckpt"), save_last=True)])
    trainer.fit(small_module(), datamodule=PairDataModule(str(shard_dir), batch_size=4, num_workers=0))
    path = tmp_path / "ckpt" / "last.ckpt"
    ckpt = torch.load(path, weights_only=True)  # raises on anything that would need unpickling
    assert ckpt["loops"]["fit_loop"]["state_dict"]["combined_loader"][0]["num_batches_delivered"] == 2
    from scvc_lightning.denoisers import ReferenceDenoiser
    from scvc_lightning.latents import SpaceToDepthCodec

    # outside the CLI the checkpoint stores no denoiser config, so the components are passed again
    module = SCVCModule.load_for_inference(str(path), denoiser=ReferenceDenoiser(**DENOISER_ARGS),
                                           codec=SpaceToDepthCodec(2))
    assert module.normalizer is not None and not module.training
