"""A small reference denoiser: a transformer over frame tokens with frame-role, per-frame sigma and text embeddings.

Sized to train on 2 CPU cores. It stands in for a Cosmos backbone in tests and in the shipped default run; any
module that follows :class:`~scvc_lightning.denoisers.base.Denoiser` can replace it.

How it reads the Cosmos layout (its own business; the layout itself is unchanged):

- Image frames become ``(H / p) x (W / p)`` patch tokens, EDM-preconditioned at the frame's own level, so the
  clean conditioning image enters as ``c_in(sigma_conditioning) x`` at every noise level of the sample.
- A vector frame (``Conditioning.vector_lengths``) holds ``n`` tiled copies of an ``L``-vector. Averaging the copies
  is a sufficient statistic of the vector under Gaussian noise, with noise ``sigma / sqrt(n)``; the network reads
  the average as one token and preconditions it at that effective level, and its output is the re-tiled vector,
  so every copy of the prediction agrees (a denoiser whose output copies disagree cannot be the posterior mean).
- Blank frames carry nothing and get no token.
"""

from __future__ import annotations

import math
import re
import zlib
from typing import Literal

import torch
from torch import nn

from scvc_lightning.denoisers.base import Conditioning
from scvc_lightning.errors import SCVCError
from scvc_lightning.latents import extract, inject
from scvc_lightning.preconditioning import EDMPreconditioning, Preconditioning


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

    def forward(self, c_noise: torch.Tensor) -> torch.Tensor:  # (...,) -> (..., dim)
        angles = 2 * math.pi * c_noise[..., None].float() * self.freqs
        return self.mlp(torch.cat([angles.cos(), angles.sin()], dim=-1))


def copy_counts(length: int, frame_numel: int, device: torch.device) -> torch.Tensor:
    """How many copies of each of the ``length`` vector entries :func:`inject` writes into a frame: (length,)."""
    return torch.bincount(torch.arange(frame_numel, device=device) % length, minlength=length)


TEXT_POOLINGS = ("tokens", "mean")


def pooled_text(embeddings: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """The mean of (B, L, E) text embeddings over each row's tokens: (B, E).

    ``mask`` (B, L) bool is True on tokens (:meth:`~scvc_lightning.text.cache.EmbeddingCache.lookup`); without one
    the tokens are the rows that are not all zero (the cache zeroes the padding). A row without any token pools
    to zeros."""
    if mask is None:
        mask = embeddings.ne(0).any(dim=-1)
    weights = mask.to(embeddings.dtype)[..., None]  # (B, L, 1)
    return (embeddings * weights).sum(dim=1) / weights.sum(dim=1).clamp_min(1.0)


class UnknownInstructionError(SCVCError, ValueError):
    """An instruction the denoiser's per-instruction embedding was not trained with; names it and the known ones."""


def normalise_instruction(text: str) -> str:
    return " ".join(re.findall(r"[a-z0-9]+", str(text).lower()))


class FrameTransformer(nn.Module):
    """The token network inside :class:`ReferenceDenoiser`: returns preconditioned x0 predictions per frame."""

    def __init__(self, num_frames: int, frame_channels: int, frame_height: int, frame_width: int, patch_size: int,
                 dim: int, depth: int, num_heads: int, text_vocab_size: int, max_text_tokens: int,
                 text_embed_dim: int | None, max_vector_length: int, preconditioning: Preconditioning,
                 vector_preconditioning: Preconditioning, instructions: list[str] | None = None,
                 instruction_bias: bool = False, text_pooling: str = "tokens", text_film: bool = False) -> None:
        super().__init__()
        if text_pooling not in TEXT_POOLINGS:
            raise ValueError(f"text_pooling must be one of {TEXT_POOLINGS}, got {text_pooling!r}")
        self.text_pooling = text_pooling
        self.instructions = None if instructions is None else [normalise_instruction(t) for t in instructions]
        if self.instructions is not None and (not self.instructions or len(set(self.instructions)) !=
                                              len(self.instructions)):
            raise ValueError(f"instructions must list distinct instructions, got {instructions}")
        self.instruction_index = {t: i for i, t in enumerate(self.instructions or [])}
        self.instruction_embed = nn.Embedding(len(self.instructions), dim) if self.instructions else None
        if instruction_bias and self.instruction_embed is None:
            raise ValueError("instruction_bias adds the per-instruction embedding to every token; it needs "
                             "instructions (the training tasks' instruction list)")
        # its own table, zero at the start: a bias that begins as a no-op and learns what the instruction changes
        self.instruction_bias = nn.Embedding(len(self.instructions), dim) if instruction_bias else None
        if self.instruction_bias is not None:
            nn.init.zeros_(self.instruction_bias.weight)
        if frame_height % patch_size or frame_width % patch_size:
            raise ValueError(f"frame {frame_height}x{frame_width} is not divisible by patch_size {patch_size}")
        self.num_frames, self.patch_size = num_frames, patch_size
        self.precond, self.vector_precond = preconditioning, vector_preconditioning
        self.frame_shape = (frame_channels, frame_height, frame_width)
        self.grid = (frame_height // patch_size, frame_width // patch_size)
        self.max_vector_length = max_vector_length
        num_patches = self.grid[0] * self.grid[1]
        patch_dim = frame_channels * patch_size**2
        self.patch_in = nn.Linear(patch_dim, dim)
        self.patch_out = nn.Linear(dim, patch_dim)
        # per-frame vector projections (a vector frame's entries mean different things in every frame)
        self.vector_in = nn.Parameter(torch.randn(num_frames, max_vector_length, dim) / math.sqrt(max_vector_length))
        self.vector_in_bias = nn.Parameter(torch.zeros(num_frames, dim))
        self.vector_out = nn.Parameter(torch.zeros(num_frames, dim, max_vector_length))
        self.vector_out_bias = nn.Parameter(torch.zeros(num_frames, max_vector_length))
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
        # FiLM: the instruction scales and shifts the residual stream before every block; zero at the start, so the
        # network begins as the one without it
        self.text_film = nn.Linear(dim, 2 * depth * dim) if text_film else None
        if self.text_film is not None:
            nn.init.zeros_(self.text_film.weight)
            nn.init.zeros_(self.text_film.bias)

    def _text_tokens(self, cond: Conditioning, batch: int, device: torch.device):
        if cond.text_embeddings is not None:
            if self.text_proj is None:
                raise ValueError("this denoiser was built without text_embed_dim; set it to use precomputed text "
                                 "embeddings, or pass raw instructions")
            emb = cond.text_embeddings.to(device).float()  # (B, L, E)
            if self.text_pooling == "mean":  # one token: the mean over the instruction's own tokens
                emb = pooled_text(emb, None if cond.text_mask is None else cond.text_mask.to(device))[:, None]
            emb = self.text_proj(emb)
            return emb, torch.zeros(emb.shape[:2], dtype=torch.bool, device=device)
        texts = cond.text if cond.text is not None else [""] * batch
        if self.instruction_embed is not None:  # one learned token per training instruction
            unknown = sorted({t for t in texts if normalise_instruction(t) not in self.instruction_index})
            if unknown:
                raise UnknownInstructionError(
                    f"this policy knows the instructions {self.instructions} and was asked {unknown}; evaluate it on "
                    "the tasks it was trained on (its checkpoint's trained_on), or train on these")
            ids = torch.tensor([self.instruction_index[normalise_instruction(t)] for t in texts], device=device)
            return self.instruction_embed(ids)[:, None], torch.zeros(batch, 1, dtype=torch.bool, device=device)
        ids, pad = hash_tokens(texts, self.text_vocab_size, self.max_text_tokens)
        ids, pad = ids.to(device), pad.to(device)
        pad[:, 0] = False  # keep one (zero) token so an empty instruction never masks a whole row
        return self.text_embed(ids), pad

    def _film_blocks(self, seq: torch.Tensor, pad: torch.Tensor, text: torch.Tensor,
                     text_pad: torch.Tensor) -> torch.Tensor:
        """The blocks with FiLM from the instruction: its tokens' mean (over the unpadded ones) gives each block a
        scale ``1 + gamma`` and a shift ``beta`` of every token of the residual stream it reads."""
        keep = (~text_pad).to(text.dtype)[..., None]  # (B, L, 1)
        context = (text * keep).sum(1) / keep.sum(1).clamp_min(1.0)  # (B, dim)
        film = self.text_film(context).unflatten(1, (len(self.blocks.layers), 2, -1))  # (B, depth, 2, dim)
        for k, layer in enumerate(self.blocks.layers):
            seq = seq * (1.0 + film[:, k, 0, None]) + film[:, k, 1, None]
            seq = layer(seq, src_key_padding_mask=pad)
        return seq

    def _layout(self, cond: Conditioning) -> tuple[tuple[str, ...], tuple[int, ...]]:
        kinds = cond.frame_kinds or ("image",) * self.num_frames
        lengths = cond.vector_lengths or (0,) * self.num_frames
        if len(kinds) != self.num_frames or len(lengths) != self.num_frames:
            raise ValueError(f"the conditioning describes {len(kinds)} frames, the network has {self.num_frames}")
        for t, (kind, length) in enumerate(zip(kinds, lengths)):
            if kind == "vector" and not 1 <= length <= self.max_vector_length:
                raise ValueError(f"frame {t} holds a vector of length {length}, outside [1, max_vector_length="
                                 f"{self.max_vector_length}]; raise the denoiser's max_vector_length")
        return kinds, lengths

    def forward(self, x_sigma: torch.Tensor, sigma: torch.Tensor, cond: Conditioning) -> torch.Tensor:
        b, t, c, h, w = x_sigma.shape
        if (t, c, h, w) != (self.num_frames, *self.frame_shape):
            raise ValueError(f"ReferenceDenoiser expects frames (T, C, H, W) = {(self.num_frames, *self.frame_shape)}, "
                             f"got {(t, c, h, w)}")
        if sigma.shape != (b, t):
            raise ValueError(f"sigma must be per frame (B, T) = {(b, t)}, got {tuple(sigma.shape)} "
                             "(scvc_lightning.edm.frame_sigma builds it)")
        kinds, lengths = self._layout(cond)
        pre, pre_v, p, (gh, gw) = self.precond, self.vector_precond, self.patch_size, self.grid
        device = x_sigma.device
        clean = cond.row_mask(b).to(device).long()  # (B, T)
        frame_bias = (self.frame_embed[None] + self.role_embed(cond.frame_roles.to(device))[None]
                      + self.clean_embed(clean) + self.sigma_embed(pre.c_noise(sigma)))  # (B, T, dim)
        # frames are read with unbind and written with stack: the same values as slicing and assigning frame by
        # frame, whose backward allocates and adds a full-size gradient per frame (a third of a CPU step)
        frames, sigmas, biases = x_sigma.unbind(1), sigma.unbind(1), frame_bias.unbind(1)  # T x (B, C, H, W), (B,)
        tokens, spans, inputs = [], [], {}
        for f, kind in enumerate(kinds):
            s = sigmas[f]  # (B,)
            if kind == "blank":
                continue
            if kind == "vector":
                length = lengths[f]
                counts = copy_counts(length, c * h * w, device).to(x_sigma.dtype)
                s_eff = s[:, None] / counts.sqrt()  # (B, L): the noise left on the average of the copies
                mean = extract(frames[f], length)  # (B, L)
                inputs[f] = (mean, s_eff)
                padded = nn.functional.pad(pre_v.c_in(s_eff) * mean, (0, self.max_vector_length - length))
                token = padded @ self.vector_in[f] + self.vector_in_bias[f]  # (B, dim)
                tokens.append(token[:, None] + biases[f][:, None])
            else:
                x_in = pre.c_in(s)[:, None, None, None] * frames[f]
                patches = x_in.reshape(b, c, gh, p, gw, p).permute(0, 2, 4, 1, 3, 5).reshape(b, gh * gw, c * p * p)
                tokens.append(self.patch_in(patches) + self.patch_embed[None] + biases[f][:, None])
            spans.append((f, tokens[-1].shape[1]))
        text, text_pad = self._text_tokens(cond, b, device)
        if self.instruction_bias is not None:  # the instruction on every frame token, as sigma (instruction_bias)
            texts = cond.text if cond.text is not None else [""] * b  # known: _text_tokens refused the others
            ids = torch.tensor([self.instruction_index[normalise_instruction(t)] for t in texts], device=device)
            tokens = [token + self.instruction_bias(ids)[:, None] for token in tokens]
        seq = torch.cat([text, *tokens], dim=1)
        pad = torch.cat([text_pad, torch.zeros(b, seq.shape[1] - text.shape[1], dtype=torch.bool, device=device)], 1)
        if self.text_film is None:
            out = self.norm(self.blocks(seq, src_key_padding_mask=pad))
        else:
            out = self.norm(self._film_blocks(seq, pad, text, text_pad))
        blank = x_sigma.new_zeros(b, c, h, w)  # blank frames: zeros (conditioning; replaced by the clean frame)
        denoised = [blank] * t
        start = text.shape[1]
        for f, num in spans:
            hidden = out[:, start:start + num]
            start += num
            s = sigmas[f]
            if kinds[f] == "vector":
                mean, s_eff = inputs[f]
                length = lengths[f]
                raw = (hidden[:, 0] @ self.vector_out[f] + self.vector_out_bias[f])[:, :length]
                vector = pre_v.c_skip(s_eff) * mean + pre_v.c_out(s_eff) * raw
                denoised[f] = inject(vector, (c, h, w))
            else:
                raw = self.patch_out(hidden).reshape(b, gh, gw, c, p, p).permute(0, 3, 1, 4, 2, 5).reshape(b, c, h, w)
                denoised[f] = (pre.c_skip(s)[:, None, None, None] * frames[f]
                               + pre.c_out(s)[:, None, None, None] * raw)
        return torch.stack(denoised, dim=1)  # (B, T, C, H, W)


DEFAULT_VECTOR_SIGMA_DATA = 0.05  # EDM's vector frames: measured best of 0.5, 0.15, 0.05 (ReferenceDenoiser)


def vector_preconditioning(preconditioning: Preconditioning, vector_sigma_data: float | None) -> Preconditioning:
    """The parameterisation of the vector frames: ``vector_sigma_data`` if given, else under EDM the spread
    :data:`DEFAULT_VECTOR_SIGMA_DATA`, under a parameterisation with a fixed spread (rectified flow) its own."""
    if vector_sigma_data is not None:
        return preconditioning.with_sigma_data(vector_sigma_data)
    if isinstance(preconditioning, EDMPreconditioning):
        return preconditioning.with_sigma_data(DEFAULT_VECTOR_SIGMA_DATA)
    return preconditioning


class ReferenceDenoiser(nn.Module):
    """EDM-preconditioned :class:`FrameTransformer`; a :class:`Denoiser` that trains on 2 CPU cores.

    Defaults match the shipped shards: 64 x 64 images through the space-to-depth codec (factor 8) give
    192 x 8 x 8 frames; 7 frames (the scene-only layout); 2 x 2 patches give 16 tokens per image frame and each
    vector frame is one token.

    Args:
        num_frames, frame_channels, frame_height, frame_width: the latent sequence's T, C, H, W.
        patch_size: side of the square patch of an image frame's token.
        dim, depth, num_heads: transformer width, layers and heads.
        sigma_data: EDM's data standard deviation (set by :class:`SCVCModule` from its own ``sigma_data``); None:
            0.5, or the ``preconditioning``'s own.
        preconditioning: the parameterisation (:mod:`scvc_lightning.preconditioning`; default EDM at
            ``sigma_data``, exactly the functions of :mod:`scvc_lightning.edm`).
        text_vocab_size, max_text_tokens: hashed-word instruction embedding.
        instructions: instead, one learned embedding per instruction of this list (the training tasks'; a
            multi-task policy at this scale, issue 20); any other instruction is refused by name.
        instruction_bias: with ``instructions``, also add a learned per-instruction vector to every frame token
            (as the noise level is), not only one token the others may attend to. Tasks that share a scene (two
            libero_spatial tasks with the same two bowls) differ only in the instruction.
        text_film: FiLM from the instruction: the mean of its tokens (the learned instruction token, the hashed
            words or the projected precomputed embeddings) scales and shifts the residual stream before every
            block, a per-block ``(1 + gamma, beta)`` learned from zero (the network starts as the one without).
            Conditioning every layer, not only a token the others may attend to, is how image-based multi-task
            policies make the instruction steer (tasks that share a scene, issue 28).
        text_embed_dim: width of precomputed text embeddings (``text_embeddings`` in the batch, e.g. the T5 cache
            of ``scvc embed`` that ``data.text_cache`` attaches), if used; a batch with them conditions on them
            instead of the hashed words.
        text_pooling: how those embeddings enter: ``"tokens"`` (default) projects every one of the L positions to
            a token; ``"mean"`` projects their mean over the instruction's tokens (``text_mask``) to ONE token,
            which keeps a 512-token T5 embedding from multiplying the sequence of a small network.
        max_vector_length: the longest vector a vector frame may hold (the 16 x 7 action chunk: 112).
        vector_sigma_data: the data spread the vector frames are preconditioned for (None: under EDM
            :data:`DEFAULT_VECTOR_SIGMA_DATA`, under rectified flow, whose spread is 1 by construction, its own). EDM's
            skip weight ``c_skip`` is the optimal linear shrinkage of the noisy input for data of that spread; a
            strongly conditioned target (an action chunk given the observation) spreads much less than its
            marginal, and preconditioning for the marginal makes the network cancel a large skip term instead.
            Measured on the shipped shards (1,000 steps, docs/results.md): sampled-chunk MAE 0.41 at 0.5, 0.22 at
            0.15, 0.19 at 0.05.
    """

    def __init__(
        self,
        num_frames: int = 7,
        frame_channels: int = 192,
        frame_height: int = 8,
        frame_width: int = 8,
        patch_size: int = 2,
        dim: int = 128,
        depth: int = 4,
        num_heads: int = 4,
        sigma_data: float | None = None,
        text_vocab_size: int = 4096,
        max_text_tokens: int = 16,
        text_embed_dim: int | None = None,
        max_vector_length: int = 128,
        vector_sigma_data: float | None = None,
        preconditioning: Preconditioning | None = None,
        instructions: list[str] | None = None,
        instruction_bias: bool = False,
        text_pooling: Literal["tokens", "mean"] = "tokens",
        text_film: bool = False,
    ) -> None:
        super().__init__()
        if preconditioning is None:
            preconditioning = EDMPreconditioning(0.5 if sigma_data is None else sigma_data)
        elif sigma_data is not None and float(sigma_data) != preconditioning.sigma_data:
            raise ValueError(f"ReferenceDenoiser: sigma_data={sigma_data} but {preconditioning!r} has sigma_data "
                             f"{preconditioning.sigma_data}; leave sigma_data unset (null)")
        self.preconditioning = preconditioning
        self.sigma_data = preconditioning.sigma_data
        self.frame_shape = (frame_channels, frame_height, frame_width)
        self.num_frames = num_frames
        self.network = FrameTransformer(num_frames, frame_channels, frame_height, frame_width, patch_size, dim, depth,
                                        num_heads, text_vocab_size, max_text_tokens, text_embed_dim,
                                        max_vector_length, preconditioning,
                                        vector_preconditioning(preconditioning, vector_sigma_data), instructions,
                                        instruction_bias, text_pooling, text_film)

    def forward(self, x_sigma: torch.Tensor, sigma: torch.Tensor, cond: Conditioning) -> torch.Tensor:
        return self.network(x_sigma, sigma, cond)

    def check_instructions(self, texts: set[str] | list[str]) -> None:
        """With a per-instruction embedding, refuse training data whose instructions it has no embedding for."""
        known = self.network.instruction_index
        if self.network.instruction_embed is None:
            return
        unknown = sorted(t for t in texts if normalise_instruction(t) not in known)
        if unknown:
            raise UnknownInstructionError(f"the training shards' instructions {unknown} are not among the "
                                          f"denoiser's instructions {self.network.instructions}; add them to "
                                          "model.denoiser.init_args.instructions")
