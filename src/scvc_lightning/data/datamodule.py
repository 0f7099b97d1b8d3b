"""PairDataModule: stream same-state pair shards into the two-branch batches of :mod:`scvc_lightning.data.schema`.

Equal batches on every rank (DDP hangs at the epoch end otherwise; method-notes, "WebDataset facts"): every rank
produces exactly ``num_batches`` training batches per epoch, fixed from ``samples_per_epoch`` (all ranks
together; default: the number of training samples in the index) as
``num_batches = samples_per_epoch // world_size // batch_size``. Without resampling the shards are split
disjointly over ranks (an epoch-seeded permutation shared by all ranks, then every ``world_size``-th shard) and
within a rank over its DataLoader workers; a rank whose shards hold fewer samples than its quota starts another
seeded pass over its own shards, one with more stops at the quota (the rest is seen in later epochs, whose
permutations differ). With ``resample=True`` every worker draws shards with replacement. Either way each
worker's share of the quota is fixed before reading, so the count never depends on the data.

Rank and world size are passed into the datasets explicitly at ``setup`` (from the trainer), not read inside the
DataLoader workers: webdataset's ``split_by_node`` asks ``torch.distributed`` in the worker, which is right for
fork-started workers under ``ddp`` but sees world size 1 in spawn-started workers (``ddp_spawn``,
``worker_start_method="spawn"``), where every rank would read every shard.

Faults (``on_corrupt``): ``"strict"`` raises naming the shard and the sample; ``"skip"`` drops the sample and
records ``(key, shard, reason)``, collected in :attr:`PairDataModule.skipped_samples` and reported in one warning
at the end of each epoch. The tar reader misses two faults by itself, so each shard's sample count and keys are
compared with the index (a corrupted header in mid-shard ends the tar silently) and every sample is verified by
its checksum in :func:`~scvc_lightning.data.samples.decode_sample` (which also refuses members that would need
unpickling). Decoding happens only there, on raw bytes; webdataset contributes tar reading and the shuffle buffer.

Exact resume: :class:`PairLoader` is stateful (``state_dict`` / ``load_state_dict``: the epoch and the
batches delivered in it), which Lightning stores in the checkpoint and restores before the resumed run's first
``iter``; the resumed epoch replays the consumed part of every worker's seeded stream without delivering it, so
the batches after the checkpoint are the uninterrupted run's (docs/scaling.md, "Exact resume").

Held-out batches: the held-out samples (index order) are padded cyclically to a multiple of ``world_size``, as
``DistributedSampler`` does, and dealt round-robin, so every rank gets ``ceil(N / world_size)`` samples (with
one rank there is no padding) and every sample exactly once per validation pass, unshuffled.
"""

from __future__ import annotations

import logging
import random
import tarfile
import warnings
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Literal, Sequence

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from scvc_lightning.data import schema
from scvc_lightning.data.latent_shards import latent_batch, stored_latents
from scvc_lightning.data.samples import SampleError, decode_sample, load_decoders
from scvc_lightning.data.shards import (REGENERATE_HINT, ShardError, ShardIndex, iter_raw_samples, load_index,
                                        merge_stats, verify_shards)

log = logging.getLogger(__name__)

OnCorrupt = Literal["strict", "skip"]
SKIPPED_BATCH_KEY = "__skipped__"  # carries skip records from a worker to the main process; removed by the loader


class CorruptSampleError(ShardError):
    """A shard fault under ``on_corrupt="strict"``; the message names the shard, the sample and the fix."""


@dataclass(frozen=True)
class SkippedSample:
    """One sample dropped under ``on_corrupt="skip"``."""

    key: str
    shard: str
    reason: str


class SkippedSamplesWarning(UserWarning):
    """Emitted at the end of an epoch in which ``on_corrupt="skip"`` dropped samples."""


# ----------------------------------------------------------------------------------------------------------------
# Collation


def _views(name: str, samples: Sequence[dict[str, Any]], views: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """uint8 (B, V, 3, H, W) from each sample's (view 0, view 1) images (H, W, 3), written in place once."""
    shapes = {(len(pair), *(image.shape[2], image.shape[0], image.shape[1])) for pair in views for image in pair}
    if len(shapes) > 1:
        raise SampleError(f"samples {[s['key'] for s in samples]} disagree on the shape of {name}: "
                          f"{sorted(shapes)}; shards rendered with different settings cannot share a batch")
    out = np.empty((len(views), *shapes.pop()), dtype=np.uint8)
    for row, pair in enumerate(views):
        for view, image in enumerate(pair):
            out[row, view] = image.transpose(2, 0, 1)  # (H, W, 3) -> (3, H, W)
    return out


def collate_pairs(samples: Sequence[dict[str, Any]], include_wrist: bool = False) -> dict[str, Any]:
    """Stack decoded samples into the batch dict of :mod:`~scvc_lightning.data.schema`.

    View 0 is the nominal camera, view 1 the perturbed one; a rollout row gets a copy of its nominal view (and
    camera) in slot 1 and ``is_pair`` False. The wrist camera is fixed by a third-person move, so its one image
    fills both view slots.
    """
    return as_tensors(collate_arrays(samples, include_wrist))


def as_tensors(batch: dict[str, Any]) -> dict[str, Any]:
    """The batch with every numpy array as a tensor over the same memory (``torch.from_numpy``, no copy)."""
    return {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in batch.items()}


def collate_arrays(samples: Sequence[dict[str, Any]], include_wrist: bool = False) -> dict[str, Any]:
    """:func:`collate_pairs` with numpy arrays where the batch has tensors: the form a batch leaves a DataLoader
    worker in (see :class:`PairLoader`)."""
    if not samples:
        raise ValueError("collate_pairs needs at least one sample")
    current, future, wrist_current, wrist_future, cameras = [], [], [], [], []
    for s in samples:
        pair = s["meta"]["kind"] == schema.KIND_DEMO
        nominal_cam = s["meta"]["camera_nominal"]
        perturbed_cam = s["meta"]["camera_perturbed"] if pair else nominal_cam
        if len(nominal_cam) != len(schema.CAMERA_FIELDS) or len(perturbed_cam) != len(schema.CAMERA_FIELDS):
            raise SampleError(f"sample {s['key']}: cameras must list {schema.CAMERA_FIELDS}, got {nominal_cam} and "
                              f"{perturbed_cam}")
        cameras.append([nominal_cam, perturbed_cam])
        other = "perturbed" if pair else "nominal"
        current.append((s["nominal_current"], s[f"{other}_current"]))
        future.append((s["nominal_future"], s[f"{other}_future"]))
        if include_wrist:
            if "wrist_current" not in s:
                raise SampleError(f"sample {s['key']}: include_wrist=True but the sample has no wrist images; "
                                  "render the shards with the wrist camera or set include_wrist=False")
            wrist_current.append((s["wrist_current"],) * 2)
            wrist_future.append((s["wrist_future"],) * 2)

    def stack(name: str, arrays: list[np.ndarray]) -> np.ndarray:
        shapes = {a.shape for a in arrays}
        if len(shapes) > 1:
            raise SampleError(f"samples {[s['key'] for s in samples]} disagree on the shape of {name}: "
                              f"{sorted(shapes)}; shards rendered with different settings cannot share a batch")
        return np.stack(arrays)

    batch: dict[str, Any] = {
        schema.IMAGE_CURRENT: _views("image_current", samples, current),  # uint8 (B, V, 3, H, W)
        schema.IMAGE_FUTURE: _views("image_future", samples, future),
        schema.PROPRIO: stack("proprio", [s["proprio"] for s in samples]),  # (B, P)
        schema.PROPRIO_FUTURE: stack("proprio_future", [s["proprio_future"] for s in samples]),
        schema.ACTIONS: stack("actions", [s["actions"] for s in samples]),  # (B, K, A)
        schema.VALUE: stack("value", [s["value"] for s in samples]),  # (B, 1)
        schema.IS_PAIR: np.array([s["meta"]["kind"] == schema.KIND_DEMO for s in samples], dtype=np.bool_),
        schema.CAMERA: np.array(cameras, dtype=np.float32),  # (B, V, 5)
        schema.KEY: [s["key"] for s in samples],
        schema.TASK: [s["meta"]["task"] for s in samples],
        schema.LANGUAGE: [s["meta"]["language"] for s in samples],
        schema.EPISODE: np.array([int(s["meta"]["episode"]) for s in samples], dtype=np.int64),
        schema.TIMESTEP: np.array([int(s["meta"]["timestep"]) for s in samples], dtype=np.int64),
    }
    if include_wrist:
        batch[schema.WRIST_CURRENT] = _views("wrist_current", samples, wrist_current)
        batch[schema.WRIST_FUTURE] = _views("wrist_future", samples, wrist_future)
    batch.update(latent_batch(samples, include_wrist))  # the stored latents, if the shards have them
    return batch


# ----------------------------------------------------------------------------------------------------------------
# Reading one shard with the fault policy


class _FaultPolicy:
    """Applies ``on_corrupt`` to the faults of one worker and buffers skip records until the next batch."""

    def __init__(self, on_corrupt: OnCorrupt) -> None:
        self.on_corrupt = on_corrupt
        self.pending: list[tuple[str, str, str]] = []

    def fault(self, key: str, shard: Path, reason: str) -> None:
        if self.on_corrupt == "strict":
            raise CorruptSampleError(f"shard {shard}, sample {key}: {reason}. Fix: {REGENERATE_HINT}, or set "
                                     "on_corrupt='skip' to drop and report bad samples")
        self.pending.append((key, str(shard), reason))

    def take(self) -> list[tuple[str, str, str]]:
        records, self.pending = self.pending, []
        return records


def _iter_shard(path: Path, entry: dict, policy: _FaultPolicy, wanted: set[str] | None = None
                ) -> Iterator[dict[str, Any]]:
    """Decoded samples of one shard (only ``wanted`` keys when given); every fault goes through ``policy``.

    After the tar ends, the keys read are compared with the index entry: samples lost to truncation or to a
    corrupted header (which tarfile reads as the end of the archive) are faults too.
    """
    seen: set[str] = set()
    end_reason = None
    try:
        for raw in iter_raw_samples(path):
            key = raw["__key__"]
            seen.add(key)
            if wanted is not None and key not in wanted:
                continue
            try:
                yield decode_sample(raw)
            except SampleError as exc:
                policy.fault(key, path, str(exc))
    except (tarfile.TarError, EOFError, OSError) as exc:
        end_reason = f"the tar is unreadable after {len(seen)} sample(s) ({type(exc).__name__}: {exc})"
    except SampleError as exc:
        end_reason = f"the tar is malformed after {len(seen)} sample(s) ({exc})"
    lost = [k for k in entry["keys"] if k not in seen and (wanted is None or k in wanted)]
    if lost or end_reason:
        reason = end_reason or (f"the shard ended after {len(seen)} of {entry['num_samples']} indexed samples "
                                "(a corrupted tar header ends the archive silently)")
        for key in lost or ["<after the last sample read>"]:
            policy.fault(key, path, reason)


def _nonfinite_samples(path: Path, key: str) -> list[str]:
    """Keys of the samples of one shard whose vector ``key`` holds a NaN or inf (read only to explain a fault)."""
    found = []
    for raw in iter_raw_samples(path):
        try:
            sample = decode_sample(raw)
        except SampleError:
            continue
        if not np.isfinite(np.asarray(sample[key], dtype=np.float64)).all():
            found.append(sample["key"])
    return found


def _collate_for_transport(samples: Sequence[dict[str, Any]], include_wrist: bool) -> dict[str, Any]:
    """A collated batch as it should leave this process: numpy arrays inside a DataLoader worker, tensors in the
    main process. Tensors leave a worker through torch's shared memory, one new segment per tensor, which costs
    about 10 ms per image tensor on the sandboxed 2-core machines (docs/benchmarks.md); numpy arrays are pickled
    through the worker's pipe instead, and :class:`PairLoader` turns them into tensors without a copy."""
    batch = collate_arrays(samples, include_wrist)
    return batch if get_worker_info() is not None else as_tensors(batch)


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


# ----------------------------------------------------------------------------------------------------------------
# Datasets


class _EpochState:
    """``epoch`` and ``skip_batches`` of a stream, kept in a two-element tensor that :class:`PairLoader` moves to
    shared memory: its DataLoader workers are persistent, so the copy of the stream in each worker reads the
    epoch the main process set before the iteration began."""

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
        on_corrupt: "strict" or "skip" (module doc).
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

    def _samples(self, shards: list[dict], rng: np.random.Generator, policy: _FaultPolicy,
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
                sample for entry in chosen for sample in _iter_shard(self.root / entry["name"], entry, policy, wanted))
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
        policy = _FaultPolicy(self.on_corrupt)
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
            batch = _collate_for_transport(samples, self.include_wrist)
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
        policy = _FaultPolicy(self.on_corrupt)
        shard_names = list(dict.fromkeys(name for b in batches for name, _ in b))
        decoded: dict[tuple[str, str], dict[str, Any]] = {}
        done: set[str] = set()
        next_batch = 0
        for name in shard_names:
            wanted = {k for b in batches for n, k in b if n == name}
            for sample in _iter_shard(self.root / name, self.entries[name], policy, wanted):
                decoded[(name, sample["key"])] = sample
            done.add(name)
            while next_batch < len(batches) and all(n in done for n, _ in batches[next_batch]):
                items = batches[next_batch]
                samples = [decoded[i] for i in items if i in decoded]
                if not samples:
                    raise ShardError(f"every sample of held-out batch {items} is unreadable "
                                     f"(on_corrupt='skip'); {REGENERATE_HINT}")
                batch = _collate_for_transport(samples, self.include_wrist)
                batch[SKIPPED_BATCH_KEY] = policy.take()
                yield batch
                next_batch += 1


# ----------------------------------------------------------------------------------------------------------------
# Loader and DataModule


def _shutdown_workers(iterator: Any) -> None:
    shutdown = getattr(iterator, "_shutdown_workers", None)
    if shutdown is not None:
        shutdown()


def _as_is(batch: dict[str, Any]) -> dict[str, Any]:
    """The DataLoader's per-item ``collate_fn``: batches arrive collated, so nothing to do (module level: it must
    pickle for spawn-started workers)."""
    return batch


class PairLoader(DataLoader):
    """A stateful DataLoader over a pair stream: sets the epoch before its workers start, collects skip records
    and resumes a training epoch where a checkpoint left it.

    The batches arrive collated (``batch_size=None``). Skip records travel inside each batch from the worker
    process (fork or spawn alike) and are moved into ``skipped``; at the end of an epoch that dropped samples a
    :class:`SkippedSamplesWarning` lists every one of them.

    Exact resume: Lightning stores ``state_dict()`` of a training loader that has one in the checkpoint
    (``loops.fit_loop.state_dict.combined_loader``) and calls ``load_state_dict`` before the resumed run's first
    ``iter``. The state is the epoch and the number of batches handed out in it; a stream is a function of
    (seed, epoch, rank, worker), so the resumed epoch replays the consumed batches in its workers without
    delivering them and continues with the next one. Lightning fetches exactly one batch per training step when
    the loader has a length (no prefetch), so the count is the number of batches the training loop consumed.
    """

    def __init__(self, dataset: PairTrainStream | PairHeldoutStream, *, skipped: list[SkippedSample],
                 epoch_fn: Callable[[], int] | None = None, pin_memory: bool = False, **kwargs: Any) -> None:
        # Batches come collated (numpy arrays from a worker, see _collate_for_transport) and are made tensors
        # (and pinned) here in _collect, so the DataLoader itself neither converts nor pins. Workers persist
        # across epochs (starting them costs more than an epoch of the shipped shards takes to read); each
        # iteration's epoch reaches them through the stream's shared state.
        persistent = kwargs.get("num_workers", 0) > 0
        if persistent:
            dataset.share_state()
        super().__init__(dataset, batch_size=None, persistent_workers=persistent, collate_fn=_as_is, **kwargs)
        self.pin_batches = bool(pin_memory) and torch.cuda.is_available()
        self._workers_finalizer: weakref.finalize | None = None
        self.skipped = skipped
        self.epoch_fn = epoch_fn
        self._num_iters = 0
        self._num_delivered = 0  # batches handed out in the epoch of dataset.epoch
        self._resume_state: dict[str, int] | None = None
        self._own_epoch: int | None = None  # after a resume: the epoch the next iteration streams

    def _layout(self) -> dict[str, int]:
        """What decides the order of batches within an epoch; a resume must see the same values."""
        ds = self.dataset
        return {"num_workers": self.num_workers, "rank": ds.rank, "world_size": ds.world_size,
                "batch_size": ds.batch_size, "num_batches": ds.num_batches, "seed": ds.seed}

    def state_dict(self) -> dict[str, int]:
        """``{"epoch", "num_batches_delivered", **layout}``, plain ints (loads with ``weights_only=True``)."""
        if not isinstance(self.dataset, PairTrainStream):
            return {}
        return {"epoch": int(self.dataset.epoch), "num_batches_delivered": self._num_delivered, **self._layout()}

    def load_state_dict(self, state_dict: dict[str, int]) -> None:
        """Resume the stored epoch after its delivered batches at the next ``iter`` (only if that epoch is the
        one being started; a checkpoint from the end of an epoch starts the next epoch from its first batch)."""
        if not state_dict:
            return
        if not isinstance(self.dataset, PairTrainStream):
            raise TypeError("only a training loader (PairTrainStream) resumes mid-epoch")
        delivered = int(state_dict["num_batches_delivered"])
        complete = delivered >= int(state_dict["num_batches"])
        layout = self._layout()
        changed = {k: (state_dict.get(k), v) for k, v in layout.items() if state_dict.get(k) != v}
        if changed and 0 < delivered and not complete:
            details = ", ".join(f"{k}: checkpoint {old!r}, now {new!r}" for k, (old, new) in changed.items())
            raise ValueError(f"cannot resume the training stream mid-epoch: {details}. The batch order of an epoch "
                             "depends on these, so resume with the checkpoint's data settings (num_workers, "
                             "batch_size, seed, samples_per_epoch, devices), or from an end-of-epoch checkpoint")
        # A finished epoch stays finished under any layout: the resumed run continues with the next epoch.
        self._resume_state = {"epoch": int(state_dict["epoch"]), "num_batches_delivered": delivered,
                              "complete": int(complete)}

    def _next_epoch(self) -> tuple[int, int]:
        """(epoch to stream, batches of it already delivered) for the iteration that starts now."""
        outer = self.epoch_fn() if self.epoch_fn is not None else self._num_iters
        if self._resume_state is not None:
            epoch, delivered = self._resume_state["epoch"], self._resume_state["num_batches_delivered"]
            if self._resume_state["complete"]:
                delivered = len(self.dataset)
            complete = bool(self._resume_state["complete"])
            self._resume_state = None
            if outer > epoch and complete:  # the trainer has already moved past the finished epoch: the next one
                epoch, delivered = epoch + 1, 0
            # An unfinished epoch is continued even when the trainer counts a later one: a run stopped by
            # max_steps mid-epoch is checkpointed with its epoch marked done, and extending it (a larger max_steps,
            # --ckpt_path last.ckpt) must see the rest of that epoch, as the longer uninterrupted run did.
            # From here on the loader counts epochs itself. Lightning 2.6 resuming from a checkpoint taken on the
            # last batch of an epoch (every_n_train_steps dividing the epoch) first replays that finished epoch
            # empty and then reports current_epoch one too high; the data must continue with the next epoch.
            self._own_epoch = epoch + 1
            return epoch, delivered
        if self._own_epoch is not None:
            self._own_epoch += 1
            return self._own_epoch - 1, 0
        return outer, 0

    def __iter__(self) -> Iterator[dict[str, Any]]:
        # Set before the DataLoader (re)starts its workers' iteration: they read it from the shared state.
        epoch, skip = self._next_epoch()
        self._num_iters += 1
        self.dataset.epoch = epoch
        if isinstance(self.dataset, PairTrainStream):
            self.dataset.skip_batches = skip
        self._num_delivered = skip
        batches = super().__iter__()
        if self._iterator is not None and self._workers_finalizer is None:
            # The workers outlive the epoch, so they are shut down when this loader goes. torch does that in the
            # iterator's __del__, which a garbage-collected cycle (a Trainer holding its loaders) may call after
            # closing the queues' pipes; the shutdown then waits 5 s per worker for a signal that cannot arrive.
            # A weakref callback runs before any __del__ of the cycle, with the iterator intact.
            self._workers_finalizer = weakref.finalize(self, _shutdown_workers, self._iterator)
        return self._collect(batches)

    def _collect(self, batches: Iterator[dict[str, Any]]) -> Iterator[dict[str, Any]]:
        known = set(self.skipped)
        this_epoch: list[SkippedSample] = []
        for batch in batches:
            batch = as_tensors(batch)
            if self.pin_batches:
                batch = {k: v.pin_memory() if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
            for record in batch.pop(SKIPPED_BATCH_KEY, []):
                record = SkippedSample(*record)
                if record not in known:
                    known.add(record)
                    self.skipped.append(record)
                    this_epoch.append(record)
            self._num_delivered += 1
            yield batch
        if this_epoch:
            lines = "\n  ".join(f"key={r.key} shard={r.shard} reason={r.reason}" for r in this_epoch)
            message = f"on_corrupt='skip' dropped {len(this_epoch)} sample(s) this epoch:\n  {lines}"
            log.warning(message)
            warnings.warn(message, SkippedSamplesWarning, stacklevel=2)


class PairDataModule(L.LightningDataModule):
    """Same-state pair shards (``index.json`` + tars) as training and held-out batches.

    Args:
        shards: directory holding ``index.json`` and the shards (written by ``scvc render``).
        batch_size: training samples per batch and rank. Default 16 fits the reference transformer on one GPU.
        num_workers: DataLoader worker processes per rank (0: read in the main process).
        shuffle_buffer: per-worker sample shuffle buffer (webdataset ``shuffle``); 0 or 1 turns it off.
        samples_per_epoch: training samples per epoch over all ranks; None uses the number of training samples
            in the index. Each rank yields ``samples_per_epoch // world_size // batch_size`` batches.
        resample: draw training shards with replacement in every worker (webdataset's resampled-shards style)
            instead of splitting them disjointly over ranks and workers.
        on_corrupt: ``"strict"`` stops at the first bad sample naming shard and sample; ``"skip"`` drops bad
            samples and reports every one (``skipped_samples``, plus a warning at each epoch end).
        heldout_batch_size: held-out batch size; None uses ``batch_size``.
        seed: integer seed of shard order and sample shuffling (never ``shardshuffle=True``).
        pin_memory: pin batches for faster host-to-GPU copies.
        include_wrist: add the ``wrist_current`` / ``wrist_future`` keys (every sample must carry them).
        verify: check at ``setup``: ``"counts"`` (default) stats each shard against its indexed size, cheap;
            ``"full"`` also hashes every file and verifies every sample; ``"none"`` skips the check. Streaming
            always checks per-sample checksums and per-shard sample counts.
        worker_start_method: DataLoader multiprocessing context ("fork", "spawn", "forkserver"); None is the
            platform default. Both are correct here, because rank and world size are passed explicitly.
        rollout_fraction: the share of every training batch taken by single-view rollout rows (e.g. 0.5, the
            authors' recipe: half demo pairs, half rollouts), rounded to whole rows; None (default) keeps the
            shards' own mix (the shipped Lift shards: about 2% rollout rows). The rollout rows are those of kind
            ``rollout`` in the shards' ``manifest.jsonl``; they cycle when there are fewer than the batches use.
    """

    def __init__(
        self,
        shards: str = "shards",
        batch_size: int = 16,
        num_workers: int = 2,
        shuffle_buffer: int = 256,
        samples_per_epoch: int | None = None,
        resample: bool = False,
        on_corrupt: Literal["strict", "skip"] = "strict",
        heldout_batch_size: int | None = None,
        seed: int = 0,
        pin_memory: bool = False,
        include_wrist: bool = False,
        verify: Literal["counts", "full", "none"] = "counts",
        worker_start_method: Literal["fork", "spawn", "forkserver"] | None = None,
        rollout_fraction: float | None = None,
    ) -> None:
        super().__init__()
        checks = {"batch_size": batch_size >= 1, "num_workers": num_workers >= 0, "shuffle_buffer": shuffle_buffer >= 0,
                  "samples_per_epoch": samples_per_epoch is None or samples_per_epoch >= 1,
                  "heldout_batch_size": heldout_batch_size is None or heldout_batch_size >= 1}
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"PairDataModule: {name}={locals()[name]!r} is out of range "
                                 "(sizes >= 1, num_workers and shuffle_buffer >= 0)")
        if on_corrupt not in ("strict", "skip"):
            raise ValueError(f"PairDataModule: on_corrupt must be 'strict' or 'skip', got {on_corrupt!r}")
        if verify not in ("counts", "full", "none"):
            raise ValueError(f"PairDataModule: verify must be 'counts', 'full' or 'none', got {verify!r}")
        num_rollout = 0 if rollout_fraction is None else int(round(rollout_fraction * batch_size))
        if rollout_fraction is not None and not 0 < num_rollout < batch_size:
            raise ValueError(f"PairDataModule: rollout_fraction={rollout_fraction} of batch_size={batch_size} gives "
                             f"{num_rollout} rollout rows; use a fraction that leaves at least one row of each kind "
                             "(or null for the shards' own mix)")
        self.save_hyperparameters()
        self.shards = shards
        self.batch_size, self.num_workers, self.shuffle_buffer = batch_size, num_workers, shuffle_buffer
        self.samples_per_epoch, self.resample, self.on_corrupt = samples_per_epoch, resample, on_corrupt
        self.heldout_batch_size = heldout_batch_size or batch_size
        self.seed, self.pin_memory, self.include_wrist = seed, pin_memory, include_wrist
        self.verify, self.worker_start_method = verify, worker_start_method
        self.rollout_fraction, self.num_rollout_rows = rollout_fraction, num_rollout
        self.skipped_samples: list[SkippedSample] = []
        self._index: ShardIndex | None = None
        self._verified = False
        self._train: PairTrainStream | None = None
        self._heldout: PairHeldoutStream | None = None

    @property
    def index(self) -> ShardIndex:
        """The shard index (read on first use); a missing directory or index raises with the render command."""
        if self._index is None:
            self._index = load_index(Path(self.shards))
        return self._index

    def normalization_stats(self) -> dict[str, dict[str, np.ndarray]]:
        """min / max / mean / std per vector key over the training shards only (from the index).

        A NaN or inf in any training sample makes its shard's running sums non-finite; that is refused here,
        naming the shard, the key and the samples, because it would otherwise turn every batch's loss NaN."""
        entries = self.index.entries(schema.SPLIT_TRAIN)
        bad = [(e, key) for e in entries for key, s in e["stats"].items()
               if not all(np.isfinite(np.asarray(s[f], dtype=np.float64)).all() for f in ("min", "max", "sum"))]
        if bad:
            lines = [f"shard {self.index.path(e)}: {key!r} in samples {_nonfinite_samples(self.index.path(e), key)}"
                     for e, key in bad]
            raise ShardError("NaN/inf in training data (normalisation statistics would be non-finite):\n  "
                             + "\n  ".join(lines) + f"\nFix: {REGENERATE_HINT}, or remove the shard from the index")
        return merge_stats(entries)

    def training_summary(self, layout: Sequence[str] = ()) -> Any:
        """What these shards train a policy on (:class:`~scvc_lightning.checkpoints.TrainedOn`, from the shard
        directory's ``manifest.jsonl`` and ``render_config.json``); None for shards without them."""
        from scvc_lightning.checkpoints import training_summary

        return training_summary(Path(self.shards), layout)

    def stored_latents(self) -> dict | None:
        """Which codec made the latents stored in the shards (the index's ``latents`` record), or None."""
        return stored_latents(Path(self.shards))

    def _rank_and_world(self) -> tuple[int, int]:
        trainer = self.trainer
        if trainer is not None:
            return trainer.global_rank, trainer.world_size
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            return torch.distributed.get_rank(), torch.distributed.get_world_size()
        return 0, 1

    def _verify(self) -> None:
        if self._verified or self.verify == "none":
            return
        report = verify_shards(Path(self.shards), level=self.verify)
        if not report.ok:
            if self.on_corrupt == "strict":
                report.raise_if_failed()
            message = "; ".join(report.problems)
            log.warning("shard verification found problems; on_corrupt='skip' will drop the affected samples: %s",
                        message)
            warnings.warn(f"shard verification ({self.verify}): {message}", SkippedSamplesWarning, stacklevel=2)
        self._verified = True

    def train_num_batches(self, world_size: int) -> int:
        """Training batches per rank and epoch for ``world_size`` ranks."""
        total = self.samples_per_epoch if self.samples_per_epoch is not None else self.index.num_samples("train")
        num_batches = total // world_size // self.batch_size
        if num_batches < 1:
            raise ValueError(f"PairDataModule: samples_per_epoch={total} over world_size={world_size} ranks gives "
                             f"no full batch of batch_size={self.batch_size}; raise samples_per_epoch or lower "
                             "batch_size")
        return num_batches

    def rollout_keys(self) -> frozenset[str]:
        """The keys of the training split's single-view rollout rows, from the shards' ``manifest.jsonl``."""
        import json

        manifest = Path(self.shards) / "manifest.jsonl"
        if not manifest.is_file():
            raise ShardError(f"{manifest} is missing: rollout_fraction needs the shards' manifest (written by scvc "
                             "render) to tell rollout rows from demo pairs; render the shards with scvc render")
        keys = set()
        with open(manifest) as f:
            for line in f:
                if line.strip():
                    row = json.loads(line)
                    if row.get("kind") == schema.KIND_ROLLOUT and row.get("split", "train") == schema.SPLIT_TRAIN:
                        keys.add(row["key"])
        return frozenset(keys)

    def build_train_dataset(self, rank: int, world_size: int) -> PairTrainStream:
        return PairTrainStream(self.index, rank=rank, world_size=world_size, batch_size=self.batch_size,
                               num_batches=self.train_num_batches(world_size), shuffle_buffer=self.shuffle_buffer,
                               seed=self.seed, resample=self.resample, on_corrupt=self.on_corrupt,
                               include_wrist=self.include_wrist,
                               rollout_keys=self.rollout_keys() if self.num_rollout_rows else None,
                               num_rollout_rows=self.num_rollout_rows)

    def build_heldout_dataset(self, rank: int, world_size: int) -> PairHeldoutStream:
        return PairHeldoutStream(self.index, rank=rank, world_size=world_size, batch_size=self.heldout_batch_size,
                                 on_corrupt=self.on_corrupt, include_wrist=self.include_wrist)

    def setup(self, stage: str | None = None) -> None:
        self._verify()
        rank, world_size = self._rank_and_world()
        if stage in (None, "fit"):
            self._train = self.build_train_dataset(rank, world_size)
        if stage in (None, "fit", "validate", "test", "predict") and self.index.entries(schema.SPLIT_HELDOUT):
            self._heldout = self.build_heldout_dataset(rank, world_size)

    def _epoch(self) -> int:
        trainer = self.trainer
        return trainer.current_epoch if trainer is not None else 0

    def _loader(self, dataset: PairTrainStream | PairHeldoutStream, epoch_fn: Callable[[], int] | None
                ) -> PairLoader:
        context = self.worker_start_method if self.num_workers > 0 else None
        return PairLoader(dataset, skipped=self.skipped_samples, epoch_fn=epoch_fn, num_workers=self.num_workers,
                          pin_memory=self.pin_memory, multiprocessing_context=context)

    def train_dataloader(self) -> PairLoader:
        if self._train is None:
            self.setup("fit")
        assert self._train is not None
        return self._loader(self._train, self._epoch if self.trainer is not None else None)

    def val_dataloader(self) -> PairLoader | list:
        if self._heldout is None:
            if not self.index.entries(schema.SPLIT_HELDOUT):
                warnings.warn(f"{self.shards}: no held-out shards in the index, so there is no validation set",
                              UserWarning, stacklevel=2)
                return []
            self.setup("validate")
        assert self._heldout is not None
        return self._loader(self._heldout, None)

    def test_dataloader(self) -> PairLoader | list:
        """The held-out pairs (``scvc test`` reports the objective and guard on them)."""
        return self.val_dataloader()

    def predict_dataloader(self) -> PairLoader | list:
        """The held-out pairs (``scvc predict`` samples action chunks and future scenes for them)."""
        return self.val_dataloader()
