"""The Denoiser protocol: what any Cosmos-style network must implement to be wrapped by :class:`SCVCModule`.

A denoiser takes the noisy latent sequence ``x_sigma`` (B, T, C, H, W) — with conditioning frames already
substituted by their clean latents — the noise level ``sigma`` (B,) and a :class:`Conditioning`, and returns the
x0 prediction (B, T, C, H, W). It knows nothing about pairs or views; EDM preconditioning is its own business
(wrap a raw network with :func:`scvc_lightning.edm.precondition`, as :class:`ReferenceDenoiser` does).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch


@dataclass
class Conditioning:
    """Everything a denoiser may condition on besides the latent frames.

    frame_roles: (T,) long, 0 conditioning / 1 invariant / 2 covariant (BlockSpec.role_ids()).
    conditioning_mask: (T,) bool, the clean frames.
    text: the B task instructions, or None.
    text_embeddings: precomputed instruction embeddings (B, L, E) from the user's own text encoder, or None.
    """

    frame_roles: torch.Tensor
    conditioning_mask: torch.Tensor
    text: list[str] | None = None
    text_embeddings: torch.Tensor | None = None

    def select(self, rows: torch.Tensor) -> "Conditioning":
        text = None if self.text is None else [self.text[i] for i in rows.tolist()]
        emb = None if self.text_embeddings is None else self.text_embeddings[rows]
        return Conditioning(self.frame_roles, self.conditioning_mask, text, emb)


@runtime_checkable
class Denoiser(Protocol):
    def __call__(self, x_sigma: torch.Tensor, sigma: torch.Tensor, cond: Conditioning) -> torch.Tensor: ...
