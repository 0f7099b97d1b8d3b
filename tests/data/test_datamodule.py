"""PairDataModule: collation against the decoded samples, equal batches per rank, fault policies, a Lightning fit."""

from __future__ import annotations

import tarfile
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from scvc_lightning.data import schema
from scvc_lightning.data.collate import collate_pairs
from scvc_lightning.data.datamodule import PairDataModule
from scvc_lightning.data.faults import CorruptSampleError, SkippedSample, SkippedSamplesWarning
from scvc_lightning.data.samples import decode_sample
from scvc_lightning.data.shards import ShardError, load_index, merge_stats
from shard_factory import (ACTION_DIM, CHUNK, IMAGE_SIZE, NUM_PROPRIO, make_sample, refresh_index_entry,
                           rewrite_tar)


def _keys(batches: list[dict]) -> list[str]:
    return [k for b in batches for k in b[schema.KEY]]


def test_collation_shapes_and_views() -> None:
    rng = np.random.default_rng(0)
    raws = [make_sample("d0", rng, episode=2, timestep=1), make_sample("r0", rng, kind="rollout", episode=5),
            make_sample("d1", rng, wrist=True)]
    decoded = [decode_sample(r) for r in raws[:2]]
    batch = collate_pairs(decoded)
    assert batch[schema.IMAGE_CURRENT].shape == (2, 2, 3, IMAGE_SIZE, IMAGE_SIZE)
    assert batch[schema.IMAGE_CURRENT].dtype == torch.uint8
    assert batch[schema.IMAGE_FUTURE].shape == (2, 2, 3, IMAGE_SIZE, IMAGE_SIZE)
    d, r = decoded
    # View 0 nominal, view 1 perturbed, channels first.
    assert np.array_equal(batch[schema.IMAGE_CURRENT][0, 0].numpy(), d["nominal_current"].transpose(2, 0, 1))
    assert np.array_equal(batch[schema.IMAGE_CURRENT][0, 1].numpy(), d["perturbed_current"].transpose(2, 0, 1))
    assert np.array_equal(batch[schema.IMAGE_FUTURE][0, 1].numpy(), d["perturbed_future"].transpose(2, 0, 1))
    # A rollout row carries its nominal view in both slots and is not a pair.
    assert torch.equal(batch[schema.IMAGE_CURRENT][1, 0], batch[schema.IMAGE_CURRENT][1, 1])
    assert torch.equal(batch[schema.IMAGE_FUTURE][1, 0], batch[schema.IMAGE_FUTURE][1, 1])
    assert batch[schema.IS_PAIR].tolist() == [True, False]
    assert batch[schema.CAMERA].shape == (2, 2, 5) and batch[schema.CAMERA].dtype == torch.float32
    assert batch[schema.CAMERA][0].tolist() == [list(schema.NOMINAL_CAMERA), [2.0, -5.0, 95.0, 1.0, 2.0]]
    assert batch[schema.CAMERA][1].tolist() == [list(schema.NOMINAL_CAMERA)] * 2
    assert batch[schema.VALUE].shape == (2, 1) and batch[schema.VALUE][0, 0] == d["value"][0]
    assert batch[schema.PROPRIO].shape == (2, NUM_PROPRIO) and batch[schema.PROPRIO].dtype == torch.float32
    assert batch[schema.ACTIONS].shape == (2, CHUNK, ACTION_DIM)
    assert np.array_equal(batch[schema.ACTIONS][1].numpy(), r["actions"])
    assert batch[schema.EPISODE].dtype == torch.int64 and batch[schema.EPISODE].tolist() == [2, 5]
    assert batch[schema.TIMESTEP].tolist() == [1, 0]
    assert batch[schema.KEY] == ["d0", "r0"] and batch[schema.TASK] == ["task_2", "task_2"]
    assert batch[schema.LANGUAGE] == ["do task 2", "do task 2"]
    assert schema.WRIST_CURRENT not in batch
    with pytest.raises(ValueError, match="include_wrist=True but the sample has no wrist"):
        collate_pairs(decoded, include_wrist=True)
    wrist = collate_pairs([decode_sample(raws[2])], include_wrist=True)
    assert wrist[schema.WRIST_CURRENT].shape == (1, 2, 3, IMAGE_SIZE, IMAGE_SIZE)
    assert torch.equal(wrist[schema.WRIST_FUTURE][0, 0], wrist[schema.WRIST_FUTURE][0, 1])


def test_epoch_reads_every_training_sample_once(make_shards) -> None:
    entries = make_shards([5, 7, 4])
    make_shards([6], split="heldout", start=100)
    dm = PairDataModule(str(make_shards.shard_dir), batch_size=4, num_workers=0, shuffle_buffer=8)
    dm.setup()
    loader = dm.train_dataloader()
    batches = list(loader)
    assert len(batches) == len(loader) == 16 // 4
    assert sorted(_keys(batches)) == sorted(k for e in entries for k in e["keys"])
    assert all(b[schema.IMAGE_CURRENT].shape == (4, 2, 3, IMAGE_SIZE, IMAGE_SIZE) for b in batches)
    assert all(schema.CAMERA in b for b in batches)
    # Every fourth sample is a rollout row; is_pair follows the sample's kind.
    for b in batches:
        assert b[schema.IS_PAIR].tolist() == [int(k[-5:]) % 4 != 3 for k in b[schema.KEY]]
    # Shuffled: the stream is not in shard order, and the next epoch (seeded) gives another order.
    assert _keys(batches) != sorted(_keys(batches))
    second = _keys(list(loader))
    assert second != _keys(batches) and sorted(second) == sorted(_keys(batches))
    assert _keys(list(dm.train_dataloader())) == _keys(batches)  # a fresh loader starts again at epoch 0
    val = list(dm.val_dataloader())
    assert _keys(val) == [f"heldout{i:05d}" for i in range(100, 106)]
    # Training statistics only: the held-out shard does not enter the normalisation.
    stats = dm.normalization_stats()
    expected = merge_stats(entries)
    np.testing.assert_array_equal(stats["proprio"]["mean"], expected["proprio"]["mean"])
    assert not np.array_equal(stats["proprio"]["mean"], merge_stats(load_index(make_shards.shard_dir).entries())
                              ["proprio"]["mean"])


def test_same_seed_same_stream_and_workers_share_the_quota(make_shards) -> None:
    make_shards([6, 6, 5, 3])
    common = dict(shards=str(make_shards.shard_dir), batch_size=3, shuffle_buffer=4, seed=7)
    a = _keys(list(PairDataModule(num_workers=0, **common).train_dataloader()))
    b = _keys(list(PairDataModule(num_workers=0, **common).train_dataloader()))
    assert a == b
    c = _keys(list(PairDataModule(num_workers=0, **{**common, "seed": 8}).train_dataloader()))
    assert c != a
    two = list(PairDataModule(num_workers=2, **common).train_dataloader())
    assert len(two) == 20 // 3
    # The two workers read disjoint shards and together see distinct samples only.
    assert len(set(_keys(two))) == len(_keys(two)) == 18


@pytest.mark.parametrize("resample", [False, True])
def test_equal_batches_on_two_ranks_with_uneven_shards(make_shards, resample: bool) -> None:
    entries = make_shards([8, 5, 6])  # three shards over two ranks
    dm = PairDataModule(str(make_shards.shard_dir), batch_size=2, num_workers=0, shuffle_buffer=0,
                        resample=resample, samples_per_epoch=16)
    ranks = [dm.build_train_dataset(rank=r, world_size=2) for r in range(2)]
    assert [len(d) for d in ranks] == [4, 4]
    for epoch in range(3):
        per_rank = []
        for dataset in ranks:
            dataset.epoch = epoch
            batches = list(dataset)
            assert len(batches) == 4 and all(len(b[schema.KEY]) == 2 for b in batches)
            per_rank.append(_keys(batches))
        if not resample:
            shards = [{e["name"] for e in d.rank_shards()} for d in ranks]
            assert not shards[0] & shards[1] and shards[0] | shards[1] == {e["name"] for e in entries}
            owner = {k: e["name"] for e in entries for k in e["keys"]}
            # Disjoint reading: each rank's samples come only from its own shards, so no key on both ranks.
            assert {owner[k] for k in per_rank[0]} <= shards[0] and {owner[k] for k in per_rank[1]} <= shards[1]
            assert not set(per_rank[0]) & set(per_rank[1])


def test_worker_plans_cover_the_rank_quota(make_shards) -> None:
    make_shards([8, 2, 6, 4, 5])
    dm = PairDataModule(str(make_shards.shard_dir), batch_size=2, num_workers=0, samples_per_epoch=24)
    for world_size in (1, 2, 3):
        for rank in range(world_size):
            dataset = dm.build_train_dataset(rank, world_size)
            for num_workers in (1, 2, 3, 4):
                plans = [dataset.worker_plan(w, num_workers) for w in range(num_workers)]
                assert sum(q for _, q in plans) == 24 // world_size // 2
                names = [e["name"] for shards, _ in plans for e in shards]
                assert sorted(names) == sorted(e["name"] for e in dataset.rank_shards())
                assert all(q == 0 for shards, q in plans if not shards)
    with pytest.raises(ShardError, match="cannot be split disjointly over world_size=6.*resample=True"):
        dm.build_train_dataset(0, 6)


@pytest.mark.slow
def test_spawn_started_workers_read_only_their_rank(make_shards) -> None:
    entries = make_shards([4, 4, 4, 4])
    # One spawned worker suffices: under spawn it would see world size 1 if the rank came from the environment.
    dm = PairDataModule(str(make_shards.shard_dir), batch_size=2, num_workers=1, shuffle_buffer=0,
                        worker_start_method="spawn")
    dataset = dm.build_train_dataset(rank=1, world_size=2)
    loader = dm._loader(dataset, None)
    keys = _keys(list(loader))
    mine = {k for e in dataset.rank_shards() for k in e["keys"]}
    assert len(keys) == 8 and set(keys) == mine
    assert len(mine) == 8 < sum(e["num_samples"] for e in entries)


def test_heldout_split_over_ranks_pads_like_distributed_sampler(make_shards) -> None:
    make_shards([4, 3], split="heldout")
    dm = PairDataModule(str(make_shards.shard_dir), heldout_batch_size=2, num_workers=0)
    datasets = [dm.build_heldout_dataset(r, 2) for r in range(2)]
    per_rank = [_keys(list(d)) for d in datasets]
    assert [len(d) for d in datasets] == [2, 2]
    everything = [f"heldout{i:05d}" for i in range(7)]
    assert per_rank[0] == everything[0::2] and per_rank[1] == everything[1::2] + everything[:1]
    two_workers = _keys(list(dm._loader(dm.build_heldout_dataset(0, 1), None)))
    assert two_workers == everything  # index order survives worker round-robin
    assert _keys(list(PairDataModule(str(make_shards.shard_dir), heldout_batch_size=3,
                                     num_workers=2).val_dataloader())) == everything


def test_missing_shards_name_the_render_command(tmp_path: Path) -> None:
    with pytest.raises(ShardError, match=r"does not exist.*scvc render --config configs/render.yaml"):
        PairDataModule(str(tmp_path / "absent")).setup("fit")
    with pytest.raises(ShardError, match=r"index.json is missing.*scvc render --config configs/render.yaml"):
        PairDataModule(str(tmp_path)).train_dataloader()
    with pytest.raises(ValueError, match="batch_size=0"):
        PairDataModule(str(tmp_path), batch_size=0)


# ----------------------------------------------------------------------------------------------------------------
# Faults: one damaged shard of six samples; batches of two, so the epoch needs every good sample and more.


def _payload_flip(path: Path) -> None:
    with tarfile.open(path) as tar:
        member = next(m for m in tar.getmembers() if m.name == "train00002.actions.npy")
    data = bytearray(path.read_bytes())
    data[member.offset_data + member.size - 2] ^= 0x01
    path.write_bytes(bytes(data))


def _header_garble(path: Path) -> None:
    with tarfile.open(path) as tar:
        member = next(m for m in tar.getmembers() if m.name.startswith("train00004."))
    data = bytearray(path.read_bytes())
    data[member.offset:member.offset + 512] = bytes(np.random.default_rng(0).integers(0, 256, 512, dtype=np.uint8))
    path.write_bytes(bytes(data))


def _truncate(path: Path) -> None:
    with tarfile.open(path) as tar:
        member = next(m for m in tar.getmembers() if m.name == "train00003.nominal_future.png")
    path.write_bytes(path.read_bytes()[:member.offset_data + member.size // 2])


FAULTS = {
    # name: (damage, skipped keys, reason fragment)
    "payload": (_payload_flip, ["train00002"], "checksum mismatch"),
    "header": (_header_garble, ["train00004", "train00005"], "ended after 4 of 6"),
    "truncated": (_truncate, ["train00003", "train00004", "train00005"], "ReadError"),
    "missing_member": (lambda p: rewrite_tar(p, lambda n: n != "train00001.value.npy"), ["train00001"],
                       "missing member(s) ['value.npy']"),
    "missing_key": (lambda p: rewrite_tar(p, lambda n: not n.startswith("train00005.")), ["train00005"],
                    "ended after 5 of 6"),
    "pickle_member": (lambda p: rewrite_tar(p, lambda n: True, {"train00003.state.pyd": b"\x80\x04K\x01."}),
                      ["train00003"], "would need unpickling"),
}


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_fault_strict_names_shard_and_sample(make_shards, fault: str) -> None:
    damage, keys, reason = FAULTS[fault]
    (entry,) = make_shards([6], rollout_every=0)
    path = make_shards.shard_dir / entry["name"]
    damage(path)
    refresh_index_entry(make_shards.shard_dir, entry["name"])
    dm = PairDataModule(str(make_shards.shard_dir), batch_size=2, num_workers=0, shuffle_buffer=0)
    with pytest.raises(CorruptSampleError) as info:
        list(dm.train_dataloader())
    message = str(info.value)
    assert entry["name"] in message and keys[0] in message and reason in message and "on_corrupt='skip'" in message


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_fault_skip_reports_every_skipped_sample(make_shards, fault: str) -> None:
    damage, keys, reason = FAULTS[fault]
    (entry,) = make_shards([6], rollout_every=0)
    path = make_shards.shard_dir / entry["name"]
    damage(path)
    refresh_index_entry(make_shards.shard_dir, entry["name"])
    dm = PairDataModule(str(make_shards.shard_dir), batch_size=2, num_workers=0, shuffle_buffer=0,
                        on_corrupt="skip")
    with pytest.warns(SkippedSamplesWarning) as record:
        batches = list(dm.train_dataloader())
    assert len(batches) == 3 and all(len(b[schema.KEY]) == 2 for b in batches)
    assert "__skipped__" not in batches[0]
    assert not set(_keys(batches)) & set(keys)
    assert [s.key for s in dm.skipped_samples] == keys
    assert all(s.shard == str(path) and reason in s.reason for s in dm.skipped_samples)
    warned = str(record[-1].message)
    assert all(f"key={k} shard={path}" in warned for k in keys)
    # A second epoch meets the same faults: still reported once, batches still full.
    with warnings.catch_warnings():
        warnings.simplefilter("error", SkippedSamplesWarning)
        assert len(list(dm.train_dataloader())) == 3
    assert len(dm.skipped_samples) == len(keys)


def test_skip_in_workers_and_heldout(make_shards) -> None:
    make_shards([6, 6], rollout_every=0)
    (held,) = make_shards([5], split="heldout", start=50)
    path = make_shards.shard_dir / held["name"]
    rewrite_tar(path, lambda n: n != "heldout00052.meta.json")
    refresh_index_entry(make_shards.shard_dir, held["name"])
    dm = PairDataModule(str(make_shards.shard_dir), batch_size=2, heldout_batch_size=2, num_workers=2,
                        on_corrupt="skip")
    dm.setup("fit")
    with pytest.warns(SkippedSamplesWarning, match="key=heldout00052"):
        val = list(dm.val_dataloader())
    assert [len(b[schema.KEY]) for b in val] == [2, 1, 1]  # the count of batches survives the skip
    assert dm.skipped_samples == [SkippedSample("heldout00052", str(path),
                                                dm.skipped_samples[0].reason)]
    assert "missing member(s) ['meta.json']" in dm.skipped_samples[0].reason
    # Strict mode stops in the worker process and the error reaches the main process intact.
    strict = PairDataModule(str(make_shards.shard_dir), heldout_batch_size=2, num_workers=2)
    with pytest.raises(CorruptSampleError, match=r"heldout-0050\.tar, sample heldout00052"):
        list(strict.val_dataloader())


def test_setup_verification_counts_catches_truncation(make_shards) -> None:
    (entry,) = make_shards([6])
    _truncate(make_shards.shard_dir / entry["name"])
    with pytest.raises(ShardError, match=r"(?s)bytes on disk, index says .*on_corrupt='skip'"):
        PairDataModule(str(make_shards.shard_dir), num_workers=0).setup("fit")
    with pytest.warns(SkippedSamplesWarning, match="bytes on disk"):
        PairDataModule(str(make_shards.shard_dir), num_workers=0, batch_size=2, on_corrupt="skip").setup("fit")


def test_lightning_fit_sees_equal_epochs(make_shards) -> None:
    import lightning as L

    make_shards([5, 7])
    make_shards([3], split="heldout", start=40)

    class Recorder(L.LightningModule):
        def __init__(self) -> None:
            super().__init__()
            self.weight = torch.nn.Parameter(torch.zeros(1))
            self.epochs: dict[int, list[str]] = {}

        def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
            self.epochs.setdefault(self.current_epoch, []).extend(batch[schema.KEY])
            return (self.weight - batch[schema.VALUE].mean()) ** 2

        def validation_step(self, batch: dict, batch_idx: int) -> None:
            assert batch[schema.IMAGE_CURRENT].shape[1] == 2

        def configure_optimizers(self) -> torch.optim.Optimizer:
            return torch.optim.SGD(self.parameters(), lr=0.1)

    model = Recorder()
    dm = PairDataModule(str(make_shards.shard_dir), batch_size=3, num_workers=0, shuffle_buffer=4)
    trainer = L.Trainer(max_epochs=2, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False)
    trainer.fit(model, datamodule=dm)
    assert trainer.global_step == 2 * (12 // 3)
    assert sorted(model.epochs[0]) == sorted(model.epochs[1]) and model.epochs[0] != model.epochs[1]


def test_persistent_workers_stop_cleanly_when_a_reference_cycle_is_collected(make_shards) -> None:
    """A Trainer holding its loaders frees them by garbage collection. Without the loader's own shutdown, torch's
    iterator __del__ may run after the queues' pipes are closed and then waits out its 5 s join timeout for each
    worker; a hang of that kind (10 s here) is what the bound below detects, not a speed target."""
    import gc
    import time

    make_shards([6, 6])
    dm = PairDataModule(str(make_shards.shard_dir), batch_size=2, num_workers=2, shuffle_buffer=0)
    loader = dm.train_dataloader()
    assert len(_keys(list(loader))) == 12 and len(_keys(list(loader))) == 12  # two epochs, the same two workers
    workers = list(loader.worker_processes)
    assert len(workers) == 2  # the persistent workers, still alive after the two epochs
    loader.itself = loader  # the reference cycle
    del loader
    start = time.monotonic()
    gc.collect()
    assert time.monotonic() - start < 5.0
    assert not any(w.is_alive() for w in workers)


REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("num_workers", [0, 2])
def test_a_rollout_share_puts_that_many_rollout_rows_in_every_batch_and_resumes_exactly(num_workers) -> None:
    """The shipped shards hold 600 demo pairs and 100 rollout rows (14%); rollout_fraction 0.5 of batches of 8 gives
    4 of each in every batch, the rollout rows cycling, and a resumed loader continues with the same batches."""
    def loader():
        module = PairDataModule(str(REPO / "shards"), batch_size=8, num_workers=num_workers, shuffle_buffer=16,
                                seed=3, rollout_fraction=0.5)
        return module, module.train_dataloader()

    module, full_loader = loader()
    rollout_keys = module.rollout_keys()
    assert len(rollout_keys) == 100
    full = list(full_loader)
    assert len(full) == 700 // 8
    for batch in full:
        is_rollout = [k in rollout_keys for k in batch[schema.KEY]]
        assert sum(is_rollout) == 4 and batch[schema.IS_PAIR].tolist() == [not r for r in is_rollout]
    seen = [k for b in full for k in b[schema.KEY] if k in rollout_keys]
    assert len(set(seen)) == 100 and len(seen) > 100  # every rollout row, and again: they cycle
    _, first = loader()
    it = iter(first)
    for _ in range(5):
        next(it)
    _, second = loader()
    second.load_state_dict(first.state_dict())
    assert [b[schema.KEY] for b in second] == [b[schema.KEY] for b in full[5:]]


def test_a_rollout_share_needs_rollout_rows_and_a_fraction_that_leaves_both(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="leaves at least one row of each kind"):
        PairDataModule(str(REPO / "shards"), batch_size=4, rollout_fraction=0.9)
    import shutil

    shards = tmp_path / "shards"
    shutil.copytree(REPO / "shards", shards)
    (shards / "manifest.jsonl").unlink()
    with pytest.raises(ShardError, match="needs the shards' manifest"):
        PairDataModule(str(shards), batch_size=8, num_workers=0, rollout_fraction=0.5).train_dataloader()
