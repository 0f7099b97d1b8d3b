"""The Wan 2.1 VAE (diffusers' ``AutoencoderKLWan``) as a frame codec: one image <-> one latent frame.

The Wan VAE is a causal video autoencoder: a video of 1 + 4k frames becomes 1 + k latent frames, the first frame
alone and every later latent frame from 4 images. Cosmos Policy fills each latent frame of its sequence with one
image repeated 4 times after a blank first frame. The frame-codec protocol maps one image to one latent frame, so
:class:`WanVAECodec` encodes every image on its own as that sequence begins: the 5-frame video
``[blank, image, image, image, image]`` gives 2 latent frames, and the second is the image's latent frame. The blank
is a black image (uint8 0, -1 after scaling).

Because the VAE is causal, this equals the latent frame of the first image after the blank in a whole Cosmos
Policy sequence exactly; a later image's latent frame in a whole sequence also carries the frames before it,
which per-image encoding leaves out (method-notes: "raw image latents at those positions may legitimately differ
in a causal video tokenizer"). In exchange every image has one latent whatever its position, so a pair's shared
images give identical latents in both branches and latents can be computed once and stored in the shards
(``scvc render`` with ``latents``).

Latents are normalised per channel with the VAE's own statistics, ``(z - latents_mean) / latents_std``, as
``Cosmos2VideoToWorldPipeline`` prepares its conditioning latents (sigma_data 1); ``decode`` undoes it, decodes the
same 2-frame latent video and averages the 4 decoded copies of the image. Encoding takes the posterior's mode, so
it is deterministic. The VAE is frozen: a codec is part of the data, never trained.
"""

from __future__ import annotations

import hashlib
from typing import Any, Mapping

import torch
from torch import nn

REPEATS = 4  # images per latent frame after the first (Wan 2.1's temporal compression)

# A randomly initialised Wan VAE small enough for CPU tests (spatial factor 8, temporal 4, z_dim 16 like Wan 2.1);
# ``config`` overrides any key, the rest are diffusers' defaults (including Wan 2.1's latents_mean / latents_std).
TINY_VAE: dict[str, Any] = {
    "base_dim": 8,
    "z_dim": 16,
    "dim_mult": [1, 1, 1, 1],
    "num_res_blocks": 1,
    "temperal_downsample": [False, True, True],
}


class WanVAECodec(nn.Module):
    """diffusers' ``AutoencoderKLWan`` as a :class:`~scvc_lightning.latents.FrameCodec` (module docstring).

    Args:
        pretrained: a diffusers model directory or hub id holding the VAE (e.g. a local copy of
            ``nvidia/Cosmos-Predict2-2B-Video2World``), loaded with ``from_pretrained``.
        subfolder: the VAE's folder inside ``pretrained`` (diffusers' pipeline layout: ``vae``).
        local_files_only: never download for ``pretrained``.
        config: instead, ``AutoencoderKLWan`` constructor arguments over :data:`TINY_VAE` for a randomly
            initialised VAE (weights drawn from ``seed``; nothing is read or downloaded).
        seed: seeds that random initialisation.
    """

    def __init__(self, pretrained: str | None = None, subfolder: str | None = "vae", local_files_only: bool = False,
                 config: Mapping[str, Any] | None = None, seed: int = 0) -> None:
        super().__init__()
        from scvc_lightning import diffusers_backend

        cls = diffusers_backend.vae_class()
        if pretrained is not None:
            if config:
                raise ValueError("WanVAECodec: give `pretrained` or `config`, not both (a pretrained VAE brings its "
                                 "own configuration)")
            vae = diffusers_backend.load_pretrained(cls, pretrained, subfolder, local_files_only)
        else:
            vae = diffusers_backend.build_model(cls, {**TINY_VAE, **dict(config or {})}, seed)
        cfg = vae.config
        if cfg.get("patch_size") is not None:
            raise ValueError(f"WanVAECodec: the VAE patchifies its input (patch_size={cfg['patch_size']}, a Wan 2.2 "
                             "VAE); this codec is for the Wan 2.1 VAE that Cosmos-Predict2 uses")
        if list(cfg["temperal_downsample"]).count(True) != 2:
            raise ValueError(f"WanVAECodec: temperal_downsample {list(cfg['temperal_downsample'])} does not compress "
                             f"{REPEATS} frames into one latent frame; use Wan 2.1's (two True entries)")
        self.vae = vae.eval().requires_grad_(False)
        self.factor = 2 ** len(cfg["temperal_downsample"])  # spatial, as Cosmos2VideoToWorldPipeline computes it
        self.latent_channels = int(cfg["z_dim"])
        self.register_buffer("latents_mean", torch.tensor(list(cfg["latents_mean"]), dtype=torch.float32))
        self.register_buffer("latents_std", torch.tensor(list(cfg["latents_std"]), dtype=torch.float32))
        if self.latents_mean.numel() != self.latent_channels or self.latents_std.numel() != self.latent_channels:
            raise ValueError(f"WanVAECodec: latents_mean / latents_std have {self.latents_mean.numel()} / "
                             f"{self.latents_std.numel()} entries but the VAE has z_dim {self.latent_channels}")
        self.description = {"codec": "WanVAECodec", "pretrained": pretrained, "subfolder": subfolder if pretrained
                            else None, "config": None if pretrained else {**TINY_VAE, **dict(config or {})},
                            "seed": None if pretrained else seed}

    def train(self, mode: bool = True) -> "WanVAECodec":
        super().train(mode)
        self.vae.eval()  # frozen: no dropout or other training-mode behaviour, ever
        return self

    def latent_shape(self, image_height: int, image_width: int) -> tuple[int, int, int]:
        if image_height % self.factor or image_width % self.factor:
            raise ValueError(f"image size {image_height}x{image_width} is not divisible by the Wan VAE's spatial "
                             f"factor {self.factor}; render images whose sides are a multiple of {self.factor} "
                             "(configs/render.yaml: render.image_size)")
        return self.latent_channels, image_height // self.factor, image_width // self.factor

    def _stats(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        shape = (1, -1, 1, 1)
        return self.latents_mean.to(like).reshape(shape), self.latents_std.to(like).reshape(shape)

    @torch.no_grad()
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (N, 3, H, W) -> normalised latent frames float32 (N, C, H / 8, W / 8)."""
        if images.dtype != torch.uint8:
            raise TypeError(f"WanVAECodec.encode takes uint8 images, got {images.dtype}")
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"WanVAECodec.encode takes images (N, 3, H, W), got shape {tuple(images.shape)}")
        self.latent_shape(images.shape[-2], images.shape[-1])
        dtype = self.vae.dtype
        x = images.to(dtype) / 127.5 - 1.0  # [-1, 1], as the pipeline's VideoProcessor scales
        blank = torch.full_like(x, -1.0)
        video = torch.stack([blank] + [x] * REPEATS, dim=2)  # (N, 3, 1 + 4, H, W)
        z = self.vae.encode(video).latent_dist.mode()[:, :, 1]  # the image's latent frame (N, C, h, w)
        mean, std = self._stats(z)
        return ((z - mean) / std).float()

    @torch.no_grad()
    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Normalised latent frames (N, C, h, w) -> uint8 images (N, 3, 8 h, 8 w)."""
        dtype = self.vae.dtype
        mean, std = self._stats(latents.to(dtype))
        z = latents.to(dtype) * std + mean
        n, _, h, w = z.shape
        blank = torch.full((n, 3, 1, h * self.factor, w * self.factor), -1.0, device=z.device, dtype=dtype)
        z_blank = self.vae.encode(blank).latent_dist.mode()  # (N, C, 1, h, w)
        video = self.vae.decode(torch.cat([z_blank, z[:, :, None]], dim=2)).sample  # (N, 3, 1 + 4, H, W)
        image = video[:, :, 1:].float().mean(2).clamp(-1.0, 1.0)
        return ((image + 1.0) * 127.5).round().to(torch.uint8)

    def fingerprint(self) -> str:
        """sha256 over the VAE's weights and statistics: which latents this codec makes (stored in shard indexes)."""
        h = hashlib.sha256()
        for name, tensor in sorted(self.state_dict().items()):
            h.update(name.encode())
            h.update(tensor.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
        return h.hexdigest()
