"""The fault policy of the pair streams (``on_corrupt``) and reading one shard under it.

``"strict"`` raises naming the shard and the sample; ``"skip"`` drops the sample and records ``(key, shard,
reason)``, collected in :attr:`~scvc_lightning.data.datamodule.PairDataModule.skipped_samples` and reported in one
warning at the end of each epoch. The tar reader misses two faults by itself, so each shard's sample count and keys
are compared with the index (a corrupted header in mid-shard ends the tar silently) and every sample is verified by
its checksum in :func:`~scvc_lightning.data.samples.decode_sample` (which also refuses members that would need
unpickling). Decoding happens only there, on raw bytes. docs/faults.md lists every fault and the test that holds it.
"""

from __future__ import annotations

import tarfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Literal

import numpy as np

from scvc_lightning.data.samples import SampleError, decode_sample
from scvc_lightning.data.shards import REGENERATE_HINT, ShardError, iter_raw_samples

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


class FaultPolicy:
    """Applies ``on_corrupt`` to the faults of one worker and buffers skip records until the next batch."""

    def __init__(self, on_corrupt: OnCorrupt) -> None:
        self.on_corrupt = on_corrupt
        self.pending: list[tuple[str, str, str]] = []

    def fault(self, key: str, shard: Path, reason: str) -> None:
        """Raise :class:`CorruptSampleError` under ``"strict"``; record ``(key, shard, reason)`` under ``"skip"``."""
        if self.on_corrupt == "strict":
            raise CorruptSampleError(f"shard {shard}, sample {key}: {reason}. Fix: {REGENERATE_HINT}, or set "
                                     "on_corrupt='skip' to drop and report bad samples")
        self.pending.append((key, str(shard), reason))

    def take(self) -> list[tuple[str, str, str]]:
        """The records since the last call (they ride in the next batch under :data:`SKIPPED_BATCH_KEY`)."""
        records, self.pending = self.pending, []
        return records


def iter_shard(path: Path, entry: dict, policy: FaultPolicy, wanted: set[str] | None = None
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


def nonfinite_samples(path: Path, key: str) -> list[str]:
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
