"""The data path delivers the same samples in the same batches in the same order as the recorded implementation.

``stream_order.json`` was written by ``stream_order.py`` with the implementation before the speed-up of issue 14
(commit cecd296): per case (workers, ranks, resampling, exact mid-epoch resume, a skipped corrupted sample,
held-out batches) the keys of every batch of every epoch and a sha256 of every batch's tensors. A change in
reading, decoding, shuffling, collation or worker hand-off that moves one sample or one byte fails here.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pytest

from stream_order import CASES, DAMAGED_KEY, damage_one_payload, run_case, write_order_shards

RECORDED = json.loads((Path(__file__).with_name("stream_order.json")).read_text())["cases"]


@pytest.fixture(scope="module")
def order_shards(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("order")
    clean, damaged = root / "clean", root / "damaged"
    write_order_shards(clean)
    write_order_shards(damaged)
    damage_one_payload(damaged)
    return {"clean": clean, "damaged": damaged}


def test_every_case_is_recorded() -> None:
    assert sorted(RECORDED) == sorted(CASES)


@pytest.mark.parametrize("name", sorted(CASES))
def test_batches_match_the_recorded_order(order_shards, name: str) -> None:
    case = CASES[name]
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*worker processes in total.*")  # 3 workers on 2 cores
        epochs = run_case(order_shards["damaged" if case.get("damage") else "clean"], case)
    recorded = RECORDED[name]
    assert len(epochs) == len(recorded)
    for number, (got, want) in enumerate(zip(epochs, recorded)):
        assert got["keys"] == want["keys"], f"{name}, epoch {number}: batch keys differ"
        assert got["digests"] == want["digests"], f"{name}, epoch {number}: batch contents differ"
    if case.get("damage"):
        assert DAMAGED_KEY not in {k for e in epochs for b in e["keys"] for k in b}
