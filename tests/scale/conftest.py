"""Fixtures of the scale tests (helpers in ``scale_fixtures``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from scale_fixtures import write_shards


@pytest.fixture
def shard_dir(tmp_path: Path) -> Path:
    """Three uneven training shards (24 samples) and one held-out shard of 4 samples."""
    root = tmp_path / "shards"
    write_shards(root, [10, 8, 6])
    write_shards(root, [4], split="heldout", start=100)
    return root
