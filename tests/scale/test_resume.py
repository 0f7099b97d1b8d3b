"""Exact resume: a run stopped at step k and resumed from its checkpoint continues the uninterrupted run bitwise.

The loss, lambda ramp, parameters and EMA average after step k are compared for exact equality on CPU: the noise
is seeded by (seed, stream, global_step, rank) in SCVCModule and the training stream by (seed, epoch, rank,
worker), and PairLoader's state (epoch, batches delivered) makes the resumed epoch skip what was consumed.
"""

from __future__ import annotations

import csv
from pathlib import Path

import lightning as L
import pytest
import torch
from lightning.pytorch.callbacks import EMAWeightAveraging, ModelCheckpoint, WeightAveraging
from lightning.pytorch.loggers import CSVLogger

from scale_fixtures import small_module, write_shards
from scvc_lightning.callbacks import WarmupEMA
from scvc_lightning.data import schema
from scvc_lightning.data.datamodule import PairDataModule

MAX_STEPS = 9  # 24 samples / batch 4 = 6 batches per epoch: the run crosses one epoch boundary


class CrashAt(L.Callback):
    """Simulates a killed job: raises once the given optimizer step is about to run."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.global_step == self.step:
            raise RuntimeError(f"simulated crash before step {self.step}")


class KeyLog(L.Callback):
    """Records the sample keys of every training batch, by global step."""

    def __init__(self) -> None:
        self.keys: dict[int, list[str]] = {}

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.keys[trainer.global_step] = list(batch[schema.KEY])


def _fit(shard_dir: Path, root: Path, version: int, num_workers: int, callbacks: list, ckpt_path: str | None = None,
         max_steps: int = MAX_STEPS, ramp_fraction: float = 0.5, ema: WeightAveraging | None = None):
    L.seed_everything(0)
    module = small_module(lambda_cv=2.0, ramp_fraction=ramp_fraction)  # by default lambda still ramps at the stop
    dm = PairDataModule(str(shard_dir), batch_size=4, num_workers=num_workers, shuffle_buffer=8)
    ema = EMAWeightAveraging(decay=0.9) if ema is None else ema
    keys = KeyLog()
    trainer = L.Trainer(max_steps=max_steps, accelerator="cpu", devices=1, limit_val_batches=0,
                        logger=CSVLogger(str(root), name="run", version=version), log_every_n_steps=1,
                        callbacks=[ema, keys, *callbacks], enable_progress_bar=False, enable_model_summary=False,
                        num_sanity_val_steps=0, deterministic=True)
    trainer.fit(module, datamodule=dm, ckpt_path=ckpt_path)
    return trainer, module, ema, keys


def _metrics(root: Path, version: int) -> dict[int, dict[str, str]]:
    with open(root / "run" / f"version_{version}" / "metrics.csv") as f:
        return {int(r["step"]): r for r in csv.DictReader(f) if r.get("train/loss")}


@pytest.fixture(scope="module", params=[0, 1], ids=["in-process", "one-worker"])
def runs(request, tmp_path_factory):
    """An uninterrupted run, and a run killed before step 8 that checkpointed every step (same settings)."""
    num_workers = request.param
    root = tmp_path_factory.mktemp(f"resume{num_workers}")
    shard_dir = root / "shards"
    write_shards(shard_dir, [10, 8, 6])
    full = _fit(shard_dir, root, 0, num_workers, [])
    saver = ModelCheckpoint(dirpath=str(root / "ckpt"), every_n_train_steps=1, save_top_k=-1)
    with pytest.raises(RuntimeError, match="simulated crash"):
        _fit(shard_dir, root, 1, num_workers, [saver, CrashAt(MAX_STEPS - 1)])
    return shard_dir, root, num_workers, full


@pytest.mark.slow
@pytest.mark.parametrize("stop", [4, 6], ids=["mid-epoch", "epoch-end"])
def test_resumed_run_matches_the_uninterrupted_run_exactly(runs, stop: int) -> None:
    shard_dir, root, num_workers, (_, full_module, full_ema, full_keys) = runs
    if num_workers and stop == 6:
        stop = 7  # one mid-epoch resume with a worker process is enough
    (ckpt,) = (root / "ckpt").glob(f"*step={stop}.ckpt")
    state = torch.load(ckpt, weights_only=True)["loops"]["fit_loop"]["state_dict"]["combined_loader"]
    assert state[0]["num_batches_delivered"] == (stop % 6 or 6) and state[0]["epoch"] == (stop - 1) // 6

    version = 10 + stop
    resumed_trainer, resumed_module, resumed_ema, resumed_keys = _fit(shard_dir, root, version, num_workers, [],
                                                                      ckpt_path=str(ckpt))
    assert resumed_trainer.global_step == MAX_STEPS
    # The resumed run sees exactly the batches the uninterrupted one saw after step `stop`.
    assert resumed_keys.keys == {s: k for s, k in full_keys.keys.items() if s >= stop}

    full, resumed = _metrics(root, 0), _metrics(root, version)
    assert sorted(resumed) == list(range(stop, MAX_STEPS))
    for step in resumed:  # tolerance: exact equality of the logged floats
        for key in ("train/loss", "train/loss_consistency", "train/lambda_cv"):
            assert resumed[step][key] == full[step][key], (step, key)
    assert float(full[4]["train/lambda_cv"]) < 2.0  # the ramp (4.5 steps) is still rising at step 4
    for name, value in full_module.state_dict().items():
        assert torch.equal(value, resumed_module.state_dict()[name]), name
    full_avg = full_ema._average_model.module.state_dict()
    for name, value in resumed_ema._average_model.module.state_dict().items():
        assert torch.equal(value, full_avg[name]), f"EMA {name}"


@pytest.mark.slow
def test_extending_a_finished_run_matches_the_longer_run_exactly(runs) -> None:
    """`fit --trainer.max_steps=k`, then `--trainer.max_steps=MAX --ckpt_path last.ckpt`: the same as one MAX run.

    Without a lambda ramp: the ramp is a fraction of max_steps, so a run planned shorter ramps faster."""
    shard_dir, root, num_workers, _ = runs
    if num_workers:
        pytest.skip("the in-process run covers it; the stream is the same with a worker")
    _, full_module, _, full_keys = _fit(shard_dir, root, 29, num_workers, [], ramp_fraction=0.0)
    saver = ModelCheckpoint(dirpath=str(root / "short"), save_last=True, every_n_train_steps=1, save_top_k=0)
    _fit(shard_dir, root, 30, num_workers, [saver], max_steps=4, ramp_fraction=0.0)  # stops mid-epoch, at max_steps
    _, extended, _, keys = _fit(shard_dir, root, 31, num_workers, [], ckpt_path=str(root / "short" / "last.ckpt"),
                                ramp_fraction=0.0)
    assert keys.keys == {s: k for s, k in full_keys.keys.items() if s >= 4}
    for name, value in full_module.state_dict().items():
        assert torch.equal(value, extended.state_dict()[name]), name


@pytest.mark.slow
def test_extending_from_the_last_checkpoint_a_fit_writes_as_it_ends(shard_dir: Path, tmp_path: Path) -> None:
    """method.yaml's checkpointing (save_last, every 100 steps) under a max_steps between those steps: last.ckpt is
    written as the fit ends, and a run extended from it ends with the raw and averaged weights of the longer run."""
    def saver(name: str) -> ModelCheckpoint:
        return ModelCheckpoint(dirpath=str(tmp_path / name), save_last=True, every_n_train_steps=100)

    def fit(name: str, version: int, **kwargs) -> dict:
        _fit(shard_dir, tmp_path, version, 0, [saver(name)], ramp_fraction=0.0, ema=WarmupEMA(decay=0.9), **kwargs)
        return torch.load(tmp_path / name / "last.ckpt", weights_only=True)

    full = fit("full", 0)
    cut = fit("cut", 1, max_steps=4)
    extended = fit("extended", 2, ckpt_path=str(tmp_path / "cut" / "last.ckpt"))
    assert (cut["global_step"], extended["global_step"], full["global_step"]) == (4, MAX_STEPS, MAX_STEPS)
    for key in ("current_model_state", "state_dict"):  # the raw weights, the average
        for name, value in full[key].items():
            assert torch.equal(value, extended[key][name]), (key, name)


def test_loader_state_refuses_a_changed_layout(shard_dir: Path) -> None:
    dm = PairDataModule(str(shard_dir), batch_size=4, num_workers=0)
    loader = dm.train_dataloader()
    it = iter(loader)
    next(it), next(it)
    state = loader.state_dict()
    assert state["num_batches_delivered"] == 2 and state["epoch"] == 0
    other = PairDataModule(str(shard_dir), batch_size=2, num_workers=0).train_dataloader()
    with pytest.raises(ValueError, match=r"batch_size: checkpoint 4, now 2.*resume with the checkpoint's data"):
        other.load_state_dict(state)
    # An end-of-epoch state may change the layout: the finished epoch stays finished, the next one starts afresh.
    for _ in it:
        pass
    fresh = PairDataModule(str(shard_dir), batch_size=2, num_workers=0).train_dataloader()
    list(fresh)
    epoch1 = [b[schema.KEY] for b in fresh]
    other.load_state_dict(loader.state_dict())
    assert list(other) == [] and [b[schema.KEY] for b in other] == epoch1


@pytest.mark.parametrize("num_workers", [0, 2])
def test_loader_resumes_after_the_delivered_batches(shard_dir: Path, num_workers: int) -> None:
    """Standalone (no Trainer): state after n batches + a fresh loader gives the rest of the epoch, in order."""
    def loader():
        return PairDataModule(str(shard_dir), batch_size=2, num_workers=num_workers, shuffle_buffer=4,
                              seed=1).train_dataloader()

    uninterrupted = loader()
    full = [b[schema.KEY] for b in uninterrupted]
    full_next_epoch = [b[schema.KEY] for b in uninterrupted]
    assert len(full) == 12 and full_next_epoch != full
    for n in (0, 3, 5, 9, 12):  # 9 and 12: past the point where one worker's quota is spent
        first = loader()
        it = iter(first)
        for _ in range(n):
            next(it)
        state = first.state_dict()
        second = loader()
        second.load_state_dict(state)
        assert [b[schema.KEY] for b in second] == full[n:]
        assert [b[schema.KEY] for b in second] == full_next_epoch  # then epoch 1 from its first batch
