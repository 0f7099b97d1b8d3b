"""The recorded batch order of PairDataModule: which samples, in which batches, in which order, for fixed seeds.

``tests/data/stream_order.json`` holds, for every case in :data:`CASES`, the sample keys of every batch and a
sha256 of every batch's tensors, as the implementation of commit cecd296 (before the data-path speed-up of issue
14) produced them. ``test_stream_order.py`` replays the cases with the current code and compares. The shards are
rebuilt from integer draws only (``Generator.integers`` streams are stable across numpy versions), so the
recording does not depend on the machine.

Regenerate (only when the order is meant to change, and say so in the commit)::

    PYTHONPATH=src python tests/data/stream_order.py --out tests/data/stream_order.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tarfile
import tempfile
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import torch

from scvc_lightning.data import schema
from scvc_lightning.data.datamodule import PairDataModule
from scvc_lightning.data.loader import PairLoader
from scvc_lightning.data.samples import encode_sample
from scvc_lightning.data.shards import update_index, write_shard_atomic

TRAIN_COUNTS = [7, 5, 9, 4, 6]  # uneven on purpose: quotas, extra passes and rank splits all show
HELDOUT_COUNTS = [5, 4]
IMAGE_SIZE = 8
DAMAGED_KEY = "train00012"  # the payload-flip case drops this sample

# name -> settings. "dm": PairDataModule arguments; "rank"/"world_size"; "epochs": iterations of one loader;
# "resume": (epoch, batches delivered) loaded into a fresh loader before its first iteration; "split".
CASES: dict[str, dict[str, Any]] = {
    "in_process": {"dm": {"batch_size": 3, "num_workers": 0, "shuffle_buffer": 8, "seed": 0}, "epochs": 3},
    "two_workers": {"dm": {"batch_size": 3, "num_workers": 2, "shuffle_buffer": 8, "seed": 0}, "epochs": 2},
    "one_worker_no_shuffle": {"dm": {"batch_size": 5, "num_workers": 1, "shuffle_buffer": 0, "seed": 1},
                              "epochs": 2},
    "rank0_of_2": {"dm": {"batch_size": 2, "num_workers": 2, "shuffle_buffer": 4, "seed": 3,
                          "samples_per_epoch": 28}, "rank": 0, "world_size": 2, "epochs": 2},
    "rank1_of_2": {"dm": {"batch_size": 2, "num_workers": 2, "shuffle_buffer": 4, "seed": 3,
                          "samples_per_epoch": 28}, "rank": 1, "world_size": 2, "epochs": 2},
    "rank1_of_3_in_process": {"dm": {"batch_size": 2, "num_workers": 0, "shuffle_buffer": 6, "seed": 4},
                              "rank": 1, "world_size": 3, "epochs": 2},
    "resample": {"dm": {"batch_size": 4, "num_workers": 1, "shuffle_buffer": 5, "seed": 5, "resample": True,
                        "samples_per_epoch": 40}, "epochs": 2},
    "long_epoch_three_workers": {"dm": {"batch_size": 4, "num_workers": 3, "shuffle_buffer": 16, "seed": 6,
                                        "samples_per_epoch": 64}, "epochs": 1},
    "resume_in_process_mid_epoch": {"dm": {"batch_size": 3, "num_workers": 0, "shuffle_buffer": 8, "seed": 0},
                                    "resume": (1, 4), "epochs": 2},
    "resume_two_workers_mid_epoch": {"dm": {"batch_size": 3, "num_workers": 2, "shuffle_buffer": 8, "seed": 0},
                                     "resume": (1, 5), "epochs": 2},
    "resume_rank1_two_workers": {"dm": {"batch_size": 2, "num_workers": 2, "shuffle_buffer": 4, "seed": 3,
                                        "samples_per_epoch": 28}, "rank": 1, "world_size": 2, "resume": (0, 3),
                                 "epochs": 1},
    "skip_a_corrupted_sample": {"dm": {"batch_size": 3, "num_workers": 0, "shuffle_buffer": 8, "seed": 0,
                                       "on_corrupt": "skip"}, "damage": True, "epochs": 1},
    "heldout_two_workers": {"dm": {"heldout_batch_size": 4, "num_workers": 2}, "split": "heldout", "epochs": 1},
    "heldout_rank1_of_2": {"dm": {"heldout_batch_size": 3, "num_workers": 0}, "split": "heldout", "rank": 1,
                           "world_size": 2, "epochs": 1},
}


def write_order_shards(shard_dir: Path) -> None:
    """The recorded cases' shards: key ``{split}{i:05d}``, every fourth training row a rollout row."""
    rng = np.random.default_rng(2024)

    def image() -> np.ndarray:
        return rng.integers(0, 256, size=(IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)

    def vector(*shape: int) -> np.ndarray:
        return rng.integers(-1000, 1000, size=shape).astype(np.float32) / 250

    i = 0
    for split, counts in (("train", TRAIN_COUNTS), ("heldout", HELDOUT_COUNTS)):
        for s, count in enumerate(counts):
            samples = []
            for _ in range(count):
                demo = not (split == "train" and i % 4 == 3)
                meta = {"task": "Lift", "language": "lift the red cube", "episode": i // 4, "timestep": i % 4,
                        "kind": "demo" if demo else "rollout", "split": split,
                        "camera_nominal": list(schema.NOMINAL_CAMERA),
                        "camera_perturbed": [float(i), 0.0, 100.0, 0.0, 0.0] if demo else None}
                samples.append(encode_sample(
                    f"{split}{i:05d}", nominal_current=image(), nominal_future=image(),
                    perturbed_current=image() if demo else None, perturbed_future=image() if demo else None,
                    proprio=vector(8), proprio_future=vector(8), actions=vector(4, 7),
                    value=float(vector(1)[0]), meta=meta))
                i += 1
            update_index(shard_dir, write_shard_atomic(shard_dir / f"{split}-{s:04d}.tar", samples, split))


def damage_one_payload(shard_dir: Path) -> None:
    """Flip a byte of one sample's actions (its checksum then fails; index size and hash refreshed)."""
    name = "train-0002.tar"
    path = shard_dir / name
    with tarfile.open(path) as tar:
        member = next(m for m in tar.getmembers() if m.name == f"{DAMAGED_KEY}.actions.npy")
    data = bytearray(path.read_bytes())
    data[member.offset_data + member.size - 1] ^= 0x01
    path.write_bytes(bytes(data))
    index_path = shard_dir / "index.json"
    raw = json.loads(index_path.read_text())
    for entry in raw["shards"]:
        if entry["name"] == name:
            entry["num_bytes"] = len(data)
            entry["sha256"] = hashlib.sha256(data).hexdigest()
    index_path.write_text(json.dumps(raw))


def batch_digest(batch: dict[str, Any]) -> str:
    """sha256 over every entry of a collated batch (tensor dtype, shape and bytes; lists as JSON)."""
    h = hashlib.sha256()
    for name in sorted(batch):
        value = batch[name]
        h.update(name.encode())
        if isinstance(value, torch.Tensor):
            h.update(f"{value.dtype}{tuple(value.shape)}".encode())
            h.update(value.contiguous().numpy().tobytes())
        else:
            h.update(json.dumps(value).encode())
    return h.hexdigest()


def _loader(dm: PairDataModule, case: dict[str, Any]) -> PairLoader:
    rank, world_size = case.get("rank", 0), case.get("world_size", 1)
    if case.get("split") == "heldout":
        dataset = dm.build_heldout_dataset(rank, world_size)
    else:
        dataset = dm.build_train_dataset(rank, world_size)
    context = dm.worker_start_method if dm.num_workers > 0 else None
    return PairLoader(dataset, skipped=dm.skipped_samples, num_workers=dm.num_workers,
                      multiprocessing_context=context)


def run_case(shard_dir: Path, case: dict[str, Any]) -> list[dict[str, Any]]:
    """Every epoch of the case: ``[{"keys": [[...] per batch], "digests": [...]}]``."""
    import warnings

    dm = PairDataModule(str(shard_dir), **case["dm"])
    loader = _loader(dm, case)
    if "resume" in case:
        epoch, delivered = case["resume"]
        state = {"epoch": epoch, "num_batches_delivered": delivered, **loader._layout()}
        loader.load_state_dict(state)
    epochs = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the skip case warns at its epoch end
        for _ in range(case["epochs"]):
            batches = list(loader)
            epochs.append({"keys": [list(b[schema.KEY]) for b in batches],
                           "digests": [batch_digest(b) for b in batches]})
    return epochs


def record(names: Iterable[str] = CASES) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        clean, damaged = Path(tmp) / "clean", Path(tmp) / "damaged"
        write_order_shards(clean)
        write_order_shards(damaged)
        damage_one_payload(damaged)
        return {name: run_case(damaged if CASES[name].get("damage") else clean, CASES[name]) for name in names}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    args.out.write_text(json.dumps({"recorded_with": "scvc_lightning cecd296 (before issue 14)", "cases": record()},
                                   indent=1) + "\n")
    print(f"wrote {len(CASES)} cases to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
