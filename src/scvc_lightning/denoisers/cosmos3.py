"""Cosmos3's omni transformer with native action tokens (diffusers' ``Cosmos3OmniTransformer``, ``action_gen``) as a
block denoiser: the video latents and the action chunk are two blocks of one output (paper Sec. III's Y_C and Y_I).

Cosmos3 generates actions itself: beside the video latents it denoises action tokens, one per control step, with
their own input and output projections per embodiment domain (``DomainAwareLinear``), in one joint sequence of text
(causal "understanding" tokens), video patches and action tokens. Its spec is
:meth:`~scvc_lightning.blocks.BlockSpec.cosmos3_policy`: the current scene (latent frame 0, clean, as the pipeline's
policy mode keeps it), the future scene (covariant) and the action block (K, A) (invariant). The objective sees
them packed (B, N) by :class:`~scvc_lightning.blocks.BlockLayout`; this denoiser takes that layout with every call
(the block-aware extension of the :class:`~scvc_lightning.denoisers.base.Denoiser` protocol):

    forward(x_sigma: (B, N), sigma: (B, N), cond: Conditioning, layout: BlockLayout) -> x0 prediction (B, N)

The network is diffusers' own, called through its own forward as ``Cosmos3OmniPipeline.__call__`` calls it in
policy mode at every denoising step (one item per call: the joint sequence has no batch axis, its attention runs
over every token of the sequence, so a batch is one call per row):

- flow matching: the pipeline's UniPC scheduler keeps ``x_t = (1 - t) x0 + t n`` and reads the network as the
  velocity ``n - x0`` (``prediction_type="flow_prediction"``): exactly the package's
  :class:`~scvc_lightning.preconditioning.RectifiedFlowPreconditioning` with ``t = sigma / (1 + sigma)``, so
  ``D = c_skip x + c_out F`` is the pipeline's ``x0 = x_t - t v``;
- timesteps: the pipeline passes ``t * num_train_timesteps`` (its scheduler's 1000) for every noisy token and the
  transformer multiplies by its ``timestep_scale`` (0.001); clean tokens (the conditioning frame, a rollout row's
  action chunk) get no timestep embedding and no prediction, and enter unscaled;
- text tokens: the instruction as token ids of the pipeline's tokenizer, in the structured action caption that
  ``tokenize_prompt`` builds in policy mode (:func:`policy_caption`, the chat template with the video system
  prompt, then the end-of-text and ``<|vision_start|>`` ids); a tiny random model without a tokenizer hashes words;
- packing and positions: text, then video patches (``latent_patch_size``), then the action tokens, with the
  pipeline's own 3D mRoPE builders (text positions, the video grid after the modality margin, the action tokens on
  the video's time axis, one per control step);
- actions: the (K, A) block padded with zeros to the model's ``action_dim`` on the way in and cut back to A on the
  way out (the pipeline pads its raw actions and zeroes the padding), in the embodiment domain ``domain_id``;
- no classifier-free guidance (guidance 1: the conditional pass only), as Cosmos Policy samples.

``tests/denoisers/test_cosmos3.py`` holds this to diffusers: the denoiser's output equals the transformer called
with the sequence the pipeline's own segment builders lay out, on the same inputs.
"""

from __future__ import annotations

import json
import math
import zlib
from typing import Any, Mapping

import torch
from torch import nn

from scvc_lightning.blocks import SOURCES, BlockLayout, FrameRole
from scvc_lightning.denoisers.base import Conditioning
from scvc_lightning.errors import SCVCError
from scvc_lightning.preconditioning import Preconditioning, RectifiedFlowPreconditioning

# A randomly initialised Cosmos3 transformer small enough to train on 2 CPU cores (about 120 k parameters with
# frame_channels 192, the space-to-depth latents of 64 x 64 images). Any key is overridden by ``transformer`` in
# the config; the rest are diffusers' defaults (Cosmos3's own: base_fps 24, fps modulation, the mRoPE margin).
TINY_TRANSFORMER: dict[str, Any] = {
    "head_dim": 16,
    "hidden_size": 32,
    "intermediate_size": 64,
    "num_attention_heads": 2,
    "num_key_value_heads": 1,
    "num_hidden_layers": 2,
    "latent_patch_size": 2,
    "vocab_size": 256,
    "rope_axes_dim": [4, 2, 2],  # head_dim / 2 frequencies split over (t, h, w)
    "action_gen": True,
    "action_dim": 8,             # the 7-D OSC_POSE chunk padded by one zero channel, as the pipeline pads
    "num_embodiment_domains": 8,
}
LIBERO_DOMAIN_ID = 5  # "libero" in diffusers' Cosmos3 embodiment table (pipeline_cosmos3_omni)
VIEW_POINTS = ("ego_view", "third_person_view", "wrist_view", "concat_view")
# The framing sentences the pipeline writes into the caption's cinematography field, per view point.
VIEW_POINT_FRAMING = {
    "ego_view": "This video is captured from a first-person perspective looking at the scene.",
    "third_person_view": "This video is captured from a third-person perspective looking towards the agent from the "
                         "front.",
    "wrist_view": "This video is captured from a wrist-mounted camera.",
    "concat_view": "This video contains concatenated views from multiple camera perspectives.",
}
VIDEO_SYSTEM_PROMPT = "You are a helpful assistant who will generate videos from a give prompt."  # sic, the model's
VISION_START_TOKEN = "<|vision_start|>"


class Cosmos3LayoutError(SCVCError, ValueError):
    """A block layout the Cosmos3 transformer cannot take; the message names the entry and the fix."""


def policy_caption(description: str, *, view_point: str | None, num_frames: int, fps: float, height: int,
                   width: int) -> str:
    """The structured action caption Cosmos3 was trained on, for one instruction (what ``Cosmos3OmniPipeline.
    tokenize_prompt`` builds in an action mode): JSON with the framing of ``view_point``, the instruction as the one
    action over the clip, its duration, fps, resolution and nearest aspect ratio."""
    seconds = num_frames / fps if fps > 0 else 0.0
    finite = seconds >= 0 and math.isfinite(seconds)
    end = round(seconds) if finite else 0
    minutes, secs = divmod(end, 60)
    text = description.strip()
    if text and not text.endswith((".", "!", "?")):
        text += "."
    caption: dict[str, Any] = {}
    if view_point is not None and view_point in VIEW_POINT_FRAMING:
        caption["cinematography"] = {"framing": VIEW_POINT_FRAMING[view_point]}
    ratio = width / height if height > 0 else 1.0
    aspect = min(("1,1", "4,3", "3,4", "16,9", "9,16"),
                 key=lambda r: abs(int(r.split(",")[0]) / int(r.split(",")[1]) - ratio))
    caption["actions"] = [{"time": f"0:00-{minutes}:{secs:02d}", "description": text}]
    caption["duration"] = f"{int(seconds) if finite else 0}s"
    caption["fps"] = float(fps)
    caption["resolution"] = {"H": int(height), "W": int(width)}
    caption["aspect_ratio"] = aspect
    return json.dumps(caption)


class Cosmos3Denoiser(nn.Module):
    """diffusers' ``Cosmos3OmniTransformer`` with action generation as a block denoiser (module docstring).

    Args:
        frame_channels: C of the video latent frames (the transformer's ``latent_channel``; Cosmos3's Wan 2.2 VAE
            has 48). A random transformer gets ``latent_channel`` C and ``patch_latent_dim`` p * p * C.
        transformer: ``Cosmos3OmniTransformer`` constructor arguments over :data:`TINY_TRANSFORMER` for a randomly
            initialised network (weights drawn from ``seed``; nothing is read or downloaded).
        pretrained: instead, a diffusers model directory (e.g. a local copy of ``nvidia/Cosmos3-Nano``), loaded
            with ``from_pretrained``; its transformer must have ``action_gen``.
        subfolder: the transformer's folder inside ``pretrained`` (the pipeline layout: ``transformer``).
        local_files_only: never download (default): ``pretrained`` and ``tokenizer`` are local directories.
        tokenizer: the pipeline's text tokenizer directory (``text_tokenizer`` of the pipeline layout). Required
            with ``pretrained``; without it (a random transformer) instruction words are hashed into the vocabulary.
        preconditioning: the parameterisation (default the pipeline's flow matching, rectified flow in sigma).
        domain_id: the embodiment domain whose action projections are used (default 5, ``libero`` in diffusers'
            table; DROID is 8).
        fps: control steps per second (robosuite's and LIBERO's 20 Hz): one action token per control step, and
            the time axis of the position ids and the caption.
        frame_stride: control steps between consecutive latent frames of the video block; None: the action chunk
            spread over the video (K / (T - 1)), which is Cosmos3's own 4 (its VAE's temporal compression) for its
            native K / 4 + 1 latent frames, and K for the shards' two images at t and t + K.
        temporal_compression, spatial_compression: the VAE's (Wan 2.2: 4 and 16), for positions and the caption's
            resolution.
        view_point: the caption's camera framing (one of :data:`VIEW_POINTS`; the agentview is a third-person view).
        num_train_timesteps: the scale of the pipeline's timesteps (its scheduler's ``num_train_timesteps``, 1000).
        gradient_checkpointing: recompute each decoder layer in the backward pass.
        seed: seeds the random initialisation of ``transformer``.
    """

    takes_blocks = True  # the module hands it the BlockLayout with every call

    def __init__(
        self,
        frame_channels: int | None = None,
        transformer: Mapping[str, Any] | None = None,
        pretrained: str | None = None,
        subfolder: str | None = "transformer",
        local_files_only: bool = True,
        tokenizer: str | None = None,
        preconditioning: Preconditioning | None = None,
        domain_id: int = LIBERO_DOMAIN_ID,
        fps: float = 20.0,
        frame_stride: float | None = None,
        temporal_compression: int = 4,
        spatial_compression: int = 16,
        view_point: str | None = "third_person_view",
        num_train_timesteps: int = 1000,
        gradient_checkpointing: bool = False,
        seed: int = 0,
    ) -> None:
        super().__init__()
        from scvc_lightning import diffusers_backend

        if view_point is not None and view_point not in VIEW_POINTS:
            raise ValueError(f"Cosmos3Denoiser: view_point must be one of {VIEW_POINTS} or None, got {view_point!r}")
        if not fps > 0:
            raise ValueError(f"Cosmos3Denoiser: fps must be > 0, got {fps}")
        if frame_stride is not None and not frame_stride > 0:
            raise ValueError(f"Cosmos3Denoiser: frame_stride must be > 0 or None, got {frame_stride}")
        cls = diffusers_backend.cosmos3_transformer_class()
        if pretrained is not None:
            if transformer:
                raise ValueError("Cosmos3Denoiser: give `pretrained` or `transformer`, not both (a pretrained model "
                                 "brings its own configuration)")
            if tokenizer is None:
                raise ValueError("Cosmos3Denoiser: a pretrained transformer reads instructions as its tokenizer's ids; "
                                 "set tokenizer to the pipeline's text_tokenizer directory (e.g. "
                                 "${oc.env:COSMOS3_NANO}/text_tokenizer)")
            self.transformer = diffusers_backend.load_pretrained(cls, pretrained, subfolder, local_files_only)
        else:
            given = dict(transformer or {})
            config = {**TINY_TRANSFORMER, **given}
            if "latent_channel" not in given:
                config["latent_channel"] = 192 if frame_channels is None else int(frame_channels)
            if "patch_latent_dim" not in given:
                config["patch_latent_dim"] = int(config["latent_patch_size"]) ** 2 * int(config["latent_channel"])
            self.transformer = diffusers_backend.build_model(cls, config, seed)
        self.config = dict(self.transformer.config)
        if not self.config.get("action_gen"):
            raise ValueError("Cosmos3Denoiser: the transformer has no action generation (action_gen false); use a "
                             "Cosmos3 checkpoint with action heads, or set transformer.action_gen: true")
        channels = int(self.config["latent_channel"])
        if frame_channels is not None and int(frame_channels) != channels:
            raise ValueError(f"Cosmos3Denoiser: frame_channels={frame_channels} but the transformer takes "
                             f"latent_channel={channels}; set frame_channels to {channels} or drop it")
        patch = int(self.config["latent_patch_size"])
        if int(self.config["patch_latent_dim"]) != patch * patch * channels:
            raise ValueError(f"Cosmos3Denoiser: patch_latent_dim {self.config['patch_latent_dim']} is not "
                             f"latent_patch_size^2 x latent_channel = {patch * patch * channels}")
        if not 0 <= int(domain_id) < int(self.config["num_embodiment_domains"]):
            raise ValueError(f"Cosmos3Denoiser: domain_id {domain_id} is outside the transformer's "
                             f"{self.config['num_embodiment_domains']} embodiment domains")
        self.frame_channels = channels
        self.action_dim = int(self.config["action_dim"])
        self.preconditioning = preconditioning if preconditioning is not None else RectifiedFlowPreconditioning()
        self.sigma_data = self.preconditioning.sigma_data
        self.domain_id = int(domain_id)
        self.fps, self.frame_stride = float(fps), None if frame_stride is None else float(frame_stride)
        self.temporal_compression, self.spatial_compression = int(temporal_compression), int(spatial_compression)
        self.view_point = view_point
        self.num_train_timesteps = int(num_train_timesteps)
        self.tokenizer = None if tokenizer is None else diffusers_backend.load_tokenizer(tokenizer, local_files_only)
        self._text_positions, self._grid_positions = diffusers_backend.cosmos3_position_ids()
        self._token_cache: dict[tuple, list[int]] = {}
        self._checked: set[BlockLayout] = set()
        if gradient_checkpointing:
            self.transformer.enable_gradient_checkpointing()

    # ---- what the configuration can take ----------------------------------------------------------------------
    def check_layout(self, layout: BlockLayout) -> None:
        """Refuse a block layout the transformer cannot take, naming the entry and the setting."""
        if layout in self._checked:
            return
        spec = layout.spec
        not_images = [f.name for f in spec.frames if SOURCES[f.source][0] != "image"]
        if not_images:
            raise Cosmos3LayoutError(
                f"Cosmos3Denoiser: frames {not_images} are not image frames; Cosmos3's video tokens are image latents "
                "only (its actions are a block of their own): use the cosmos3_policy block spec")
        actions = [b for b in spec.blocks if b.source == "action"]
        others = [b.name for b in spec.blocks if b.source != "action"]
        if len(actions) != 1 or others:
            raise Cosmos3LayoutError(
                f"Cosmos3Denoiser: the layout needs exactly one block of source 'action' (the action tokens) and no "
                f"other block; it has blocks {[b.name for b in spec.blocks]}")
        if not spec.frames[0].role is FrameRole.CONDITIONING or any(
                f.role is FrameRole.CONDITIONING for f in spec.frames[1:]):
            raise Cosmos3LayoutError("Cosmos3Denoiser: the policy layout keeps the first video latent frame clean "
                                     "(the observation) and generates the rest; make frame 0 the only conditioning "
                                     "frame")
        c = layout.frame_shape[0]
        if c != self.frame_channels:
            raise Cosmos3LayoutError(
                f"Cosmos3Denoiser: latent frames {layout.frame_shape} have C = {c} channels but the transformer takes "
                f"latent_channel = {self.frame_channels}; match the codec's latent channels or "
                "model.denoiser.init_args.frame_channels")
        shape = layout.block_shapes[spec.blocks.index(actions[0])]
        if len(shape) != 2 or shape[1] > self.action_dim:
            raise Cosmos3LayoutError(
                f"Cosmos3Denoiser: the action block {actions[0].name!r} has shape {shape}; it must be (K, A) with "
                f"A <= the transformer's action_dim {self.action_dim}")
        self._checked.add(layout)

    # ---- text --------------------------------------------------------------------------------------------------
    def token_ids(self, instruction: str | None, num_frames: int, height: int, width: int) -> list[int]:
        """The text token ids of one row: the pipeline's policy prompt through its tokenizer, or hashed words (a
        random transformer without a tokenizer); cached per instruction and clip."""
        key = (instruction, num_frames, height, width)
        cached = self._token_cache.get(key)
        if cached is not None:
            return cached
        vocab = int(self.config["vocab_size"])
        if self.tokenizer is None:
            # hashed lower-cased words, then stand-ins for the end-of-text and vision-start ids
            ids = [zlib.crc32(w.encode()) % (vocab - 2) for w in (instruction or "").lower().split()]
            ids += [vocab - 2, vocab - 1]
        else:
            caption = policy_caption(instruction or "", view_point=self.view_point, num_frames=num_frames,
                                     fps=self.fps, height=height, width=width)
            chat = [{"role": "system", "content": VIDEO_SYSTEM_PROMPT}, {"role": "user", "content": caption}]
            encoded = self.tokenizer.apply_chat_template(chat, tokenize=True, add_generation_prompt=True,
                                                         add_vision_id=False, return_dict=True)
            ids = list(encoded["input_ids"]) + [int(self.tokenizer.eos_token_id),
                                                int(self.tokenizer.convert_tokens_to_ids(VISION_START_TOKEN))]
            if max(ids) >= vocab:
                raise ValueError(f"Cosmos3Denoiser: the tokenizer gives ids up to {max(ids)} but the transformer's "
                                 f"vocabulary has {vocab}; use the tokenizer of this checkpoint")
        self._token_cache[key] = ids
        return ids

    # ---- one row's joint sequence -------------------------------------------------------------------------------
    def sequence(self, ids: list[int], num_frames: int, grid: tuple[int, int], num_actions: int,
                 noisy_frames: torch.Tensor, noisy_actions: torch.Tensor, device: torch.device) -> dict[str, Any]:
        """The static fields of one row's transformer call, laid out as the pipeline lays out policy mode: text
        [0, L), video patches [L, L + T h w), action tokens after them; positions from the pipeline's builders."""
        cfg = self.config
        und_len = len(ids)
        text_pos, next_offset = self._text_positions(und_len, 0, use_float_positions=cfg["enable_fps_modulation"])
        offset = next_offset + cfg["unified_3d_mrope_temporal_modality_margin"]
        stride = self.frame_stride if self.frame_stride is not None else num_actions / max(num_frames - 1, 1)
        modulate = bool(cfg["enable_fps_modulation"])
        # the video's latent frames `stride` control steps apart, on the time axis of Cosmos3's native layout
        vision_fps = self.fps * self.temporal_compression / stride if modulate else None
        vision_pos, _ = self._grid_positions(
            grid_t=num_frames, grid_h=grid[0], grid_w=grid[1], temporal_offset=offset,
            reset_spatial_indices=cfg["unified_3d_mrope_reset_spatial_ids"], fps=vision_fps,
            base_fps=float(cfg["base_fps"]), temporal_compression_factor=self.temporal_compression)
        action_pos, _ = self._grid_positions(
            grid_t=num_actions, grid_h=1, grid_w=1, temporal_offset=offset,
            reset_spatial_indices=cfg["unified_3d_mrope_reset_spatial_ids"], fps=self.fps if modulate else None,
            base_fps=float(cfg["base_fps"]), temporal_compression_factor=1,
            base_temporal_compression_factor=self.temporal_compression, start_frame_offset=1)
        per_frame = grid[0] * grid[1]
        num_vision = num_frames * per_frame
        vision_index = torch.arange(und_len, und_len + num_vision, device=device)
        action_index = torch.arange(und_len + num_vision, und_len + num_vision + num_actions, device=device)
        vision_read = (und_len + noisy_frames[:, None] * per_frame
                       + torch.arange(per_frame, device=device)[None]).flatten()
        return {
            "input_ids": torch.tensor(ids, dtype=torch.long, device=device),
            "text_indexes": torch.arange(und_len, device=device),
            "position_ids": torch.cat([text_pos.to(device), vision_pos.to(device), action_pos.to(device)], dim=1),
            "und_len": und_len,
            "sequence_length": und_len + num_vision + num_actions,
            "vision_token_shapes": [(num_frames, grid[0], grid[1])],
            "vision_sequence_indexes": vision_index,
            "vision_mse_loss_indexes": vision_read,
            "vision_noisy_frame_indexes": [noisy_frames],
            "action_token_shapes": [(num_actions, 1, 1)],
            "action_sequence_indexes": action_index,
            "action_mse_loss_indexes": action_index[noisy_actions],
            "action_noisy_frame_indexes": [noisy_actions],
        }

    # ---- the denoiser ---------------------------------------------------------------------------------------------
    def forward(self, x_sigma: torch.Tensor, sigma: torch.Tensor, cond: Conditioning,
                layout: BlockLayout) -> torch.Tensor:
        """x0 prediction (B, N) of the packed blocks ``x_sigma`` (B, N) at per-element levels ``sigma`` (B, N)."""
        if layout is None:
            raise TypeError("Cosmos3Denoiser takes the block layout with every call (its outputs are video latents "
                            "and action tokens, not frames alone): denoiser(x, sigma, cond, layout=...)")
        b = x_sigma.shape[0]
        if x_sigma.shape != (b, layout.num_elements) or sigma.shape != x_sigma.shape:
            raise ValueError(f"Cosmos3Denoiser: x_sigma and sigma must be packed (B, {layout.num_elements}), got "
                             f"{tuple(x_sigma.shape)} and {tuple(sigma.shape)}")
        self.check_layout(layout)
        action_name = next(bl.name for bl in layout.spec.blocks if bl.source == "action")
        frames_x, blocks_x = layout.unpack(x_sigma)
        frames_s, blocks_s = layout.unpack(sigma)
        frames_c, blocks_c = layout.unpack(cond.row_mask(b).to(x_sigma.device))
        actions_x, actions_s, actions_c = blocks_x[action_name], blocks_s[action_name], blocks_c[action_name]
        frame_sigma, frame_clean = frames_s[:, :, 0, 0, 0], frames_c[:, :, 0, 0, 0]  # (B, T): one level per frame
        action_sigma, action_clean = actions_s[:, :, 0], actions_c[:, :, 0]  # (B, K)
        pre = self.preconditioning
        shape5 = (*frame_sigma.shape, 1, 1, 1)
        video_in = torch.where(frame_clean.reshape(shape5), frames_x, pre.c_in(frame_sigma).reshape(shape5) * frames_x)
        action_in = torch.where(action_clean[..., None], actions_x, pre.c_in(action_sigma)[..., None] * actions_x)
        num_frames, (c, h, w) = layout.spec.num_frames, layout.frame_shape
        num_actions, action_width = actions_x.shape[1:]
        p = int(self.config["latent_patch_size"])
        grid = (math.ceil(h / p), math.ceil(w / p))
        image = (h * self.spatial_compression, w * self.spatial_compression)
        clip = num_actions + 1  # the clip the chunk spans: K transitions, K + 1 frames
        texts = cond.text or [None] * b
        dtype = self.transformer.dtype
        domain = torch.tensor([self.domain_id], dtype=torch.long, device=x_sigma.device)
        video_out, action_out = [], []
        for row in range(b):
            noisy_frames = (~frame_clean[row]).nonzero().flatten()
            noisy_actions = (~action_clean[row]).nonzero().flatten()
            seq = self.sequence(self.token_ids(texts[row], clip, *image), num_frames, grid, num_actions,
                                noisy_frames, noisy_actions, x_sigma.device)
            scale = self.num_train_timesteps
            vision_t = (pre.c_noise(frame_sigma[row, noisy_frames]) * scale).repeat_interleave(grid[0] * grid[1])
            padded = torch.cat([action_in[row], action_in.new_zeros(num_actions, self.action_dim - action_width)], 1)
            vision, _, action = self.transformer(
                **seq,
                vision_tokens=[video_in[row].transpose(0, 1).unsqueeze(0).to(dtype)],  # (1, C, T, h, w)
                vision_timesteps=vision_t,
                action_tokens=[padded.to(dtype)],
                action_timesteps=pre.c_noise(action_sigma[row, noisy_actions]) * scale,
                action_domain_ids=[domain],
                return_dict=False)
            video_out.append(vision[0][0].transpose(0, 1).to(x_sigma.dtype))  # (T, C, h, w), zeros on clean frames
            action_out.append(action[0][:, :action_width].to(x_sigma.dtype))  # (K, A)
        velocity = layout.pack(torch.stack(video_out), {action_name: torch.stack(action_out)})  # (B, N)
        return pre.c_skip(sigma) * x_sigma + pre.c_out(sigma) * velocity
