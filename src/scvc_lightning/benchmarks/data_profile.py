"""Where a sample's time goes in PairDataModule: each stage with the reference reader and with the fast path.

Usage: ``python -m scvc_lightning.benchmarks.data_profile [--shards shards] [--repeats 3]``. Runs every stage over all training
samples of the shards in this process (best of ``--repeats``) and prints microseconds per sample, for the readers
of scvc_lightning before issue 14 (webdataset's tarfile reader, Pillow, ``np.load``, three-copy collation, torch
tensors out of a worker) and the ones it has now (plain-ustar reader, OpenCV, cached ``.npy`` headers, one-copy
collation, numpy arrays out of a worker). Both sides of a stage produce the same bytes (tests/data/test_fast_path.py).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import time
from multiprocessing.reduction import ForkingPickler
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.multiprocessing  # noqa: F401  (registers torch's shared-memory reductions, as a DataLoader worker has)

from scvc_lightning.data import schema
from scvc_lightning.data.collate import as_tensors, collate_arrays
from scvc_lightning.data.samples import decode_npy, decode_png, decode_png_reference, decode_sample, member_checksum
from scvc_lightning.data.shards import iter_raw_samples, load_index, reference_tar_members, tar_members


def _best(fn: Callable[[], Any], repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def _old_collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """The image stacking before issue 14: transpose each image, stack per sample, stack per batch (3 copies)."""
    def chw(image: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(image.transpose(2, 0, 1))

    batch = as_tensors(collate_arrays(samples))
    for key, name in ((schema.IMAGE_CURRENT, "current"), (schema.IMAGE_FUTURE, "future")):
        views = []
        for s in samples:
            other = "perturbed" if s["meta"]["kind"] == schema.KIND_DEMO else "nominal"
            views.append(np.stack([chw(s[f"nominal_{name}"]), chw(s[f"{other}_{name}"])]))
        batch[key] = torch.from_numpy(np.stack(views))
    return batch


def profile(shard_dir: Path, repeats: int, batch_size: int = 16) -> list[tuple[str, float, float]]:
    """(stage, reference us/sample, fast us/sample) for every stage."""
    paths = [load_index(shard_dir).path(e) for e in load_index(shard_dir).entries("train")]
    raws = [raw for path in paths for raw in iter_raw_samples(path)]
    n = len(raws)
    pngs = [v for r in raws for k, v in r.items() if k.endswith(".png")]
    npys = [v for r in raws for k, v in r.items() if k.endswith(".npy")]
    members = [{k: v for k, v in r.items() if not k.startswith("__")} for r in raws]
    decoded = [decode_sample(r) for r in raws]
    groups = [decoded[i:i + batch_size] for i in range(0, n - batch_size + 1, batch_size)]
    per_batch = len(groups) * batch_size

    def us(seconds: float, count: int = n) -> float:
        return 1e6 * seconds / count

    batches = [collate_arrays(g) for g in groups]

    def fresh(batch: dict[str, Any]) -> dict[str, Any]:
        return {k: v.copy() if isinstance(v, np.ndarray) else v for k, v in batch.items()}

    def share_tensors() -> None:  # what a DataLoader worker's queue does with a batch of (new) tensors
        for b in batches:
            ForkingPickler.dumps(as_tensors(fresh(b)))

    def pickle_arrays() -> None:  # and with the same batch as numpy arrays
        for b in batches:
            ForkingPickler.dumps(fresh(b))

    stages = [
        ("tar members (10 per demo sample)", lambda: [m for p in paths for m in reference_tar_members(p)],
         lambda: [m for p in paths for m in tar_members(p)], n),
        ("checksum (sha256 over members)", lambda: [member_checksum(m) for m in members], None, n),
        ("PNG decode (4 per demo sample)", lambda: [decode_png_reference(b) for b in pngs],
         lambda: [decode_png(b) for b in pngs], n),
        (".npy decode (4 per sample)", lambda: [np.load(io.BytesIO(b), allow_pickle=False) for b in npys],
         lambda: [decode_npy(b) for b in npys], n),
        ("meta.json", lambda: [json.loads(m[schema.META_JSON]) for m in members], None, n),
        ("collation", lambda: [_old_collate(g) for g in groups], lambda: [collate_arrays(g) for g in groups],
         per_batch),
        ("worker hand-off of a batch", share_tensors, pickle_arrays, per_batch),
    ]
    rows = []
    for name, reference, fast, count in stages:
        ref = us(_best(reference, repeats), count)
        rows.append((name, ref, ref if fast is None else us(_best(fast, repeats), count)))
    return rows


def report(argv: list[str] | None = None) -> str:
    """Parse ``argv`` (``python -m scvc_lightning.benchmarks.data_profile --help``), measure, and return the report this
    script prints."""
    out: list[str] = []
    parser = argparse.ArgumentParser(prog="data_profile", description=__doc__.splitlines()[0])
    parser.add_argument("--shards", type=Path, default=Path("shards"))
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = profile(args.shards, args.repeats)
    load = os.getloadavg()
    out.append(f"us per sample, one process, best of {args.repeats}, {args.shards} "
               f"(load {load[0]:.2f} / {load[1]:.2f})")
    out.append("| stage | before issue 14 | now |\n|---|---:|---:|")
    for name, ref, fast in rows:
        out.append(f"| {name} | {ref:.0f} | {fast:.0f} |")
    out.append(f"| total | {sum(r for _, r, _ in rows):.0f} | {sum(f for _, _, f in rows):.0f} |")
    return "\n".join(out)


if __name__ == "__main__":
    print(report())
