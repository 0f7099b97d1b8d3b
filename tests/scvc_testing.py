"""Synthetic pair batches and statistics for unit tests, and the one rule for tests of an optional extra
(imported as `scvc_testing`; conftest names collide)."""

from __future__ import annotations

import importlib
import os
from types import ModuleType
from typing import NoReturn

import pytest
import torch

CI_ENV = "CI"  # set (non-empty) by .ci/run, and by most CI services: every extra is installed there


def missing_extra(extra: str, detail: str) -> NoReturn:
    """Skip the calling test (or module) for a missing ``extra``, naming it and its install command; under ``CI``
    fail instead, since CI installs every extra (``.ci/run``) and a skip there would hide a broken install."""
    message = f'needs the {extra} extra, pip install -e ".[{extra}]" ({detail})'
    if os.environ.get(CI_ENV):
        pytest.fail(f"{CI_ENV} is set and CI installs every extra, but this test {message}", pytrace=False)
    pytest.skip(message, allow_module_level=True)


def require_extra(module: str, extra: str) -> ModuleType:
    """``import module`` (a module of ``extra``), or :func:`missing_extra` when it cannot be imported."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        missing_extra(extra, f"import {module}: {exc}")


def make_batch(batch_size: int = 6, num_rollout: int = 2, image_size: int = 16, seed: int = 0, wrist: bool = False):
    """A synthetic pair batch in the collated schema (data/schema.py)."""
    from scvc_lightning.data import schema as S

    g = torch.Generator().manual_seed(seed)
    b = batch_size

    def images():
        return torch.randint(0, 256, (b, 2, 3, image_size, image_size), dtype=torch.uint8, generator=g)

    is_pair = torch.tensor([True] * (b - num_rollout) + [False] * num_rollout)
    batch = {
        S.IMAGE_CURRENT: images(), S.IMAGE_FUTURE: images(),
        S.PROPRIO: torch.randn(b, 8, generator=g), S.PROPRIO_FUTURE: torch.randn(b, 8, generator=g),
        S.ACTIONS: torch.randn(b, 16, 7, generator=g), S.VALUE: torch.rand(b, 1, generator=g) * 2 - 1,
        S.IS_PAIR: is_pair, S.CAMERA: torch.randn(b, 2, 5, generator=g),
        S.KEY: [f"sample{i}" for i in range(b)], S.LANGUAGE: ["lift the red cube"] * b,
    }
    for key in (S.IMAGE_CURRENT, S.IMAGE_FUTURE):  # rollout rows carry the nominal view in both slots
        batch[key][~is_pair, 1] = batch[key][~is_pair, 0]
    if wrist:
        batch[S.WRIST_CURRENT] = images()
        batch[S.WRIST_FUTURE] = images()
        batch[S.WRIST_CURRENT][:, 1] = batch[S.WRIST_CURRENT][:, 0]
        batch[S.WRIST_FUTURE][:, 1] = batch[S.WRIST_FUTURE][:, 0]
    return batch


def make_stats():
    from scvc_lightning.data import schema as S

    return {k: {"min": [-3.0] * n, "max": [3.0] * n}
            for k, n in [(S.PROPRIO, 8), (S.PROPRIO_FUTURE, 8), (S.ACTIONS, 7), (S.VALUE, 1)]}


def write_synthetic_shards(root, *, image_size: int = 16, num_train_shards: int = 2, per_shard: int = 8,
                           num_heldout: int = 8, chunk: int = 16, seed: int = 0, rollout_every: int = 4):
    """Small real shards (the package's encoder, writer and index) of random pairs; returns the directory."""
    from pathlib import Path

    import numpy as np

    from scvc_lightning.data.samples import encode_sample
    from scvc_lightning.data.shards import update_index, write_shard_atomic

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)

    def image():
        return rng.integers(0, 256, (image_size, image_size, 3), dtype=np.uint8)

    def sample(i: int, split: str, kind: str):
        meta = {"task": "Lift", "language": "lift the red cube", "episode": i // 4, "timestep": i % 4, "kind": kind,
                "split": split, "camera_nominal": [0.0, 0.0, 100.0, 0.0, 0.0],
                "camera_perturbed": [float(rng.integers(-60, 60)), 0.0, 100.0, 0.0, 0.0] if kind == "demo" else None}
        views = {"perturbed_current": image(), "perturbed_future": image()} if kind == "demo" else {}
        return encode_sample(f"{split}_e{i:05d}", nominal_current=image(), nominal_future=image(),
                             proprio=rng.normal(size=8), proprio_future=rng.normal(size=8),
                             actions=rng.normal(size=(chunk, 7)), value=float(rng.uniform(-1, 1)), meta=meta, **views)

    index = 0
    for s in range(num_train_shards):
        samples = []
        for _ in range(per_shard):
            kind = "rollout" if rollout_every and index % rollout_every == rollout_every - 1 else "demo"
            samples.append(sample(index, "train", kind))
            index += 1
        update_index(root, write_shard_atomic(root / f"train-{s:04d}.tar", samples, "train"))
    if num_heldout:
        samples = [sample(10_000 + j, "heldout", "demo") for j in range(num_heldout)]
        update_index(root, write_shard_atomic(root / "heldout-0000.tar", samples, "heldout"))
    return root


def write_text_cache(path, texts: dict[str, int], *, length: int, width: int, seed: int = 0):
    """A T5-style embedding cache at ``path``: one (length, width) entry per instruction, random in its first ``n``
    tokens (``texts[instruction] = n``, its mask) and zero after them."""
    from scvc_lightning.text.cache import EmbeddingCache

    g = torch.Generator().manual_seed(seed)
    embeddings = {}
    for text, n in texts.items():
        emb = torch.zeros(length, width)
        emb[:n] = torch.randn(n, width, generator=g)
        embeddings[text] = emb
    cache = EmbeddingCache(embeddings, dict(texts), "test-t5", width, length)
    cache.save(path, "float32")
    return cache
