"""The ``make_shards`` fixture: small real pair shards in ``tmp_path`` (helpers in ``shard_factory``)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from scvc_lightning.data.shards import update_index, write_shard_atomic
from shard_factory import make_sample

ShardFactory = Callable[..., list[dict]]


@pytest.fixture
def make_shards(tmp_path: Path) -> ShardFactory:
    """``make_shards(counts, split=..., start=0)`` writes one shard per count into ``tmp_path / "shards"``.

    Sample ``i`` of the whole call has key ``{split}{i:05d}``, episode ``i // 4`` and timestep ``i % 4``; every
    fourth sample of a train call is a rollout row. Returns the list of index entries.
    """
    shard_dir = tmp_path / "shards"

    def factory(counts: list[int], split: str = "train", start: int = 0, seed: int = 0,
                wrist: bool = False, rollout_every: int = 4) -> list[dict]:
        rng = np.random.default_rng(seed + start)
        entries = []
        i = start
        for s, count in enumerate(counts):
            samples = []
            for _ in range(count):
                kind = "rollout" if (split == "train" and rollout_every and i % rollout_every == 3) else "demo"
                samples.append(make_sample(f"{split}{i:05d}", rng, split=split, kind=kind, wrist=wrist,
                                           episode=i // 4, timestep=i % 4))
                i += 1
            entry = write_shard_atomic(shard_dir / f"{split}-{start + s:04d}.tar", samples, split)
            update_index(shard_dir, entry)
            entries.append(entry)
        return entries

    factory.shard_dir = shard_dir  # type: ignore[attr-defined]
    return factory
