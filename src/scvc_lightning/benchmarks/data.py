"""Samples/s of PairDataModule (verify, decode, shuffle, collate) against raw tar reading of the same shards.

The data rows of ``scvc bench`` (:func:`bench_data`), and alone:

    python -m scvc_lightning.benchmarks.data [--shards DIR] [--num-shards 4] [--samples-per-shard 256] \
        [--image-size 128] [--batch-size 16] [--num-workers 2] [--repeats 3]

Without ``--shards`` it writes synthetic
pair shards (smooth images with noise, so the PNGs compress like renders rather than like white noise) into a
temporary directory. Prints the best of ``--repeats`` epochs for both readers and their ratio; the raw reader
only walks the tar and touches every member's bytes, so the ratio is the price of decoding and verification.
"""

from __future__ import annotations

import argparse
import os
import resource
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from scvc_lightning.benchmarks.common import GOAL_DATA_OVER_CONSUMPTION, GOAL_DATA_OVER_RAW, Row
from scvc_lightning.data import schema
from scvc_lightning.data.datamodule import PairDataModule
from scvc_lightning.data.loader import PairLoader
from scvc_lightning.data.samples import encode_sample
from scvc_lightning.data.shards import load_index, update_index, write_shard_atomic


def _image(rng: np.random.Generator, size: int) -> np.ndarray:
    coarse = rng.integers(0, 256, size=(8, 8, 3)).astype(np.float32)
    smooth = np.kron(coarse, np.ones((size // 8, size // 8, 1), dtype=np.float32))  # blocky scene
    return np.clip(smooth + rng.normal(0.0, 4.0, size=smooth.shape), 0, 255).astype(np.uint8)


def write_synthetic_shards(shard_dir: Path, num_shards: int, samples_per_shard: int, image_size: int) -> None:
    rng = np.random.default_rng(0)
    for s in range(num_shards):
        samples = []
        for i in range(samples_per_shard):
            n = s * samples_per_shard + i
            meta = {"task": "lift", "language": "lift the cube", "episode": n // 50, "timestep": n % 50,
                    "kind": schema.KIND_DEMO, "split": schema.SPLIT_TRAIN,
                    "camera_nominal": list(schema.NOMINAL_CAMERA), "camera_perturbed": [10.0, 5.0, 100.0, 0.0, 0.0]}
            samples.append(encode_sample(
                f"s{n:07d}", nominal_current=_image(rng, image_size), nominal_future=_image(rng, image_size),
                perturbed_current=_image(rng, image_size), perturbed_future=_image(rng, image_size),
                proprio=rng.normal(size=8), proprio_future=rng.normal(size=8), actions=rng.normal(size=(16, 7)),
                value=0.5, meta=meta))
        update_index(shard_dir, write_shard_atomic(shard_dir / f"train-{s:04d}.tar", samples, "train"))


def raw_tar_epoch(shard_dir: Path) -> int:
    """Read every member of every training shard with tarfile; returns the number of samples."""
    num_samples = 0
    for entry in load_index(shard_dir).entries("train"):
        with tarfile.open(shard_dir / entry["name"], mode="r|") as tar:
            for member in tar:
                data = tar.extractfile(member).read()
                num_samples += member.name.endswith(schema.CHECKSUM_TXT) and len(data) > 0
    return num_samples


def datamodule_epoch(loader) -> int:
    return sum(len(batch[schema.KEY]) for batch in loader)


def _process_cpu(pid: int) -> float:
    """User + system CPU seconds of a live process (Linux ``/proc``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def cpu_per_sample(run, loader: PairLoader | None = None) -> float | None:
    """CPU microseconds per sample of one ``run()``: this process, the loader's persistent workers and any
    worker processes that ended in it; a figure the load of a shared machine inflates far less than the
    wall-clock rate."""
    workers = loader.worker_processes if loader is not None else []
    try:
        before = [_process_cpu(w.pid) for w in workers]
    except OSError:
        return None
    start, children = time.process_time(), _children_cpu()
    count = run()
    cpu = time.process_time() - start + _children_cpu() - children
    cpu += sum(_process_cpu(w.pid) - b for w, b in zip(workers, before))
    return 1e6 * cpu / count


def best_rate(run, repeats: int) -> tuple[float, int]:
    best = 0.0
    count = 0
    for _ in range(repeats):
        start = time.perf_counter()
        count = run()
        best = max(best, count / (time.perf_counter() - start))
    return best, count


def _best_rate(run: Callable[[], int], repeats: int) -> float:
    best = 0.0
    for _ in range(repeats):
        start = time.perf_counter()
        count = run()
        best = max(best, count / (time.perf_counter() - start))
    return best


def bench_data(shards: Path | None, batch_size: int, num_workers: int, repeats: int,
               method_step_s: float | None) -> list[Row]:
    figure = "PairDataModule samples/s"
    with tempfile.TemporaryDirectory() as tmp:
        source = "shipped shards"
        if shards is None or not (shards / "index.json").is_file():
            shards = Path(tmp) / "shards"
            write_synthetic_shards(shards, 4, 128, 64)
            source = "synthetic 64x64 shards"
        raw = _best_rate(lambda: raw_tar_epoch(shards), repeats + 1)
        dm = PairDataModule(str(shards), batch_size=batch_size, num_workers=num_workers)
        dm.setup("fit")
        loader = dm.train_dataloader()
        first = _best_rate(lambda: datamodule_epoch(loader), 1)  # starts the (persistent) workers
        rate = _best_rate(lambda: datamodule_epoch(loader), repeats + 1)
        num = dm.index.num_samples("train")
    raw_ok = rate / raw >= GOAL_DATA_OVER_RAW
    rows = [Row(f"{figure} / raw tar reading", f"{rate:.0f} samples/s", f"{raw:.0f} samples/s", f"{rate / raw:.3f}",
                f">= {GOAL_DATA_OVER_RAW}", f"{source} ({num} train samples), batch {batch_size}, {num_workers} "
                f"workers, best of {repeats + 1} epochs after the first ({first:.0f} samples/s with the workers' "
                "start); raw = one process's tarfile walk touching every member" + ("" if raw_ok else "; GOAL MISSED"))]
    if method_step_s is not None:
        consumption = batch_size / method_step_s
        ok = rate / consumption >= GOAL_DATA_OVER_CONSUMPTION
        rows.append(Row(f"{figure} / training consumption", f"{rate:.0f} samples/s", f"{consumption:.0f} samples/s",
                        f"{rate / consumption:.1f}", f">= {GOAL_DATA_OVER_CONSUMPTION:g}",
                        "consumption = batch / method step time (row 1)" + ("" if ok else "; GOAL MISSED")))
    return rows


def report(argv: list[str] | None = None) -> str:
    """Parse ``argv`` (``python -m scvc_lightning.benchmarks.data --help``), measure, and return the report this
    script prints."""
    out: list[str] = []
    parser = argparse.ArgumentParser(prog="python -m scvc_lightning.benchmarks.data",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--shards", type=Path, default=None, help="existing shard dir (default: synthetic shards)")
    parser.add_argument("--num-shards", type=int, default=4)
    parser.add_argument("--samples-per-shard", type=int, default=256)
    parser.add_argument("--image-size", type=int, default=128, help="synthetic image side in pixels")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--num-workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3, help="timed epochs per reader; the best is reported")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.num_shards < 1 or args.samples_per_shard < 1:
        parser.error("--repeats, --num-shards and --samples-per-shard must be >= 1")

    with tempfile.TemporaryDirectory() as tmp:
        shard_dir = args.shards
        if shard_dir is None:
            shard_dir = Path(tmp) / "shards"
            write_synthetic_shards(shard_dir, args.num_shards, args.samples_per_shard, args.image_size)
        num_bytes = sum(e["num_bytes"] for e in load_index(shard_dir).entries("train"))
        raw_rate, raw_count = best_rate(lambda: raw_tar_epoch(shard_dir), args.repeats)
        dm = PairDataModule(str(shard_dir), batch_size=args.batch_size, num_workers=args.num_workers)
        dm.setup("fit")
        loader = dm.train_dataloader()
        dm_rate, dm_count = best_rate(lambda: datamodule_epoch(loader), args.repeats)
        raw_cpu = cpu_per_sample(lambda: raw_tar_epoch(shard_dir))
        dm_cpu = cpu_per_sample(lambda: datamodule_epoch(loader), loader)
    out.append(f"shards: {raw_count} samples, {num_bytes / 2 ** 20:.1f} MiB, "
               f"{num_bytes / raw_count / 1024:.1f} KiB/sample")
    out.append(f"raw tar reading:  {raw_rate:9.0f} samples/s")
    out.append(f"PairDataModule:   {dm_rate:9.0f} samples/s  ({dm_count} samples/epoch, batch {args.batch_size}, "
               f"{args.num_workers} workers)")
    out.append(f"ratio (PairDataModule / raw): {dm_rate / raw_rate:.3f}")
    if raw_cpu is not None and dm_cpu is not None:
        out.append(f"CPU per sample: raw {raw_cpu:.0f} us (one process), PairDataModule {dm_cpu:.0f} us (main "
                   f"process and workers); on {args.num_workers or 1} idle core(s) for the workers that bounds the "
                   f"ratio at {max(1, args.num_workers) * raw_cpu / dm_cpu:.2f}  (load {os.getloadavg()[0]:.2f})")
    return "\n".join(out)


if __name__ == "__main__":
    print(report())
