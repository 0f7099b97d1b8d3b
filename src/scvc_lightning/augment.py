"""Photometric augmentation drawn independently for each view of a pair (the authors' recipe, issue 19).

One draw of colour-jitter parameters per sample and view, applied alike to that view's current and future images,
so a view's augmented future still follows from its augmented present and the two views of a pair look different
the way two cameras' exposures do. The jitter is kornia's (``kornia.augmentation.ColorJitter``); its parameters
come from a generator seeded with the training step (and rank), so a resumed run draws what the uninterrupted one
drew. Pixels change, the invariant targets (actions, proprio, value) do not, so the pair's invariant block stays
bitwise identical across branches. Images stay uint8 (B, V, 3, H, W) in and out.

    model:
      augmentation:
        class_path: scvc_lightning.augment.PhotometricAugmentation
        init_args: {brightness: 0.3, contrast: 0.3, saturation: 0.3, hue: 0.03}
"""

from __future__ import annotations

import torch
from torch import nn


class PhotometricAugmentation(nn.Module):
    """Colour jitter with one parameter draw per (sample, view), shared by the view's current and future image.

    Args:
        brightness, contrast, saturation: jitter factors in [max(0, 1 - x), 1 + x] (kornia's convention).
        hue: hue shift in [-hue, hue] (at most 0.5).
        p: probability that a (sample, view) is jittered at all.
    """

    def __init__(self, brightness: float = 0.3, contrast: float = 0.3, saturation: float = 0.3, hue: float = 0.03,
                 p: float = 1.0) -> None:
        super().__init__()
        for name, value in (("brightness", brightness), ("contrast", contrast), ("saturation", saturation)):
            if value < 0:
                raise ValueError(f"PhotometricAugmentation: {name} must be >= 0, got {value}")
        if not 0 <= hue <= 0.5:
            raise ValueError(f"PhotometricAugmentation: hue must lie in [0, 0.5], got {hue}")
        if not 0 <= p <= 1:
            raise ValueError(f"PhotometricAugmentation: p must lie in [0, 1], got {p}")
        from kornia.augmentation import ColorJitter

        self.settings = {"brightness": brightness, "contrast": contrast, "saturation": saturation, "hue": hue, "p": p}
        self.jitter = ColorJitter(brightness=brightness, contrast=contrast, saturation=saturation, hue=hue, p=p)

    @torch.no_grad()
    def forward(self, current: torch.Tensor, future: torch.Tensor, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``current``, ``future``: uint8 (B, V, 3, H, W); returns both jittered, one draw per (b, v)."""
        if current.shape != future.shape or current.dim() != 5:
            raise ValueError(f"PhotometricAugmentation: current and future must be (B, V, 3, H, W) alike, got "
                             f"{tuple(current.shape)} and {tuple(future.shape)}")
        b, v, c, h, w = current.shape
        devices = [current.device] if current.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(int(seed))
            params = self.jitter.forward_parameters(torch.Size((b * v, c, h, w)))
        out = []
        for images in (current, future):
            x = images.reshape(b * v, c, h, w).float() / 255.0
            y = self.jitter(x, params=params)
            out.append((y * 255.0).round().clamp(0, 255).to(torch.uint8).reshape(b, v, c, h, w))
        return out[0], out[1]
