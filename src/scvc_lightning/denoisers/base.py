"""The Denoiser protocol: what any Cosmos-style network must implement to be wrapped by :class:`SCVCModule`.

A denoiser takes the noisy latent sequence ``x_sigma`` (B, T, C, H, W) — with conditioning frames already
substituted by their clean latents — the per-frame noise level ``sigma`` (B, T) and a :class:`Conditioning`, and
returns the x0 prediction (B, T, C, H, W). The generated frames of a row share one level; the clean conditioning
frames carry their own small level (``sigma_conditioning``, as Cosmos-Predict2 gives its conditioning latents their
own timestep), so a network can feed them unscaled whatever the noise of the rest. It knows nothing about pairs
or views; preconditioning is its own business (wrap a raw network with :func:`scvc_lightning.edm.precondition`,
as :class:`ReferenceDenoiser` does).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Protocol, runtime_checkable

import torch

FRAME_KINDS = ("blank", "image", "vector")


@dataclass
class Conditioning:
    """Everything a denoiser may condition on besides the latent frames.

    frame_roles: (T,) long, 0 conditioning / 1 invariant / 2 covariant (BlockSpec.role_ids()).
    conditioning_mask: the clean frames, (T,) bool, or (B, T) when they differ per row (a rollout row's action
        frame is conditioning, Cosmos Policy's ``world_model_sample_mask``).
    text: the B task instructions, or None.
    text_embeddings: precomputed instruction embeddings (B, L, E), e.g. the T5 cache of ``scvc embed`` that
        ``PairDataModule(text_cache=...)`` and the policy attach by instruction, or None.
    text_mask: (B, L) bool, True on an instruction's tokens and False on its zero padding (the cache's
        :meth:`~scvc_lightning.text.cache.EmbeddingCache.lookup`), or None. Cosmos Policy attends to all L
        positions (its released text mask is all ones), so the Cosmos denoiser ignores it; a denoiser that pools or
        masks its text uses it.
    frame_kinds: per frame "blank", "image" or "vector" (how the frame was built), or None if unknown.
    vector_lengths: per frame the length L of the vector tiled into it (0 for other frames), or None: element j of
        a vector frame's flattened C x H x W holds vector[j mod L] (:func:`scvc_lightning.latents.inject`). A
        network may use the layout (the reference network reads a vector frame as one token); a Cosmos network
        ignores it and sees the frames as they are.
    """

    frame_roles: torch.Tensor
    conditioning_mask: torch.Tensor
    text: list[str] | None = None
    text_embeddings: torch.Tensor | None = None
    text_mask: torch.Tensor | None = None
    frame_kinds: tuple[str, ...] | None = None
    vector_lengths: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if self.frame_kinds is not None and any(k not in FRAME_KINDS for k in self.frame_kinds):
            raise ValueError(f"Conditioning.frame_kinds must be drawn from {FRAME_KINDS}, got {self.frame_kinds}")

    def select(self, rows: torch.Tensor) -> "Conditioning":
        text = None if self.text is None else [self.text[i] for i in rows.tolist()]
        emb = None if self.text_embeddings is None else self.text_embeddings[rows.to(self.text_embeddings.device)]
        text_mask = None if self.text_mask is None else self.text_mask[rows.to(self.text_mask.device)]
        mask = self.conditioning_mask
        mask = mask[rows.to(mask.device)] if mask.dim() == 2 else mask
        return replace(self, conditioning_mask=mask, text=text, text_embeddings=emb, text_mask=text_mask)

    def row_mask(self, batch: int) -> torch.Tensor:
        """The clean frames as (B, T) bool."""
        mask = self.conditioning_mask
        return mask.expand(batch, -1) if mask.dim() == 1 else mask


@runtime_checkable
class Denoiser(Protocol):
    def __call__(self, x_sigma: torch.Tensor, sigma: torch.Tensor, cond: Conditioning) -> torch.Tensor: ...
