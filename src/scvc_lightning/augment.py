"""Image augmentation drawn independently for each view of a pair: photometric jitter (the authors' recipe, issue
19) and random shifts (issue 28), alone or in sequence.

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

:class:`RandomShift` is the shift of image-based imitation and RL policies (pad by replicating the border, crop
back at a random offset): one integer offset per sample and view, shared by the view's current and future image,
so the future the network predicts is shifted as its present is. :class:`AugmentationSequence` applies several
in order, each with its own seed derived from the step's.
"""

from __future__ import annotations

import torch
from torch import nn

from scvc_lightning.seeding import derive_seed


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
        _check_pair("PhotometricAugmentation", current, future)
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


def _check_pair(name: str, current: torch.Tensor, future: torch.Tensor) -> None:
    if current.shape != future.shape or current.dim() != 5:
        raise ValueError(f"{name}: current and future must be (B, V, 3, H, W) alike, got {tuple(current.shape)} and "
                         f"{tuple(future.shape)}")


class RandomShift(nn.Module):
    """Shift each (sample, view) by up to ``pad`` pixels in each direction, its current and future image alike.

    The image is padded by ``pad`` pixels replicating its border and cropped back to its size at an offset drawn
    uniformly from the (2 pad + 1)^2 integer offsets; pixels are moved, never interpolated, so the uint8 values are
    the rendered ones. ``pad`` 4 at 64 px is the shift of image-based imitation policies at 84 px scaled down.

    Args:
        pad: the largest shift in pixels (0: the identity).
        p: probability that a (sample, view) is shifted at all (else offset 0).
    """

    def __init__(self, pad: int = 4, p: float = 1.0) -> None:
        super().__init__()
        if int(pad) != pad or pad < 0:
            raise ValueError(f"RandomShift: pad must be a whole number of pixels >= 0, got {pad}")
        if not 0 <= p <= 1:
            raise ValueError(f"RandomShift: p must lie in [0, 1], got {p}")
        self.pad, self.p = int(pad), float(p)
        self.settings = {"pad": self.pad, "p": self.p}

    def offsets(self, count: int, seed: int) -> torch.Tensor:
        """(count, 2) int64 shifts (dy, dx) in [-pad, pad], drawn from ``seed`` alone (the same on any device)."""
        generator = torch.Generator().manual_seed(int(seed))
        shifts = torch.randint(-self.pad, self.pad + 1, (count, 2), generator=generator)
        keep = torch.rand(count, generator=generator) < self.p
        return shifts * keep[:, None]

    @torch.no_grad()
    def forward(self, current: torch.Tensor, future: torch.Tensor, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``current``, ``future``: uint8 (B, V, 3, H, W); returns both shifted, one offset per (b, v)."""
        _check_pair("RandomShift", current, future)
        if self.pad == 0:
            return current, future
        b, v, c, h, w = current.shape
        shifts = self.offsets(b * v, seed).to(current.device)
        # output pixel (i, j) reads padded pixel (pad + i + dy, pad + j + dx), i.e. source pixel (i + dy, j + dx)
        # clamped into the image: replicate padding without materialising the padded image
        rows = (torch.arange(h, device=current.device)[None] + shifts[:, :1]).clamp(0, h - 1)  # (N, H)
        cols = (torch.arange(w, device=current.device)[None] + shifts[:, 1:]).clamp(0, w - 1)  # (N, W)
        n = torch.arange(b * v, device=current.device)[:, None, None]
        out = []
        for images in (current, future):
            x = images.reshape(b * v, c, h, w).permute(0, 2, 3, 1)  # (N, H, W, C)
            y = x[n, rows[:, :, None], cols[:, None, :]]  # (N, H, W, C)
            out.append(y.permute(0, 3, 1, 2).reshape(b, v, c, h, w).contiguous())
        return out[0], out[1]


class AugmentationSequence(nn.Module):
    """Several augmentations in order (e.g. a shift, then photometric jitter); the k-th draws from a seed derived
    from the step's seed and k, so adding one to the end leaves the earlier ones' draws as they were.

        model:
          augmentation:
            class_path: scvc_lightning.augment.AugmentationSequence
            init_args:
              steps:
                - {class_path: scvc_lightning.augment.RandomShift, init_args: {pad: 4}}
                - {class_path: scvc_lightning.augment.PhotometricAugmentation}
    """

    def __init__(self, steps: list[nn.Module]) -> None:
        super().__init__()
        if not steps:
            raise ValueError("AugmentationSequence: steps must list at least one augmentation (or leave "
                             "model.augmentation unset)")
        self.steps = nn.ModuleList(steps)
        self.settings = {"steps": [{"class": type(a).__name__, **getattr(a, "settings", {})} for a in steps]}

    @torch.no_grad()
    def forward(self, current: torch.Tensor, future: torch.Tensor, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
        for k, step in enumerate(self.steps):
            current, future = step(current, future, seed=derive_seed(int(seed), "augmentation-step", k))
        return current, future
