"""Shard writing, the index, pooled statistics and verification, checked against numpy and the raw tar bytes."""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import tarfile
from pathlib import Path

import numpy as np
import pytest

from scvc_lightning.data.samples import SampleError, decode_sample
from scvc_lightning.data.shards import (INDEX_NAME, ShardError, iter_raw_samples, load_index, merge_stats,
                                        update_index, verify_shards, write_shard_atomic)
from shard_factory import ACTION_DIM, CHUNK, NUM_PROPRIO, make_sample, rewrite_tar, tar_members


def _samples(num: int, seed: int = 0, split: str = "train", prefix: str = "s") -> list[dict[str, bytes]]:
    rng = np.random.default_rng(seed)
    return [make_sample(f"{prefix}{i:03d}", rng, split=split, kind="rollout" if i % 3 == 2 else "demo",
                        episode=i) for i in range(num)]


def test_round_trip_bytes_and_entry(tmp_path: Path) -> None:
    samples = _samples(5)
    path = tmp_path / "train-0000.tar"
    entry = write_shard_atomic(path, samples, "train")
    assert entry["name"] == "train-0000.tar" and entry["split"] == "train" and entry["num_samples"] == 5
    assert entry["keys"] == [s["__key__"] for s in samples]
    data = path.read_bytes()
    assert entry["num_bytes"] == len(data) and entry["sha256"] == hashlib.sha256(data).hexdigest()
    read = list(iter_raw_samples(path))
    assert [r["__key__"] for r in read] == entry["keys"]
    for original, raw in zip(samples, read):
        assert {k: v for k, v in raw.items() if not k.startswith("__")} == {
            k: v for k, v in original.items() if not k.startswith("__")}
    # No temporary file is left next to the shard.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["train-0000.tar"]
    # Same samples, same bytes: the tar headers carry no time or owner.
    assert write_shard_atomic(tmp_path / "again.tar", samples, "train")["sha256"] == entry["sha256"]


def test_stats_match_numpy(tmp_path: Path) -> None:
    samples = _samples(6)
    entry = write_shard_atomic(tmp_path / "a.tar", samples, "train")
    decoded = [decode_sample(s) for s in samples]
    expected = {
        "proprio": np.stack([d["proprio"] for d in decoded]).astype(np.float64),
        "proprio_future": np.stack([d["proprio_future"] for d in decoded]).astype(np.float64),
        "actions": np.concatenate([d["actions"] for d in decoded]).astype(np.float64),  # (N K, A)
        "value": np.stack([d["value"] for d in decoded]).astype(np.float64),
    }
    assert set(entry["stats"]) == set(expected)
    for name, rows in expected.items():
        s = entry["stats"][name]
        assert s["count"] == rows.shape[0]
        np.testing.assert_allclose(s["min"], rows.min(0))
        np.testing.assert_allclose(s["max"], rows.max(0))
        np.testing.assert_allclose(s["sum"], rows.sum(0), rtol=1e-12)
        np.testing.assert_allclose(s["sumsq"], (rows ** 2).sum(0), rtol=1e-12)
    assert entry["stats"]["actions"]["count"] == 6 * CHUNK
    assert len(entry["stats"]["actions"]["sum"]) == ACTION_DIM and len(entry["stats"]["proprio"]["sum"]) == NUM_PROPRIO


def test_merge_stats_pools_shards_like_numpy(tmp_path: Path) -> None:
    first, second = _samples(4, seed=1, prefix="a"), _samples(7, seed=2, prefix="b")
    entries = [write_shard_atomic(tmp_path / "a.tar", first, "train"),
               write_shard_atomic(tmp_path / "b.tar", second, "train")]
    merged = merge_stats(entries)
    actions = np.concatenate([decode_sample(s)["actions"] for s in first + second]).astype(np.float64)
    np.testing.assert_allclose(merged["actions"]["mean"], actions.mean(0), rtol=1e-10)
    np.testing.assert_allclose(merged["actions"]["std"], actions.std(0), rtol=1e-8)
    np.testing.assert_allclose(merged["actions"]["min"], actions.min(0))
    np.testing.assert_allclose(merged["actions"]["max"], actions.max(0))
    values = np.array([decode_sample(s)["value"][0] for s in first + second], dtype=np.float64)
    np.testing.assert_allclose(merged["value"]["std"], [values.std()], rtol=1e-8)
    with pytest.raises(ShardError, match="at least one shard"):
        merge_stats([])


def test_existing_shard_and_bad_input_are_refused(tmp_path: Path) -> None:
    samples = _samples(2)
    path = tmp_path / "a.tar"
    write_shard_atomic(path, samples, "train")
    with pytest.raises(ShardError, match="already exists.*overwrite=True"):
        write_shard_atomic(path, samples, "train")
    replaced = write_shard_atomic(path, _samples(3, seed=5), "train", overwrite=True)
    assert replaced["num_samples"] == 3 and len(list(iter_raw_samples(path))) == 3
    with pytest.raises(SampleError, match="meta split 'train' differs"):
        write_shard_atomic(tmp_path / "b.tar", samples, "heldout")
    with pytest.raises(SampleError, match="appears twice"):
        write_shard_atomic(tmp_path / "c.tar", [samples[0], samples[0]], "train")
    with pytest.raises(ShardError, match="split must be one of"):
        write_shard_atomic(tmp_path / "d.tar", samples, "val")
    broken = dict(samples[0])
    broken["proprio.npy"] = broken["proprio.npy"][:-1] + b"\x00"
    with pytest.raises(SampleError, match="checksum mismatch"):
        write_shard_atomic(tmp_path / "e.tar", [broken], "train")
    assert not (tmp_path / "b.tar").exists() and not (tmp_path / "e.tar").exists()


def test_update_and_load_index(tmp_path: Path) -> None:
    a = write_shard_atomic(tmp_path / "b.tar", _samples(2, prefix="b"), "train")
    b = write_shard_atomic(tmp_path / "a.tar", _samples(3, split="heldout", prefix="a"), "heldout")
    update_index(tmp_path, a)
    update_index(tmp_path, b)
    update_index(tmp_path, a)  # re-indexing replaces, never duplicates
    index = load_index(tmp_path)
    raw = json.loads((tmp_path / INDEX_NAME).read_text())
    assert raw["schema_version"] == index.schema_version == 1
    assert [e["name"] for e in index.entries()] == ["a.tar", "b.tar"]
    assert index.num_samples("train") == 2 and index.num_samples("heldout") == 3 and index.num_samples() == 5
    with pytest.raises(ShardError, match="does not exist; write it"):
        update_index(tmp_path, {**a, "name": "ghost.tar"})


def test_missing_directory_and_index_name_the_render_command(tmp_path: Path) -> None:
    with pytest.raises(ShardError, match=r"nowhere does not exist.*scvc render --config configs/render.yaml"):
        load_index(tmp_path / "nowhere")
    with pytest.raises(ShardError, match=r"index.json is missing.*scvc render --config configs/render.yaml"):
        load_index(tmp_path)


def _index_worker(shard_dir: str, worker: int, num_shards: int) -> None:
    for s in range(num_shards):
        samples = _samples(1, seed=100 * worker + s, prefix=f"w{worker}x{s}x")
        update_index(Path(shard_dir), write_shard_atomic(Path(shard_dir) / f"w{worker}-{s}.tar", samples, "train"))


def test_concurrent_writers_keep_every_entry(tmp_path: Path) -> None:
    ctx = multiprocessing.get_context("fork")
    procs = [ctx.Process(target=_index_worker, args=(str(tmp_path), w, 6)) for w in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    names = [e["name"] for e in load_index(tmp_path).entries()]
    assert names == sorted(f"w{w}-{s}.tar" for w in range(3) for s in range(6))


def test_verify_levels(tmp_path: Path) -> None:
    for name, seed in (("a.tar", 0), ("b.tar", 1)):
        update_index(tmp_path, write_shard_atomic(tmp_path / name, _samples(4, seed=seed, prefix=name[0]), "train"))
    assert verify_shards(tmp_path, level="full").ok
    assert verify_shards(tmp_path, level="counts").num_samples == 8
    # Same size, one payload byte flipped: the cheap check passes, the full one names shard and sample.
    member = next(m for m in tar_members(tmp_path / "b.tar") if m.name == "b002.proprio.npy")
    data = bytearray((tmp_path / "b.tar").read_bytes())
    data[member.offset_data + member.size - 1] ^= 0xFF
    (tmp_path / "b.tar").write_bytes(bytes(data))
    assert verify_shards(tmp_path, level="counts").ok
    full = verify_shards(tmp_path, level="full")
    assert not full.ok and any("b.tar: sha256 differs" in p for p in full.problems)
    assert any("sample b002" in p and "checksum mismatch" in p for p in full.problems)
    with pytest.raises(ShardError, match="scvc render"):
        full.raise_if_failed()
    # A truncated shard fails the cheap size check already.
    (tmp_path / "a.tar").write_bytes((tmp_path / "a.tar").read_bytes()[:5000])
    counts = verify_shards(tmp_path, split="train", level="counts")
    assert any("a.tar: 5000 bytes on disk" in p for p in counts.problems)
    assert verify_shards(tmp_path, level="none").ok


def test_verify_full_counts_samples_against_the_index(tmp_path: Path) -> None:
    update_index(tmp_path, write_shard_atomic(tmp_path / "a.tar", _samples(4), "train"))
    rewrite_tar(tmp_path / "a.tar", keep=lambda name: not name.startswith("s001."))
    report = verify_shards(tmp_path, level="full")
    assert any("read 3 samples, index says 4; lost ['s001']" in p for p in report.problems)
    assert tarfile.is_tarfile(tmp_path / "a.tar")


def test_long_sample_names_round_trip_and_short_ones_keep_their_bytes(tmp_path: Path) -> None:
    """A LIBERO-length key (over ustar's 100 characters) is stored with a pax header and reads back through the
    package's reader and webdataset's; a shard of short names is byte for byte what ustar writes."""
    import io

    import webdataset as wds

    long_key = "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate-demo-e00000-t0000"
    assert len(long_key + ".nominal_current.png") > 100
    samples = [make_sample(long_key, np.random.default_rng(0))]
    path = tmp_path / "long-0000.tar"
    write_shard_atomic(path, samples, "train")
    assert [s["__key__"] for s in iter_raw_samples(path)] == [long_key]
    read = list(wds.WebDataset(str(path), shardshuffle=False))
    assert [s["__key__"] for s in read] == [long_key]
    assert read[0]["actions.npy"] == samples[0]["actions.npy"]
    # short names: the same bytes as a ustar writer (the format of every shard written before pax)
    short = _samples(3)
    write_shard_atomic(tmp_path / "short.tar", short, "train")
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for sample in short:
            for member in sorted(k for k in sample if not k.startswith("__")):
                info = tarfile.TarInfo(f"{sample['__key__']}.{member}")
                info.size, info.mtime, info.mode = len(sample[member]), 0, 0o644
                info.uname = info.gname = "scvc"
                tar.addfile(info, io.BytesIO(sample[member]))
    assert (tmp_path / "short.tar").read_bytes() == buf.getvalue()
