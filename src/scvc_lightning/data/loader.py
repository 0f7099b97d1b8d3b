"""PairLoader: the stateful DataLoader over a pair stream (epoch, skip records, exact resume).

Exact resume: :class:`PairLoader` is stateful (``state_dict`` / ``load_state_dict``: the epoch and the batches
delivered in it), which Lightning stores in the checkpoint and restores before the resumed run's first ``iter``;
the resumed epoch replays the consumed part of every worker's seeded stream without delivering it, so the batches
after the checkpoint are the uninterrupted run's (docs/scaling.md, "Exact resume").
"""

from __future__ import annotations

import logging
import warnings
import weakref
from typing import Any, Callable, Iterator

import torch
from torch.utils.data import DataLoader

from scvc_lightning.data.collate import as_tensors
from scvc_lightning.data.faults import SKIPPED_BATCH_KEY, SkippedSample, SkippedSamplesWarning
from scvc_lightning.data.streams import PairHeldoutStream, PairTrainStream

log = logging.getLogger(__name__)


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

    ``transform``: applied in this (the main) process to every batch once it is made of tensors, before pinning;
    :class:`~scvc_lightning.data.text.TextEmbeddingAttacher` adds the instructions' text embeddings this way.
    """

    def __init__(self, dataset: PairTrainStream | PairHeldoutStream, *, skipped: list[SkippedSample],
                 epoch_fn: Callable[[], int] | None = None, pin_memory: bool = False,
                 transform: Callable[[dict[str, Any]], dict[str, Any]] | None = None, **kwargs: Any) -> None:
        # Batches come collated (numpy arrays from a worker, see collate.collate_for_transport) and are made
        # tensors (and pinned) here in _collect, so the DataLoader itself neither converts nor pins. Workers persist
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
        self.transform = transform  # applied to every tensor batch in this process (e.g. text embeddings)
        self._num_iters = 0
        self._num_delivered = 0  # batches handed out in the epoch of dataset.epoch
        self._resume_state: dict[str, int] | None = None
        self._own_epoch: int | None = None  # after a resume: the epoch the next iteration streams

    @property
    def worker_processes(self) -> list[Any]:
        """The worker processes of the current iteration (they persist across epochs); empty before the first
        ``iter`` and with ``num_workers=0``. For measurements that count the workers' CPU time."""
        return list(getattr(self._iterator, "_workers", None) or [])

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
            if self.transform is not None:
                batch = self.transform(batch)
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
