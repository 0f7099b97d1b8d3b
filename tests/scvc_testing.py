"""Synthetic pair batches and statistics for unit tests (imported as `scvc_testing`; conftest names collide)."""

from __future__ import annotations

import torch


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
