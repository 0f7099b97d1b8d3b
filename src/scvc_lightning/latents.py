"""Latent frames: image codecs, Cosmos-style latent injection of vectors, and normalisation statistics.

A world action model denoises one latent sequence (B, T, C, H, W). Images enter through a frame codec; vectors
(proprio, the K x A action chunk, value) are normalised to [-1, 1] with statistics of the training shards, then
tiled to fill one C x H x W frame ("latent injection", Cosmos Policy) and read back by averaging every copy.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from scvc_lightning import batch_keys as keys
from scvc_lightning.blocks import SOURCES, BlockSpec
from scvc_lightning.errors import SCVCError


@runtime_checkable
class FrameCodec(Protocol):
    """Maps images uint8 (N, 3, H, W) to latent frames float (N, C, h, w) and back."""

    def encode(self, images: torch.Tensor) -> torch.Tensor: ...

    def decode(self, latents: torch.Tensor) -> torch.Tensor: ...

    def latent_shape(self, image_height: int, image_width: int) -> tuple[int, int, int]: ...


class SpaceToDepthCodec(nn.Module):
    """A fixed, exactly invertible "pixel latent": scale to [-1, 1], then fold ``factor`` x ``factor`` blocks into
    channels (N, 3, H, W) -> (N, 3 f^2, H/f, W/f). Needs no weights, so nothing is downloaded."""

    def __init__(self, factor: int = 8) -> None:
        super().__init__()
        if factor < 1:
            raise ValueError(f"factor must be >= 1, got {factor}")
        self.factor = int(factor)

    def latent_shape(self, image_height: int, image_width: int) -> tuple[int, int, int]:
        if image_height % self.factor or image_width % self.factor:
            raise ValueError(
                f"image size {image_height}x{image_width} is not divisible by the codec factor {self.factor}; "
                "render at a multiple of it or change model.codec.init_args.factor"
            )
        return 3 * self.factor**2, image_height // self.factor, image_width // self.factor

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        if images.dtype != torch.uint8:
            raise TypeError(f"SpaceToDepthCodec.encode takes uint8 images, got {images.dtype}")
        self.latent_shape(images.shape[-2], images.shape[-1])
        x = images.float() / 127.5 - 1.0
        return F.pixel_unshuffle(x, self.factor)

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        x = F.pixel_shuffle(latents.float(), self.factor)
        return ((x + 1.0) * 127.5).round().clamp(0, 255).to(torch.uint8)


def inject(vector: torch.Tensor, frame_shape: tuple[int, int, int]) -> torch.Tensor:
    """Tile (N, L) into (N, C, H, W): element j of the flat frame holds vector[j mod L]."""
    num, length = vector.shape
    size = math.prod(frame_shape)
    if length > size:
        raise ValueError(f"a vector of length {length} does not fit in a frame of {size} elements {frame_shape}")
    reps = -(-size // length)
    return vector.repeat(1, reps)[:, :size].reshape(num, *frame_shape)


def extract(frame: torch.Tensor, length: int) -> torch.Tensor:
    """Read a vector back from (N, C, H, W) by averaging every copy that :func:`inject` wrote. Returns (N, length)."""
    num = frame.shape[0]
    flat = frame.reshape(num, -1)
    size = flat.shape[1]
    index = torch.arange(size, device=frame.device) % length
    sums = flat.new_zeros(num, length).index_add_(1, index, flat)
    counts = torch.bincount(index, minlength=length).to(flat.dtype)
    return sums / counts


class VectorNormalizer:
    """Min-max normalisation of each vector key to [-1, 1], per feature (last dim), from training-shard statistics.

    A feature with max == min maps to 0. Stored in checkpoints as plain lists (loads with ``weights_only=True``).
    The per-feature training ``mean`` is kept when the statistics have it (the mean-action predictor that
    ``val/action_mae_vs_mean`` compares against).
    """

    def __init__(self, stats: Mapping[str, Mapping[str, Any]]) -> None:
        self.low: dict[str, torch.Tensor] = {}
        self.high: dict[str, torch.Tensor] = {}
        self.mean: dict[str, torch.Tensor] = {}
        for key in keys.VECTOR_KEYS:
            if key not in stats:
                raise ValueError(
                    f"normalisation statistics lack {key!r} (have {sorted(stats)}); they come from the training "
                    "shards' index.json (PairDataModule.normalization_stats())"
                )
            low = torch.as_tensor(np.asarray(stats[key]["min"], dtype=np.float32)).flatten()
            high = torch.as_tensor(np.asarray(stats[key]["max"], dtype=np.float32)).flatten()
            if low.shape != high.shape or not bool(torch.isfinite(low).all() & torch.isfinite(high).all()):
                raise ValueError(f"statistics of {key!r} must be finite min/max of one shape, got {low} / {high}")
            self.low[key], self.high[key] = low, high
            if stats[key].get("mean") is not None:
                self.mean[key] = torch.as_tensor(np.asarray(stats[key]["mean"], dtype=np.float32)).flatten()

    def to_dict(self) -> dict[str, dict[str, list[float]]]:
        out = {k: {"min": self.low[k].tolist(), "max": self.high[k].tolist()} for k in self.low}
        for k, mean in self.mean.items():
            out[k]["mean"] = mean.tolist()
        return out

    def differs_from(self, stats: Mapping[str, Mapping[str, Any]], rtol: float = 1e-6) -> list[str]:
        """The vector keys whose min/max in ``stats`` differ from this normaliser's."""
        other = VectorNormalizer(stats)
        return [k for k in self.low if not (torch.allclose(self.low[k], other.low[k], rtol=rtol)
                                            and torch.allclose(self.high[k], other.high[k], rtol=rtol))]

    def _span(self, key: str, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        low = self.low[key].to(like.device, like.dtype)
        span = (self.high[key] - self.low[key]).to(like.device, like.dtype)
        if like.shape[-1] != low.shape[0]:
            raise ValueError(f"{key!r} has {like.shape[-1]} features but its statistics have {low.shape[0]}; the "
                             "data's layout must be the statistics' (Cosmos Policy's released statistics: 7 actions "
                             "and the 9-d robot_states proprio, render.proprio: cosmos_policy)")
        return low, span

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        low, span = self._span(key, x)
        safe = torch.where(span > 0, span, torch.ones_like(span))
        return torch.where(span > 0, 2.0 * (x - low) / safe - 1.0, torch.zeros_like(x))

    def denormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        low, span = self._span(key, x)
        return low + (x + 1.0) * 0.5 * span


class StatisticsFileError(SCVCError, ValueError):
    """A normalisation statistics file that cannot be used; the message names the file, the key and the fix."""


# The released file's fields per batch key: the future proprio shares the proprio statistics (Cosmos Policy
# normalises both with proprio_min / proprio_max) and the value is already a rescaled return in [-1, 1].
RELEASED_FIELDS = {keys.ACTIONS: "actions", keys.PROPRIO: "proprio", keys.PROPRIO_FUTURE: "proprio"}


def released_statistics(path: str) -> dict[str, dict[str, list[float]]]:
    """Cosmos Policy's ``libero_dataset_statistics.json`` as the statistics :class:`VectorNormalizer` takes.

    The release's file holds ``actions_min``, ``actions_max``, ``actions_mean``, ``actions_std``,
    ``actions_median`` and the same five for ``proprio``, each a list over features (7 actions; 9 proprio:
    gripper qpos 2, eef position 3, eef quaternion x-y-z-w 4), computed over every step of the training demos; the
    release maps both to [-1, 1] with ``2 (x - min) / (max - min) - 1`` (cosmos_policy/datasets/dataset_utils.py,
    ``rescale_data``) and back with its inverse (cosmos_policy/experiments/robot/cosmos_utils.py,
    ``unnormalize_actions``), which is :class:`VectorNormalizer`'s min-max map. The value keeps min -1, max 1.
    """
    import json
    from pathlib import Path

    file = Path(path)
    if not file.is_file():
        raise StatisticsFileError(f"normalisation statistics file {path} does not exist; pass the release's "
                                  "libero_dataset_statistics.json (beside its model .pt)")
    try:
        data = json.loads(file.read_text())
    except json.JSONDecodeError as exc:
        raise StatisticsFileError(f"{path} is not JSON ({exc}); pass the release's "
                                  "libero_dataset_statistics.json") from None
    if not isinstance(data, dict):
        raise StatisticsFileError(f"{path}: expected a mapping of statistics, got {type(data).__name__}")
    out: dict[str, dict[str, list[float]]] = {}
    for key, field in RELEASED_FIELDS.items():
        missing = [f"{field}_{s}" for s in ("min", "max") if f"{field}_{s}" not in data]
        if missing:
            raise StatisticsFileError(f"{path} lacks {missing} (has {sorted(data)}); the release's statistics "
                                      "name them <actions|proprio>_<min|max|mean|std|median>")
        entry = {"min": [float(v) for v in np.ravel(data[f"{field}_min"])],
                 "max": [float(v) for v in np.ravel(data[f"{field}_max"])]}
        if f"{field}_mean" in data:
            entry["mean"] = [float(v) for v in np.ravel(data[f"{field}_mean"])]
        out[key] = entry
    out[keys.VALUE] = {"min": [-1.0], "max": [1.0]}
    VectorNormalizer(out)  # refuses non-finite or mismatched min / max, naming the key
    return out


class LatentAssembler:
    """Builds the latent sequence (N, T, C, H, W) of one view from a batch, following a :class:`BlockSpec`."""

    def __init__(self, block_spec: BlockSpec, codec: nn.Module, normalizer: VectorNormalizer,
                 frame_shape: tuple[int, int, int], use_stored: bool = True) -> None:
        self.block_spec = block_spec
        self.codec = codec
        self.normalizer = normalizer
        self.frame_shape = tuple(frame_shape)
        self.use_stored = use_stored  # take an image's latents from the batch when it carries them (keys.LATENT_KEYS)

    def vector_lengths(self, batch: Mapping[str, Any]) -> dict[str, int]:
        out = {}
        for f in self.block_spec.frames:
            kind, key = SOURCES[f.source]
            if kind == "vector":
                x = batch[key]
                out[f.source] = math.prod(x.shape[1:]) if x.dim() > 1 else 1
        return out

    def assemble(self, batch: Mapping[str, Any], view: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """Latents of ``view`` (N,) per row (0 nominal, 1 perturbed) for batch ``rows`` (N,) (default all)."""
        first = batch[keys.ACTIONS]
        device = first.device
        rows = torch.arange(first.shape[0], device=device) if rows is None else rows
        view = view.to(device)
        if rows.numel() == 0:  # e.g. the perturbed branch of a batch without pairs
            return torch.zeros(0, self.block_spec.num_frames, *self.frame_shape, device=device)
        frames = []
        for f in self.block_spec.frames:
            kind, key = SOURCES[f.source]
            if kind == "blank":
                frames.append(torch.zeros(rows.shape[0], *self.frame_shape, device=device))
                continue
            if key not in batch:
                raise KeyError(
                    f"frame {f.name!r} needs batch key {key!r}, which this batch lacks (keys: {sorted(batch)}); "
                    "for wrist frames enable include_wrist in the data module and render wrist images"
                )
            x = batch[key]
            if kind == "image":  # (B, V, 3, H, W) uint8
                stored = batch.get(keys.LATENT_KEYS.get(key, "")) if self.use_stored else None
                latent = stored[rows, view].float() if stored is not None else self.codec.encode(x[rows, view])
                if tuple(latent.shape[1:]) != self.frame_shape:
                    raise ValueError(
                        f"frame {f.name!r}: the codec gives latents {tuple(latent.shape[1:])} but the model expects "
                        f"{self.frame_shape}; match the image size, codec factor and denoiser frame shape"
                    )
                frames.append(latent)
            else:
                vec = x[rows]  # shared by both views: a same-state pair has one action chunk, proprio and value
                normed = self.normalizer.normalize(key, vec.float())
                frames.append(inject(normed.flatten(1) if normed.dim() > 1 else normed[:, None], self.frame_shape))
        return torch.stack(frames, dim=1)

    def read_vector(self, latents: torch.Tensor, source: str, shape: tuple[int, ...]) -> torch.Tensor:
        """Decode a vector frame (e.g. ``"action"``, shape (K, A)) back to raw units from latents (N, T, C, H, W)."""
        frame = self.block_spec.frame(source) if source in {f.name for f in self.block_spec.frames} else None
        if frame is None:
            candidates = [f for f in self.block_spec.frames if f.source == source]
            if not candidates:
                raise KeyError(f"no frame with name or source {source!r}")
            frame = candidates[0]
        kind, key = SOURCES[frame.source]
        if kind != "vector":
            raise ValueError(f"frame {frame.name!r} is not a vector frame")
        flat = extract(latents[:, frame.index], math.prod(shape))
        return self.normalizer.denormalize(key, flat.reshape(latents.shape[0], *shape))
