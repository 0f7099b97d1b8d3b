"""Helpers of the scale tests (imported as `scale_fixtures`; conftest module names collide across test dirs):
small real pair shards and a small SCVCModule that trains in milliseconds a step."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shard_factory import make_sample  # tests/data, on pytest's pythonpath (pyproject.toml)

from scvc_lightning.data.shards import update_index, write_shard_atomic

# 16 x 16 images through a factor-2 space-to-depth codec give 12 x 8 x 8 latent frames.
DENOISER_ARGS = {"num_frames": 7, "frame_channels": 12, "frame_height": 8, "frame_width": 8, "patch_size": 4,
                 "dim": 32, "depth": 1, "num_heads": 2}


def write_shards(shard_dir: Path, counts: list[int], split: str = "train", start: int = 0,
                 rollout_every: int = 4, seed: int = 0) -> list[dict]:
    """One shard per count, sample ``i`` keyed ``{split}{i:05d}``; every ``rollout_every``-th train row a rollout."""
    rng = np.random.default_rng(seed + start)
    entries, i = [], start
    for s, count in enumerate(counts):
        samples = []
        for _ in range(count):
            kind = "rollout" if (split == "train" and rollout_every and i % rollout_every == 3) else "demo"
            samples.append(make_sample(f"{split}{i:05d}", rng, split=split, kind=kind, episode=i // 4,
                                       timestep=i % 4))
            i += 1
        entry = write_shard_atomic(shard_dir / f"{split}-{start + s:04d}.tar", samples, split)
        update_index(shard_dir, entry)
        entries.append(entry)
    return entries


def small_module(**kwargs):
    from scvc_lightning.denoisers import ReferenceDenoiser
    from scvc_lightning.latents import SpaceToDepthCodec
    from scvc_lightning.module import SCVCModule

    return SCVCModule(denoiser=ReferenceDenoiser(**DENOISER_ARGS), codec=SpaceToDepthCodec(2), **kwargs)
