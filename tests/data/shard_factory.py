"""Builders of small real pair shards (the package's own encoder and writer) and of deliberately damaged ones."""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from pathlib import Path
from typing import Callable

import numpy as np

from scvc_lightning.data import schema
from scvc_lightning.data.samples import encode_sample

IMAGE_SIZE = 16
NUM_PROPRIO = 8
CHUNK = 4  # K
ACTION_DIM = 7  # A


def make_sample(key: str, rng: np.random.Generator, *, split: str = "train", kind: str = "demo",
                wrist: bool = False, episode: int = 0, timestep: int = 0) -> dict[str, bytes]:
    """One synthetic sample with random 16x16 images and vectors; the camera carries the episode for checks."""

    def image() -> np.ndarray:
        return rng.integers(0, 256, size=(IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)

    demo = kind == schema.KIND_DEMO
    meta = {"task": f"task_{episode % 3}", "language": f"do task {episode % 3}", "episode": episode,
            "timestep": timestep, "kind": kind, "split": split,
            "camera_nominal": list(schema.NOMINAL_CAMERA),
            "camera_perturbed": [float(episode), -5.0, 95.0, 1.0, 2.0] if demo else None}
    return encode_sample(
        key,
        nominal_current=image(), nominal_future=image(),
        perturbed_current=image() if demo else None, perturbed_future=image() if demo else None,
        wrist_current=image() if wrist else None, wrist_future=image() if wrist else None,
        proprio=rng.normal(size=NUM_PROPRIO), proprio_future=rng.normal(size=NUM_PROPRIO),
        actions=rng.normal(size=(CHUNK, ACTION_DIM)), value=float(rng.uniform(-1, 1)), meta=meta)


def tar_members(path: Path) -> list[tarfile.TarInfo]:
    with tarfile.open(path) as tar:
        return tar.getmembers()


def rewrite_tar(path: Path, keep: Callable[[str], bool], extra: dict[str, bytes] | None = None) -> None:
    """Rewrite the shard with only the members ``keep`` accepts; each ``extra`` member goes right after the last
    member of its sample key, so it belongs to that sample."""
    with tarfile.open(path) as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar.getmembers() if keep(m.name)]
    for name, data in (extra or {}).items():
        info = tarfile.TarInfo(name)
        info.size = len(data)
        key = name.split(".", 1)[0]
        last = max(i for i, (m, _) in enumerate(members) if m.name.split(".", 1)[0] == key)
        members.insert(last + 1, (info, data))
    with tarfile.open(path, "w", format=tarfile.USTAR_FORMAT) as tar:
        for info, data in members:
            tar.addfile(info, io.BytesIO(data))


def refresh_index_entry(shard_dir: Path, name: str) -> None:
    """Make the index's byte size and sha256 match a deliberately damaged shard, so that only the fault under
    test (not the cheap size check) can reveal it."""
    index_path = shard_dir / "index.json"
    raw = json.loads(index_path.read_text())
    data = (shard_dir / name).read_bytes()
    for entry in raw["shards"]:
        if entry["name"] == name:
            entry["num_bytes"] = len(data)
            entry["sha256"] = hashlib.sha256(data).hexdigest()
    index_path.write_text(json.dumps(raw))
