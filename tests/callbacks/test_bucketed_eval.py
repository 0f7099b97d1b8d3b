"""BucketedEval: the rank split, the bucket rates, and its logged keys in a real 1-step fit with robosuite Lift."""

from __future__ import annotations

import contextlib
import csv
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from liberoplus_data import TASK_CLASSIFICATION as TASK_JSON

from scvc_lightning.callbacks.bucketed_eval import BucketedEval, bucket_success, rank_cells
from scvc_lightning.data import schema
from scvc_lightning.data.datamodule import PairDataModule
from scvc_lightning.data.samples import encode_sample
from scvc_lightning.data.shards import update_index, write_shard_atomic
from scvc_lightning.denoisers import ReferenceDenoiser
from scvc_lightning.evaluation.config import EvalPlanError
from scvc_lightning.evaluation.rollout import episode_seed
from scvc_lightning.latents import SpaceToDepthCodec
from scvc_lightning.module import SCVCModule

IMAGE_SIZE = 32  # SpaceToDepthCodec(8) -> latent frames (192, 4, 4)


def write_shards(shard_dir: Path, num_samples: int = 4) -> None:
    rng = np.random.default_rng(0)
    for split in ("train", "heldout"):
        samples = []
        for i in range(num_samples):
            meta = {"task": "Lift", "language": "lift the red cube", "episode": i, "timestep": 0, "kind": "demo",
                    "split": split, "camera_nominal": list(schema.NOMINAL_CAMERA),
                    "camera_perturbed": [25.0, 0.0, 100.0, 0.0, 0.0]}
            images = rng.integers(0, 256, size=(4, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
            samples.append(encode_sample(
                f"{split}-{i:04d}", nominal_current=images[0], nominal_future=images[1], perturbed_current=images[2],
                perturbed_future=images[3], proprio=rng.normal(size=8), proprio_future=rng.normal(size=8),
                actions=rng.uniform(-1, 1, size=(16, 7)), value=0.5, meta=meta))
        update_index(shard_dir, write_shard_atomic(shard_dir / f"{split}-0000.tar", samples, split))


def test_cells_are_split_across_ranks_without_overlap_or_loss():
    cells = list(range(7))
    parts = [rank_cells(cells, r, 3) for r in range(3)]
    assert parts == [[0, 3, 6], [1, 4], [2, 5]]
    assert sorted(sum(parts, [])) == cells
    with pytest.raises(ValueError, match="rank must be in"):
        rank_cells(cells, 3, 3)


def test_bucket_rates_are_per_bucket_and_pooled():
    rates = bucket_success([("nominal", True), ("nominal", False), ("c2_azimuth/extrap", False)])
    assert rates == {"nominal": 0.5, "c2_azimuth/extrap": 0.0, "": pytest.approx(1 / 3)}


def test_construction_plans_the_paired_cells_and_checks_them():
    callback = BucketedEval(buckets=["nominal", "c2_azimuth/extrap"], official_tasks=str(TASK_JSON), trials=2)
    assert [c.bucket for c in callback.cells] == ["nominal"] * 2 + ["c2_azimuth/extrap"] * 2
    assert [c.seed for c in callback.cells] == [episode_seed(0, "Lift", t) for t in (0, 1)] * 2
    with pytest.raises(EvalPlanError, match="does not exist"):
        BucketedEval(buckets=["c2_azimuth/extrap"], official_tasks="missing.json")
    with pytest.raises(ValueError, match=r"max_steps=\{'Lift': 10\} is invalid; add a step limit for \['Stack'\]"):
        BucketedEval(tasks=["Lift", "Stack"], max_steps={"Lift": 10})


class RecordingEval(BucketedEval):
    """Counts evaluations and remembers the weights evaluated, beside the EMA average and the raw weights then."""

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.evaluated: list[tuple[int, object, dict, dict, dict]] = []

    @contextlib.contextmanager
    def evaluation_weights(self, trainer, pl_module):
        ema = next(c for c in trainer.callbacks if isinstance(c, L.pytorch.callbacks.WeightAveraging))
        raw = {k: v.clone() for k, v in pl_module.state_dict().items()}
        average = {k: v.clone() for k, v in ema._average_model.module.state_dict().items()}
        with super().evaluation_weights(trainer, pl_module) as module:
            self.evaluated.append((trainer.global_step, module, {k: v.clone() for k, v in module.state_dict().items()},
                                   average, raw))
            yield module
        self.after = {k: v.clone() for k, v in pl_module.state_dict().items()}


@pytest.mark.sim
def test_logs_bucket_success_during_fit(tmp_path):
    shard_dir = tmp_path / "shards"
    write_shards(shard_dir)
    module = SCVCModule(denoiser=ReferenceDenoiser(num_frames=7, frame_channels=192, frame_height=4, frame_width=4,
                                                   patch_size=2, dim=32, depth=1, num_heads=2),
                        codec=SpaceToDepthCodec(8), num_sample_steps=2)
    callback = RecordingEval(every_n_steps=2, buckets=["nominal", "c2_azimuth/extrap"], official_tasks=str(TASK_JSON),
                             tuples_per_bucket=1, trials=1, max_steps=3)
    ema = L.pytorch.callbacks.EMAWeightAveraging(decay=0.5)
    logger = L.pytorch.loggers.CSVLogger(tmp_path, name="run", version=0)
    trainer = L.Trainer(max_steps=2, accelerator="cpu", devices=1, logger=logger, log_every_n_steps=1,
                        callbacks=[ema, callback], enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, limit_val_batches=0)
    trainer.fit(module, datamodule=PairDataModule(str(shard_dir), batch_size=2, num_workers=0, shuffle_buffer=0))
    [(step, evaluated, weights, average, raw)] = callback.evaluated
    assert step == 2 and evaluated is module  # step 2: the average (0.5 each) is not yet the raw weights
    assert all(torch.equal(weights[k], average[k]) for k in weights)  # the EMA weights were evaluated ...
    assert any(not torch.equal(average[k], raw[k]) for k in weights)  # ... and they differ from the raw ones
    assert all(torch.equal(v, raw[k]) for k, v in callback.after.items())  # training goes on with the raw weights
    with open(tmp_path / "run" / "version_0" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    logged = {k: float(v) for row in rows for k, v in row.items() if v != "" and k.startswith("eval/")}
    assert set(logged) == {"eval/success", "eval/nominal/success", "eval/c2_azimuth/extrap/success"}
    assert all(v in (0.0, 1.0) for k, v in logged.items() if k != "eval/success")
    assert logged["eval/success"] == pytest.approx((logged["eval/nominal/success"]
                                                    + logged["eval/c2_azimuth/extrap/success"]) / 2)
    assert callback.state_dict()["last_eval_step"] == 2


@pytest.mark.sim
def test_the_policy_looks_up_the_instruction_in_the_text_cache_the_model_trains_on(tmp_path, monkeypatch):
    """With PairDataModule(text_cache=...), the in-training evaluation conditions on the same cached embeddings
    (a text_cache of its own takes precedence, as scvc eval's); the reference network reads their mean."""
    import scvc_lightning.callbacks.bucketed_eval as bucketed
    from scvc_lightning.text.cache import EmbeddingCache

    shard_dir = tmp_path / "shards"
    write_shards(shard_dir)
    emb = torch.zeros(6, 4)
    emb[:3] = torch.randn(3, 4, generator=torch.Generator().manual_seed(0))
    EmbeddingCache({"lift the red cube": emb}, {"lift the red cube": 3}, "test-t5", 4, 6).save(
        tmp_path / "text.safetensors", "float32")
    built = []

    class Recording(bucketed.SCVCPolicy):
        def build_batch(self, obs):
            batch = super().build_batch(obs)
            built.append(batch)
            return batch

    monkeypatch.setattr(bucketed, "SCVCPolicy", Recording)
    module = SCVCModule(denoiser=ReferenceDenoiser(num_frames=7, frame_channels=192, frame_height=4, frame_width=4,
                                                   patch_size=2, dim=32, depth=1, num_heads=2, text_embed_dim=4,
                                                   text_pooling="mean"),
                        codec=SpaceToDepthCodec(8), num_sample_steps=2)
    callback = BucketedEval(every_n_steps=1, buckets=["nominal"], trials=1, max_steps=2)
    trainer = L.Trainer(max_steps=1, accelerator="cpu", devices=1, logger=False, callbacks=[callback],
                        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        limit_val_batches=0)
    trainer.fit(module, datamodule=PairDataModule(str(shard_dir), batch_size=2, num_workers=0, shuffle_buffer=0,
                                                  text_cache=str(tmp_path / "text.safetensors")))
    assert built and torch.equal(built[0][schema.TEXT_EMBEDDINGS][0], emb)
    assert built[0][schema.TEXT_MASK].tolist() == [[True] * 3 + [False] * 3]
    assert BucketedEval(buckets=["nominal"], text_cache="other.safetensors").config.text_cache == "other.safetensors"
