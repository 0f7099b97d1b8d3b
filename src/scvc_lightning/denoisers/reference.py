"""A small reference denoiser: a transformer over per-frame patches with frame-role, sigma and text embeddings.

Sized to train on 2 CPU cores. It stands in for a Cosmos backbone in tests and in the shipped default run; any
module that follows :class:`~scvc_lightning.denoisers.base.Denoiser` can replace it.
"""

from __future__ import annotations

import math
import re
import zlib

import torch
from torch import nn

from scvc_lightning import edm
from scvc_lightning.denoisers.base import Conditioning


def hash_tokens(texts: list[str], vocab_size: int, max_tokens: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower-cased words hashed (crc32, stable across processes) into ``vocab_size`` buckets; id 0 is padding.

    Returns ids (B, max_tokens) long and a padding mask (B, max_tokens) bool (True = padding)."""
    ids = torch.zeros(len(texts), max_tokens, dtype=torch.long)
    for row, text in enumerate(texts):
        words = re.findall(r"[a-z0-9]+", text.lower())[:max_tokens]
        for col, word in enumerate(words):
            ids[row, col] = 1 + zlib.crc32(word.encode()) % (vocab_size - 1)
    return ids, ids == 0


class FourierEmbedding(nn.Module):
    """Random Fourier features of the scalar c_noise (EDM's noise conditioning), then an MLP."""

    def __init__(self, dim: int, num_features: int = 64, scale: float = 16.0) -> None:
        super().__init__()
        self.register_buffer("freqs", torch.randn(num_features // 2, generator=torch.Generator().manual_seed(0)) * scale)
        self.mlp = nn.Sequential(nn.Linear(num_features, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, c_noise: torch.Tensor) -> torch.Tensor:  # (B,) -> (B, dim)
        angles = 2 * math.pi * c_noise[:, None].float() * self.freqs[None]
        return self.mlp(torch.cat([angles.cos(), angles.sin()], dim=-1))


class FrameTransformer(nn.Module):
    """The raw network F(x_in, c_noise, cond) inside the EDM preconditioner."""

    def __init__(self, num_frames: int, frame_channels: int, frame_height: int, frame_width: int, patch_size: int,
                 dim: int, depth: int, num_heads: int, text_vocab_size: int, max_text_tokens: int,
                 text_embed_dim: int | None) -> None:
        super().__init__()
        if frame_height % patch_size or frame_width % patch_size:
            raise ValueError(f"frame {frame_height}x{frame_width} is not divisible by patch_size {patch_size}")
        self.num_frames, self.patch_size = num_frames, patch_size
        self.frame_shape = (frame_channels, frame_height, frame_width)
        self.grid = (frame_height // patch_size, frame_width // patch_size)
        num_patches = self.grid[0] * self.grid[1]
        patch_dim = frame_channels * patch_size**2
        self.patch_in = nn.Linear(patch_dim, dim)
        self.patch_out = nn.Linear(dim, patch_dim)
        nn.init.zeros_(self.patch_out.weight)  # start at D = c_skip x: a sensible identity-like denoiser
        nn.init.zeros_(self.patch_out.bias)
        self.frame_embed = nn.Parameter(torch.randn(num_frames, dim) * 0.02)
        self.patch_embed = nn.Parameter(torch.randn(num_patches, dim) * 0.02)
        self.role_embed = nn.Embedding(3, dim)
        self.clean_embed = nn.Embedding(2, dim)
        self.sigma_embed = FourierEmbedding(dim)
        self.text_vocab_size, self.max_text_tokens = text_vocab_size, max_text_tokens
        self.text_embed = nn.Embedding(text_vocab_size, dim, padding_idx=0)
        self.text_proj = nn.Linear(text_embed_dim, dim) if text_embed_dim else None
        layer = nn.TransformerEncoderLayer(dim, num_heads, dim_feedforward=4 * dim, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)

    def _text_tokens(self, cond: Conditioning, batch: int, device: torch.device):
        if cond.text_embeddings is not None:
            if self.text_proj is None:
                raise ValueError("this denoiser was built without text_embed_dim; set it to use precomputed text "
                                 "embeddings, or pass raw instructions")
            emb = self.text_proj(cond.text_embeddings.to(device).float())
            return emb, torch.zeros(emb.shape[:2], dtype=torch.bool, device=device)
        texts = cond.text if cond.text is not None else [""] * batch
        ids, pad = hash_tokens(texts, self.text_vocab_size, self.max_text_tokens)
        ids, pad = ids.to(device), pad.to(device)
        pad[:, 0] = False  # keep one (zero) token so an empty instruction never masks a whole row
        return self.text_embed(ids), pad

    def forward(self, x_in: torch.Tensor, c_noise: torch.Tensor, cond: Conditioning) -> torch.Tensor:
        b, t, c, h, w = x_in.shape
        if (t, c, h, w) != (self.num_frames, *self.frame_shape):
            raise ValueError(f"ReferenceDenoiser expects frames (T, C, H, W) = {(self.num_frames, *self.frame_shape)}, "
                             f"got {(t, c, h, w)}")
        p, (gh, gw) = self.patch_size, self.grid
        patches = x_in.reshape(b, t, c, gh, p, gw, p).permute(0, 1, 3, 5, 2, 4, 6).reshape(b, t, gh * gw, c * p * p)
        tokens = self.patch_in(patches)
        roles = cond.frame_roles.to(x_in.device)
        clean = cond.conditioning_mask.to(x_in.device).long()
        frame_bias = self.frame_embed + self.role_embed(roles) + self.clean_embed(clean)  # (T, dim)
        tokens = tokens + frame_bias[None, :, None] + self.patch_embed[None, None]
        tokens = tokens.reshape(b, t * gh * gw, -1) + self.sigma_embed(c_noise)[:, None]
        text, text_pad = self._text_tokens(cond, b, x_in.device)
        seq = torch.cat([text, tokens], dim=1)
        pad = torch.cat([text_pad, torch.zeros(b, tokens.shape[1], dtype=torch.bool, device=x_in.device)], dim=1)
        out = self.norm(self.blocks(seq, src_key_padding_mask=pad))[:, text.shape[1]:]
        out = self.patch_out(out).reshape(b, t, gh, gw, c, p, p).permute(0, 1, 4, 2, 5, 3, 6)
        return out.reshape(b, t, c, h, w)


class ReferenceDenoiser(nn.Module):
    """EDM-preconditioned :class:`FrameTransformer`; a :class:`Denoiser` that trains on 2 CPU cores.

    Defaults match the shipped shards: 64 x 64 images through the space-to-depth codec (factor 8) give
    192 x 8 x 8 frames; 7 frames (the scene-only layout); 4 x 4 patches give 4 tokens per frame, which keeps a
    training step well under a second on 2 CPU cores.
    """

    def __init__(
        self,
        num_frames: int = 7,
        frame_channels: int = 192,
        frame_height: int = 8,
        frame_width: int = 8,
        patch_size: int = 4,
        dim: int = 128,
        depth: int = 4,
        num_heads: int = 4,
        sigma_data: float = 0.5,
        text_vocab_size: int = 4096,
        max_text_tokens: int = 16,
        text_embed_dim: int | None = None,
    ) -> None:
        super().__init__()
        self.sigma_data = sigma_data
        self.frame_shape = (frame_channels, frame_height, frame_width)
        self.num_frames = num_frames
        self.network = FrameTransformer(num_frames, frame_channels, frame_height, frame_width, patch_size, dim, depth,
                                        num_heads, text_vocab_size, max_text_tokens, text_embed_dim)

    def forward(self, x_sigma: torch.Tensor, sigma: torch.Tensor, cond: Conditioning) -> torch.Tensor:
        return edm.precondition(self.network, x_sigma, sigma, self.sigma_data, cond=cond)
