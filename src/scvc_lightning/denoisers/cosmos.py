"""Cosmos-Predict2's transformer (diffusers' ``CosmosTransformer3DModel``) behind the :class:`Denoiser` protocol.

The network is diffusers' own, called through its own forward, the way ``Cosmos2VideoToWorldPipeline`` calls it at
every denoising step:

- layout: the package's latents (B, T, C, H, W) go in as diffusers' (B, C, T, H, W) and come back the same way;
- per-frame timesteps (B, 1, T, 1, 1): every frame carries ``c_noise`` of its own level, so the clean conditioning
  frames sit at their own small level (``sigma_conditioning``; Predict2's 1e-4 gives t = 1e-4 / (1 + 1e-4));
- conditioning latents enter unscaled (``unscaled_conditioning``), the generated frames as ``c_in x``;
- ``condition_mask`` (B, 1, T, H, W): ones on the clean frames, concatenated by the network as one more input
  channel (so its ``in_channels`` is the latent channels + 1); ``padding_mask`` (1, 1, H, W): zeros, nothing padded;
- text: ``encoder_hidden_states`` are the precomputed ``text_embeddings`` of the batch (B, L, E), e.g. Predict2's
  T5-XXL embeddings (E = 1024) computed once by the user. A configuration that needs them refuses to run without;
  ``missing_text: zeros`` gives every row L zero embeddings instead (Predict2 zeroes the embeddings past a prompt's
  end), for training without instructions;
- the output F becomes the x0 prediction ``c_skip x + c_out F`` with the configured parameterisation (default
  Predict2's rectified flow, :class:`~scvc_lightning.preconditioning.RectifiedFlowPreconditioning`).

``tests/denoisers/test_cosmos.py`` holds this to the pipeline: the package's Euler sampler over this denoiser and
the pipeline's denoising loop over the same transformer give the same latents.
"""

from __future__ import annotations

from typing import Any, Literal, Mapping

import torch
from torch import nn

from scvc_lightning.denoisers.base import Conditioning
from scvc_lightning.preconditioning import Preconditioning, RectifiedFlowPreconditioning

# A randomly initialised Cosmos transformer small enough to train on 2 CPU cores (about 40 k parameters with
# frame_channels 16). Any key is overridden by ``transformer`` in the config; the rest are diffusers' defaults.
TINY_TRANSFORMER: dict[str, Any] = {
    "num_attention_heads": 2,
    "attention_head_dim": 16,
    "num_layers": 2,
    "mlp_ratio": 2.0,
    "text_embed_dim": 16,
    "adaln_lora_dim": 8,
    "max_size": (16, 64, 64),
    "patch_size": (1, 2, 2),
    "rope_scale": (1.0, 1.0, 1.0),
    "concat_padding_mask": True,
    "extra_pos_embed_type": None,
}


class CosmosPredict2Denoiser(nn.Module):
    """diffusers' ``CosmosTransformer3DModel`` as a :class:`~scvc_lightning.denoisers.base.Denoiser`.

    Args:
        frame_channels: C of the latent frames (the Wan VAE's 16). A random transformer gets ``in_channels`` C + 1
            (the condition-mask channel) and ``out_channels`` C; a pretrained one must have them.
        transformer: ``CosmosTransformer3DModel`` constructor arguments over :data:`TINY_TRANSFORMER` for a randomly
            initialised network (weights drawn from ``seed``; nothing is read or downloaded).
        pretrained: instead, a diffusers model directory or hub id (e.g. a local copy of
            ``nvidia/Cosmos-Predict2-2B-Video2World``), loaded with ``from_pretrained``.
        subfolder: the transformer's folder inside ``pretrained`` (diffusers' pipeline layout: ``transformer``).
        local_files_only: never download for ``pretrained`` (a hub id then needs the local cache).
        preconditioning: the parameterisation (default Predict2's rectified flow; EDM for training from scratch).
        missing_text: ``"error"`` (default) refuses a batch without ``text_embeddings``; ``"zeros"`` feeds
            ``num_text_tokens`` zero embeddings instead.
        num_text_tokens: L of those zero embeddings.
        fps: frames per second given to the network's rotary embedding (default 16, what diffusers'
            ``Cosmos2VideoToWorldPipeline`` passes). diffusers rescales the temporal RoPE positions by 24 / fps
            whenever an fps is given; the released Cosmos Policy and the Predict2-2B line it was post-trained from
            were trained with that modulation off (``rope_enable_fps_modulation=False``, NVlabs/cosmos-policy
            ``_src/predict2/configs/video2world/experiment/resume_text2world/stage3_2B_ablation.py``), so configs
            that load their weights set ``fps: null`` (``configs/cosmos/policy_libero.yaml``). The default stays
            the pipeline's, which the tiny random configs and the pipeline-equivalence test use.
        unscaled_conditioning: feed the clean conditioning frames as they are (Predict2), not ``c_in x``.
        gradient_checkpointing: recompute each transformer block in the backward pass (diffusers'
            ``enable_gradient_checkpointing``): less activation memory for a 2B model, one config line.
        seed: seeds the random initialisation of ``transformer``.
    """

    def __init__(
        self,
        frame_channels: int | None = None,
        transformer: Mapping[str, Any] | None = None,
        pretrained: str | None = None,
        subfolder: str | None = "transformer",
        local_files_only: bool = False,
        preconditioning: Preconditioning | None = None,
        missing_text: Literal["error", "zeros"] = "error",
        num_text_tokens: int = 1,
        fps: float | None = 16.0,
        unscaled_conditioning: bool = True,
        gradient_checkpointing: bool = False,
        seed: int = 0,
    ) -> None:
        super().__init__()
        from scvc_lightning import diffusers_backend

        if missing_text not in ("error", "zeros"):
            raise ValueError(f"CosmosPredict2Denoiser: missing_text must be 'error' or 'zeros', got {missing_text!r}")
        if num_text_tokens < 1:
            raise ValueError(f"CosmosPredict2Denoiser: num_text_tokens must be >= 1, got {num_text_tokens}")
        cls = diffusers_backend.transformer_class()
        if pretrained is not None:
            if transformer:
                raise ValueError("CosmosPredict2Denoiser: give `pretrained` or `transformer`, not both (a pretrained "
                                 "model brings its own configuration)")
            self.transformer = diffusers_backend.load_pretrained(cls, pretrained, subfolder, local_files_only)
        else:
            channels = 16 if frame_channels is None else int(frame_channels)
            config = {**TINY_TRANSFORMER, "in_channels": channels + 1, "out_channels": channels,
                      **dict(transformer or {})}
            self.transformer = diffusers_backend.build_model(cls, config, seed)
        self.config = dict(self.transformer.config)
        channels = int(self.config["out_channels"])
        if frame_channels is not None and int(frame_channels) != channels:
            raise ValueError(f"CosmosPredict2Denoiser: frame_channels={frame_channels} but the transformer outputs "
                             f"{channels} channels (out_channels); set frame_channels to {channels} or drop it")
        if int(self.config["in_channels"]) != channels + 1:
            raise ValueError(
                f"CosmosPredict2Denoiser: the transformer takes in_channels={self.config['in_channels']} but a "
                f"Video2World network takes the {channels} latent channels plus the condition-mask channel "
                f"({channels + 1}); set transformer.in_channels to {channels + 1}")
        if int(self.config["patch_size"][0]) != 1:
            raise ValueError(f"CosmosPredict2Denoiser: patch_size {tuple(self.config['patch_size'])} patches time; "
                             "per-frame timesteps need a temporal patch of 1 (Predict2's (1, 2, 2))")
        self.frame_channels = channels
        self.preconditioning = preconditioning if preconditioning is not None else RectifiedFlowPreconditioning()
        self.sigma_data = self.preconditioning.sigma_data
        self.missing_text, self.num_text_tokens = missing_text, int(num_text_tokens)
        self.fps, self.unscaled_conditioning = fps, unscaled_conditioning
        self.text_dim = int(self.config["crossattn_proj_in_channels"] if self.config.get("use_crossattn_projection")
                            else self.config["text_embed_dim"])
        if gradient_checkpointing:
            self.transformer.enable_gradient_checkpointing()

    # ---- what the configuration can take ----------------------------------------------------------------------
    def check_latents(self, num_frames: int, frame_shape: tuple[int, int, int], layout: str = "") -> None:
        """Refuse a latent sequence (T frames of C x H x W) this transformer cannot take, naming the setting."""
        c, h, w = (int(v) for v in frame_shape)
        _, p_h, p_w = (int(v) for v in self.config["patch_size"])
        max_t, max_h, max_w = (int(v) for v in self.config["max_size"])
        where = f"the frame layout {layout} " if layout else ""
        shape = f"(T, C, H, W) = ({num_frames}, {c}, {h}, {w})"
        if c != self.frame_channels:
            raise ValueError(f"{where}gives latent frames {shape}, but the Cosmos transformer takes C = "
                             f"{self.frame_channels} channels (out_channels; in_channels {self.frame_channels + 1} with "
                             "the condition mask); match the codec's latent channels or model.denoiser.init_args."
                             "frame_channels / transformer.out_channels")
        if num_frames > max_t:
            raise ValueError(f"{where}has {num_frames} latent frames {shape}, more than the Cosmos transformer's "
                             f"max_size[0] = {max_t}; raise model.denoiser.init_args.transformer.max_size")
        if h % p_h or w % p_w:
            raise ValueError(f"{where}gives latent frames {shape} whose H x W is not divisible by the transformer's "
                             f"patch_size {tuple(self.config['patch_size'])}; render images whose latent size is a "
                             f"multiple of ({p_h}, {p_w}) (with the Wan VAE: image sides a multiple of {8 * p_h})")
        if h > max_h or w > max_w:
            raise ValueError(f"{where}gives latent frames {shape} larger than the transformer's max_size "
                             f"{tuple(self.config['max_size'])}; render smaller images or raise "
                             "model.denoiser.init_args.transformer.max_size")

    def _text(self, cond: Conditioning, batch: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        emb = cond.text_embeddings
        if emb is None:
            if self.missing_text == "error":
                raise ValueError(
                    f"CosmosPredict2Denoiser: this configuration needs precomputed text embeddings (batch key "
                    f"'text_embeddings', (B, L, {self.text_dim}): the encoder_hidden_states of the transformer, "
                    "e.g. Predict2's T5-XXL embeddings), and the batch has none; add them to the batch, or set "
                    "model.denoiser.init_args.missing_text: zeros to train without instructions")
            return torch.zeros(batch, self.num_text_tokens, self.text_dim, device=device, dtype=dtype)
        if emb.dim() != 3 or emb.shape[0] != batch or emb.shape[-1] != self.text_dim:
            raise ValueError(f"CosmosPredict2Denoiser: text_embeddings must be (B, L, E) = ({batch}, L, "
                             f"{self.text_dim}), got {tuple(emb.shape)}")
        return emb.to(device=device, dtype=dtype)

    # ---- the denoiser ---------------------------------------------------------------------------------------------
    def forward(self, x_sigma: torch.Tensor, sigma: torch.Tensor, cond: Conditioning) -> torch.Tensor:
        b, t, c, h, w = x_sigma.shape
        if sigma.shape != (b, t):
            raise ValueError(f"sigma must be per frame (B, T) = {(b, t)}, got {tuple(sigma.shape)} "
                             "(scvc_lightning.edm.frame_sigma builds it)")
        self.check_latents(t, (c, h, w))
        pre = self.preconditioning
        device = x_sigma.device
        dtype = self.transformer.dtype
        clean = cond.row_mask(b).to(device)  # (B, T) bool
        s = sigma.to(x_sigma.dtype)[..., None, None, None]  # (B, T, 1, 1, 1)
        x_in = pre.c_in(s) * x_sigma
        if self.unscaled_conditioning:
            x_in = torch.where(clean[..., None, None, None], x_sigma, x_in)
        timestep = pre.c_noise(sigma).reshape(b, 1, t, 1, 1)
        condition_mask = clean.to(dtype)[:, None, :, None, None].expand(b, 1, t, h, w)
        padding_mask = x_sigma.new_zeros(1, 1, h, w, dtype=dtype)
        raw = self.transformer(
            hidden_states=x_in.permute(0, 2, 1, 3, 4).to(dtype),  # (B, C, T, H, W)
            timestep=timestep.to(dtype),
            encoder_hidden_states=self._text(cond, b, device, dtype),
            fps=self.fps,
            condition_mask=condition_mask,
            padding_mask=padding_mask,
            return_dict=False,
        )[0]
        raw = raw.permute(0, 2, 1, 3, 4).to(x_sigma.dtype)  # back to (B, T, C, H, W)
        return pre.c_skip(s) * x_sigma + pre.c_out(s) * raw
