"""The training and held-out pair streams of one rank: ``IterableDataset`` objects yielding collated batches.

Equal batches on every rank (DDP hangs at the epoch end otherwise; method-notes, "WebDataset facts"): every rank
produces exactly ``num_batches`` training batches per epoch, fixed by
:meth:`~scvc_lightning.data.datamodule.PairDataModule.train_num_batches` as
``num_batches = samples_per_epoch // world_size // batch_size``. Without resampling the shards are split
disjointly over ranks (an epoch-seeded permutation shared by all ranks, then every ``world_size``-th shard) and
within a rank over its DataLoader workers; a rank whose shards hold fewer samples than its quota starts another
seeded pass over its own shards, one with more stops at the quota (the rest is seen in later epochs, whose
permutations differ). With ``resample=True`` every worker draws shards with replacement. Either way each
worker's share of the quota is fixed before reading, so the count never depends on the data.

Rank and world size are passed into the streams explicitly (from the trainer, at ``setup``), not read inside the
DataLoader workers: webdataset's ``split_by_node`` asks ``torch.distributed`` in the worker, which is right for
fork-started workers under ``ddp`` but sees world size 1 in spawn-started workers (``ddp_spawn``,
``worker_start_method="spawn"``), where every rank would read every shard.

A stream is a function of (seed, epoch, rank, worker), so a resumed epoch replays its consumed part without
delivering it (``skip_batches``, set by :class:`~scvc_lightning.data.loader.PairLoader`; docs/scaling.md, "Exact
resume"). Every fault goes through the policy of :mod:`~scvc_lightning.data.faults`; its skip records travel
inside each batch under :data:`~scvc_lightning.data.faults.SKIPPED_BATCH_KEY`.

Held-out batches: the held-out samples (index order) are padded cyclically to a multiple of ``world_size``, as
``DistributedSampler`` does, and dealt round-robin, so every rank gets ``ceil(N / world_size)`` samples (with
one rank there is no padding) and every sample exactly once per validation pass, unshuffled.
"""

from __future__ import annotations

import random
from typing import Any, Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from scvc_lightning.data import schema
from scvc_lightning.data.collate import collate_for_transport
from scvc_lightning.data.faults import SKIPPED_BATCH_KEY, FaultPolicy, OnCorrupt, iter_shard
from scvc_lightning.data.samples import load_decoders
from scvc_lightning.data.shards import REGENERATE_HINT, ShardError, ShardIndex


def _import_before_fork() -> None:
    """Import what the workers read with (webdataset, the PNG decoder) in the main process, so that fork-started
    workers inherit it instead of importing it again (spawned workers import it themselves)."""
    import webdataset.filters  # noqa: F401

    load_decoders()


def _worker_slot() -> tuple[int, int]:
    info = get_worker_info()
    return (0, 1) if info is None else (info.id, info.num_workers)


def _split_quota(total: int, weights: Sequence[int]) -> list[int]:
    """Split ``total`` into integers proportional to ``weights`` (largest remainder, ties to the lower index)."""
    weight_sum = sum(weights)
    if weight_sum == 0:
        return [0] * len(weights)
    exact = [total * w / weight_sum for w in weights]
    parts = [int(x) for x in exact]
    order = sorted(range(len(weights)), key=lambda i: (-(exact[i] - parts[i]), i))
    for i in order[: total - sum(parts)]:
        parts[i] += 1
    return parts


class _EpochState:
    """``epoch`` and ``skip_batches`` of a stream, kept in a two-element tensor that
    :class:`~scvc_lightning.data.loader.PairLoader` moves to shared memory: its DataLoader workers are persistent,
    so the copy of the stream in each worker reads the epoch the main process set before the iteration began."""

    _state: torch.Tensor

    def _init_state(self) -> None:
        self._state = torch.zeros(2, dtype=torch.int64)  # (epoch, skip_batches)

    def share_state(self) -> None:
        """Move the state to shared memory (before the workers start; fork and spawn alike see it then)."""
        self._state.share_memory_()

    @property
    def epoch(self) -> int:
        return int(self._state[0])

    @epoch.setter
    def epoch(self, value: int) -> None:
        self._state[0] = int(value)

    @property
    def skip_batches(self) -> int:
        return int(self._state[1])

    @skip_batches.setter
    def skip_batches(self, value: int) -> None:
        self._state[1] = int(value)


class PairTrainStream(_EpochState, IterableDataset):
    """Training batches of one rank: exactly ``num_batches`` collated batches per epoch (see the module doc).

    Args:
        index: the shard index; its ``"train"`` entries are streamed.
        rank, world_size: this process's place in DDP, passed explicitly so spawn-started workers are correct.
        batch_size: samples per batch (every batch is full).
        num_batches: batches this rank yields per epoch, summed over its DataLoader workers.
        shuffle_buffer: webdataset sample shuffle buffer per worker (0 or 1: no sample shuffle).
        seed: integer seed of the shard permutation, resampling and shuffle buffer (with the epoch).
        resample: draw shards with replacement per worker instead of a disjoint split over ranks and workers.
        on_corrupt: "strict" or "skip" (:mod:`~scvc_lightning.data.faults`).
        include_wrist: add the wrist-camera batch keys.
        rollout_keys, num_rollout_rows: with ``num_rollout_rows`` R > 0, every batch holds exactly R rows drawn from
            the samples named in ``rollout_keys`` (the single-view rollout rows) and ``batch_size - R`` from the
            others, each from its own seeded stream over the worker's shards (the rollout stream over every shard
            of the split that holds rollout rows when the worker's own hold none; rollouts are few and cycle).
    """

    def __init__(self, index: ShardIndex, *, rank: int, world_size: int, batch_size: int, num_batches: int,
                 shuffle_buffer: int = 256, seed: int = 0, resample: bool = False, on_corrupt: OnCorrupt = "strict",
                 include_wrist: bool = False, rollout_keys: frozenset[str] | None = None,
                 num_rollout_rows: int = 0) -> None:
        super().__init__()
        if not 0 <= rank < world_size:
            raise ValueError(f"rank must be in [0, world_size={world_size}), got {rank}")
        if num_batches < 1:
            raise ValueError(f"num_batches must be >= 1, got {num_batches}")
        self.entries = index.entries(schema.SPLIT_TRAIN)
        if not self.entries:
            raise ShardError(f"{index.root}: the index lists no 'train' shards; {REGENERATE_HINT}")
        if not resample and len(self.entries) < world_size:
            raise ShardError(f"{index.root}: {len(self.entries)} train shard(s) cannot be split disjointly over "
                             f"world_size={world_size} ranks; write at least {world_size} shards or set "
                             "resample=True")
        self.root = index.root
        self.rank, self.world_size = rank, world_size
        self.batch_size, self.num_batches = batch_size, num_batches
        self.shuffle_buffer, self.seed, self.resample = shuffle_buffer, seed, resample
        self.on_corrupt, self.include_wrist = on_corrupt, include_wrist
        if num_rollout_rows and not 0 < num_rollout_rows < batch_size:
            raise ValueError(f"num_rollout_rows must lie in (0, batch_size={batch_size}), got {num_rollout_rows}")
        if num_rollout_rows and not rollout_keys:
            raise ShardError(f"{index.root}: a rollout share per batch needs rollout rows, and the training split has "
                             "none; render rollout episodes (episodes.num_rollout in the render config)")
        self.rollout_keys = frozenset(rollout_keys or ())
        self.num_rollout_rows = int(num_rollout_rows)
        _import_before_fork()
        self._init_state()  # epoch, and batches of it already delivered before a resume: both set by PairLoader

    def __len__(self) -> int:
        return self.num_batches

    def rank_shards(self) -> list[dict]:
        """This rank's shards for the current epoch when not resampling (identical permutation on every rank)."""
        order = np.random.default_rng([self.seed, self.epoch]).permutation(len(self.entries))
        return [self.entries[i] for i in order[self.rank::self.world_size]]

    def worker_plan(self, worker: int, num_workers: int) -> tuple[list[dict], int]:
        """(shards, number of batches) of one DataLoader worker of this rank in the current epoch."""
        if self.resample:
            return self.entries, _split_quota(self.num_batches, [1] * num_workers)[worker]
        shards = self.rank_shards()
        per_worker = [shards[w::num_workers] for w in range(num_workers)]
        quotas = _split_quota(self.num_batches, [sum(e["num_samples"] for e in s) for s in per_worker])
        return per_worker[worker], quotas[worker]

    def _samples(self, shards: list[dict], rng: np.random.Generator, policy: FaultPolicy,
                 wanted: set[str] | frozenset[str] | None = None) -> Iterator[dict[str, Any]]:
        """An endless stream of decoded samples: seeded passes over ``shards``, or draws with replacement; only the
        ``wanted`` keys when given (the others are skipped before they are decoded).

        The shuffle buffer runs within one pass and drains at its end, so a sample never meets its own repeat
        in the buffer (which would happen when a worker's shards hold fewer samples than the buffer).
        """
        from webdataset.filters import shuffle

        num_pass = 0
        while True:
            if self.resample:
                chosen = [shards[int(i)] for i in rng.integers(len(shards), size=len(shards))]
            else:
                chosen = [shards[int(i)] for i in rng.permutation(len(shards))]
            one_pass: Iterator[dict[str, Any]] = (
                sample for entry in chosen for sample in iter_shard(self.root / entry["name"], entry, policy, wanted))
            if self.shuffle_buffer > 1:
                py_rng = random.Random(int(rng.integers(2 ** 63)))
                one_pass = shuffle(self.shuffle_buffer, initial=self.shuffle_buffer, rng=py_rng)(one_pass)
            num_good = 0
            for sample in one_pass:
                num_good += 1
                yield sample
            num_pass += 1
            if num_good == 0 and (not self.resample or num_pass >= 8):
                raise ShardError(f"no readable sample in {sorted(e['name'] for e in shards)} of {self.root} "
                                 f"after {num_pass} pass(es) (on_corrupt={self.on_corrupt!r}); {REGENERATE_HINT}")

    def resume_plan(self, num_workers: int) -> tuple[list[int], int]:
        """(batches each worker replays undelivered, rotation) to resume after ``skip_batches`` delivered batches.

        The DataLoader hands out batches round-robin over the workers that still have batches left (a worker
        whose quota is spent is passed over), so the first ``skip_batches`` batches came from the workers in that
        order. A new DataLoader starts its round at worker 0 while the interrupted one would continue at worker
        ``rotation``; so DataLoader worker ``w`` plays the stream of worker ``(w + rotation) % num_workers``.
        """
        quotas = [self.worker_plan(w, num_workers)[1] for w in range(num_workers)]
        if not 0 <= self.skip_batches <= sum(quotas):
            raise ValueError(f"skip_batches={self.skip_batches} is outside [0, {sum(quotas)}] batches per epoch")
        skips = [0] * num_workers
        remaining, worker = self.skip_batches, 0
        while remaining:
            if skips[worker] < quotas[worker]:
                skips[worker] += 1
                remaining -= 1
            worker = (worker + 1) % num_workers
        return skips, worker

    def __iter__(self) -> Iterator[dict[str, Any]]:
        slot, num_workers = _worker_slot()
        skips, rotation = self.resume_plan(num_workers) if self.skip_batches else ([0] * num_workers, 0)
        worker = (slot + rotation) % num_workers
        shards, num_batches = self.worker_plan(worker, num_workers)
        num_skip = skips[worker]
        if num_batches == num_skip:
            return
        rng = np.random.default_rng([self.seed, self.epoch, self.rank, worker])
        policy = FaultPolicy(self.on_corrupt)
        num_rollout = self.num_rollout_rows
        if num_rollout:
            demo_keys = {k for e in self.entries for k in e["keys"]} - self.rollout_keys
            own = [e for e in shards if self.rollout_keys.intersection(e["keys"])]
            rollout_shards = own or [e for e in self.entries if self.rollout_keys.intersection(e["keys"])]
            stream = self._samples(shards, rng, policy, demo_keys)
            rollouts = self._samples(rollout_shards, np.random.default_rng([self.seed, self.epoch, self.rank, worker,
                                                                            1]), policy, self.rollout_keys)
        else:
            stream = self._samples(shards, rng, policy)
        num_demo = self.batch_size - num_rollout
        # Resuming mid-epoch: replay the consumed part of the seeded stream(s) without collating it, so the shuffle
        # buffer and the rng reach exactly the state they had (faults met there are still reported).
        for _ in range(num_skip * num_demo):
            next(stream)
        for _ in range(num_skip * num_rollout):
            next(rollouts)
        for _ in range(num_batches - num_skip):
            samples = [next(stream) for _ in range(num_demo)] + [next(rollouts) for _ in range(num_rollout)]
            batch = collate_for_transport(samples, self.include_wrist)
            batch[SKIPPED_BATCH_KEY] = policy.take()
            yield batch


class PairHeldoutStream(_EpochState, IterableDataset):
    """Held-out batches of one rank: every held-out sample once per pass, in index order (see the module doc)."""

    def __init__(self, index: ShardIndex, *, rank: int, world_size: int, batch_size: int,
                 on_corrupt: OnCorrupt = "strict", include_wrist: bool = False) -> None:
        super().__init__()
        if not 0 <= rank < world_size:
            raise ValueError(f"rank must be in [0, world_size={world_size}), got {rank}")
        self.root = index.root
        self.entries = {e["name"]: e for e in index.entries(schema.SPLIT_HELDOUT)}
        items = [(e["name"], k) for e in index.entries(schema.SPLIT_HELDOUT) for k in e["keys"]]
        if not items:
            raise ShardError(f"{index.root}: the index lists no 'heldout' samples; {REGENERATE_HINT}")
        num_padded = -(-len(items) // world_size) * world_size
        rank_items = [items[i % len(items)] for i in range(num_padded)][rank::world_size]
        self.batches = [rank_items[i:i + batch_size] for i in range(0, len(rank_items), batch_size)]
        self.on_corrupt, self.include_wrist = on_corrupt, include_wrist
        _import_before_fork()
        self._init_state()

    def __len__(self) -> int:
        return len(self.batches)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        worker, num_workers = _worker_slot()
        # Worker w takes batches w, w + W, ...: the DataLoader's round-robin then keeps the index order.
        batches = self.batches[worker::num_workers]
        policy = FaultPolicy(self.on_corrupt)
        shard_names = list(dict.fromkeys(name for b in batches for name, _ in b))
        decoded: dict[tuple[str, str], dict[str, Any]] = {}
        done: set[str] = set()
        next_batch = 0
        for name in shard_names:
            wanted = {k for b in batches for n, k in b if n == name}
            for sample in iter_shard(self.root / name, self.entries[name], policy, wanted):
                decoded[(name, sample["key"])] = sample
            done.add(name)
            while next_batch < len(batches) and all(n in done for n, _ in batches[next_batch]):
                items = batches[next_batch]
                samples = [decoded[i] for i in items if i in decoded]
                if not samples:
                    raise ShardError(f"every sample of held-out batch {items} is unreadable "
                                     f"(on_corrupt='skip'); {REGENERATE_HINT}")
                batch = collate_for_transport(samples, self.include_wrist)
                batch[SKIPPED_BATCH_KEY] = policy.take()
                yield batch
                next_batch += 1
