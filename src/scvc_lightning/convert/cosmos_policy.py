"""The released Cosmos Policy checkpoint (Cosmos-Predict2's DiT in its training framework's layout) as a diffusers
``CosmosTransformer3DModel`` directory.

Cosmos Policy post-trains Cosmos-Predict2-2B Video2World; its checkpoint is the training model's ``state_dict``: the
DiT's tensors under ``net.``, and in a training checkpoint with EMA on, the averaged copy under ``net_ema.``. This
module reads it with ``torch.load(weights_only=True)`` (no arbitrary object is ever unpickled), picks one of the two
copies, renames every tensor to diffusers' layout and writes diffusers' ``save_pretrained`` directory
(``config.json`` + ``diffusion_pytorch_model.safetensors``) with :data:`PROVENANCE_NAME` beside it (the source
file's sha256, the weights chosen, where each hyper-parameter came from).

The two layouts compute the same network (see ``tests/convert/test_cosmos_policy.py``, which checks the converted
model against a computation written from the original layout's tensors):

- patch embedding ``x_embedder.proj.1`` (D, (C + 1 + 1) p_t p_h p_w): the same (c, p_t, p_h, p_w) flattening in
  both, so the matrix is copied as it is (C latent channels, the condition-mask channel, the padding-mask channel);
- timestep embedding: sinusoid [cos, sin] of width D, ``t_embedder.1.linear_1`` / ``linear_2`` give the AdaLN-LoRA
  term (3D), ``t_embedding_norm`` (RMSNorm) normalises the sinusoid itself;
- each block: self-attention, cross-attention to the T5 embeddings and a GELU MLP, each behind a LayerNorm without
  affine and its own AdaLN modulation ``Linear(D, r) -> Linear(r, 3D)`` of SiLU(embedding) plus the LoRA term,
  chunked (shift, scale, gate); q and k RMS-normalised per head, 3D RoPE on self-attention only;
- final layer: LayerNorm, modulation ``Linear(D, r) -> Linear(r, 2D)`` plus the first 2D of the LoRA term,
  chunked (shift, scale), then ``linear`` to p_h p_w p_t C outputs in that order (both unpatchify alike).

Non-learned state of the training framework is dropped: the RoPE tables (``pos_embedder.seq``,
``pos_embedder.dim_spatial_range``, ``pos_embedder.dim_temporal_range``; diffusers recomputes them, their lengths
are checked against the head width), the training counters (``accum_*``) and TransformerEngine's ``_extra_state``.
Every other key must map: unknown, missing and mis-shaped keys are named in one :class:`CheckpointLayoutError`.

Width, depth, heads, MLP ratio, text width, AdaLN-LoRA rank, latent channels and the learnable positional
embedding are read from the tensors' shapes; patch size, RoPE extrapolation, padding-mask channel and (without a
learnable positional embedding) the maximum latent size cannot be, and come from a named preset of
:data:`PRESETS` (the released 2B network's, by default).

One known numerical difference of diffusers' port: its q/k RMSNorm uses eps 1e-5 where the training framework's
uses 1e-6 (rsqrt(mean(q^2) + eps) per head), a relative change of about 4.5e-6 / mean(q^2) in each normalised head.
"""

from __future__ import annotations

import importlib.metadata
import logging
import pickle
import re
from pathlib import Path
from typing import Any, Literal, Mapping

import torch

from scvc_lightning.errors import SCVCError
from scvc_lightning.runs import sha256_file, write_json_atomic

log = logging.getLogger(__name__)

Weights = Literal["ema", "regular"]
SOURCE_PREFIXES: dict[str, str] = {"regular": "net.", "ema": "net_ema."}
PROVENANCE_NAME = "scvc_conversion.json"
CONFIG_NAME = "config.json"  # diffusers' save_pretrained writes it with the weights

# The released network: Cosmos-Predict2-2B Video2World as Cosmos Policy post-trains it (cosmos-policy's experiment
# `cosmos_predict2_2b_480p_libero` over Predict2's `Stage-c_pt_4-Index-102-Size-2B-Res-480-Fps-16` and the
# `cosmos_v1_2B` net: model_channels 2048, 16 heads, 28 blocks, AdaLN-LoRA 256, max 240 x 240 px x 128 frames,
# patch (1, 2, 2), RoPE extrapolation h 3.0 / w 3.0 / t 1.0, FPS modulation off, padding mask concatenated, no
# per-block absolute positional embedding), as diffusers' constructor arguments. The shape-inferred entries are here
# so that a checkpoint of another network is reported against it.
PRESETS: dict[str, dict[str, Any]] = {
    "predict2-2b": {
        "in_channels": 17,
        "out_channels": 16,
        "num_attention_heads": 16,
        "attention_head_dim": 128,
        "num_layers": 28,
        "mlp_ratio": 4.0,
        "text_embed_dim": 1024,
        "adaln_lora_dim": 256,
        "max_size": (128, 240, 240),
        "patch_size": (1, 2, 2),
        "rope_scale": (1.0, 3.0, 3.0),
        "concat_padding_mask": True,
        "extra_pos_embed_type": None,
    },
}
DEFAULT_PRESET = "predict2-2b"
# what no tensor shape determines (max_size is read from a learnable positional embedding when there is one)
PRESET_ONLY = ("patch_size", "rope_scale", "concat_padding_mask", "max_size")

_DROPPED = ("pos_embedder.seq", "pos_embedder.dim_spatial_range", "pos_embedder.dim_temporal_range",
            "accum_video_sample_counter", "accum_image_sample_counter", "accum_iteration", "accum_train_in_hours")
_EXTRA_STATE = "_extra_state"  # TransformerEngine's FP8 metadata of a module
_BLOCK = re.compile(r"^blocks\.(\d+)\.")
_NUM_LISTED = 12  # keys named per kind of problem in an error; the count gives the rest


class CheckpointLayoutError(SCVCError, ValueError):
    """The checkpoint is not the training framework's Predict2 DiT state dict this converter maps; the message names
    the keys and what to do."""


def _is_dropped(key: str) -> bool:
    return key in _DROPPED or key == _EXTRA_STATE or key.endswith("." + _EXTRA_STATE)


def key_map(num_layers: int, learnable_pos_embed: bool) -> dict[str, str]:
    """Training-framework key (without ``net.``) -> diffusers ``CosmosTransformer3DModel`` key, for every tensor."""
    m = {
        "x_embedder.proj.1.weight": "patch_embed.proj.weight",
        "t_embedder.1.linear_1.weight": "time_embed.t_embedder.linear_1.weight",
        "t_embedder.1.linear_2.weight": "time_embed.t_embedder.linear_2.weight",
        "t_embedding_norm.weight": "time_embed.norm.weight",
        "final_layer.adaln_modulation.1.weight": "norm_out.linear_1.weight",
        "final_layer.adaln_modulation.2.weight": "norm_out.linear_2.weight",
        "final_layer.linear.weight": "proj_out.weight",
    }
    if learnable_pos_embed:
        m.update({f"extra_pos_embedder.pos_emb_{a}": f"learnable_pos_embed.pos_emb_{a}" for a in "thw"})
    modulations = (("adaln_modulation_self_attn", "norm1"), ("adaln_modulation_cross_attn", "norm2"),
                   ("adaln_modulation_mlp", "norm3"))
    attentions = (("self_attn", "attn1"), ("cross_attn", "attn2"))
    projections = (("q_proj", "to_q"), ("k_proj", "to_k"), ("v_proj", "to_v"), ("output_proj", "to_out.0"),
                   ("q_norm", "norm_q"), ("k_norm", "norm_k"))
    for i in range(num_layers):
        src, dst = f"blocks.{i}.", f"transformer_blocks.{i}."
        for mod, norm in modulations:
            for j in (1, 2):
                m[f"{src}{mod}.{j}.weight"] = f"{dst}{norm}.linear_{j}.weight"
        for att, attn in attentions:
            for s, d in projections:
                m[f"{src}{att}.{s}.weight"] = f"{dst}{attn}.{d}.weight"
        m[f"{src}mlp.layer1.weight"] = f"{dst}ff.net.0.proj.weight"
        m[f"{src}mlp.layer2.weight"] = f"{dst}ff.net.2.weight"
    return m


# ---- reading -------------------------------------------------------------------------------------------------------
def read_checkpoint(path: str | Path) -> dict[str, torch.Tensor]:
    """The checkpoint's flat ``{key: tensor}``, read with ``torch.load(weights_only=True)`` (memory-mapped where the
    file allows). One wrapping level ``{"model": ...}`` or ``{"state_dict": ...}`` is unwrapped, as the training
    framework's own loader does."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointLayoutError(f"{path} does not exist; pass the released Cosmos Policy .pt file (e.g. the one "
                                    "in a local copy of nvidia/Cosmos-Policy-LIBERO-Predict2-2B)")
    try:
        try:
            raw = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except RuntimeError as exc:  # a legacy (non-zip) file cannot be memory-mapped
            if "mmap" not in str(exc):
                raise
            raw = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointLayoutError(
            f"torch.load(weights_only=True) refused {path}: {str(exc).splitlines()[0][:300]}. The converter never "
            "unpickles arbitrary objects. If you trust the file, load it yourself in a Python session without the "
            "weights-only restriction, torch.save only its tensors ({key: tensor}) and convert that file") from None
    if isinstance(raw, Mapping) and not any(str(k).startswith(tuple(SOURCE_PREFIXES.values())) for k in raw):
        for wrapper in ("model", "state_dict"):
            if isinstance(raw.get(wrapper), Mapping):
                raw = raw[wrapper]
                break
    if not isinstance(raw, Mapping):
        raise CheckpointLayoutError(f"{path} holds a {type(raw).__name__}, not a state dict of tensors; pass the "
                                    "Cosmos Policy .pt checkpoint (keys under net. / net_ema.)")
    not_tensors = sorted(str(k) for k, v in raw.items() if not isinstance(v, torch.Tensor))
    if not_tensors:
        raise CheckpointLayoutError(f"{path}: entries that are not tensors: {_listed(not_tensors)}; pass the model "
                                    "state dict (keys under net. / net_ema.), not a whole training state")
    return {str(k): v for k, v in raw.items()}


def select_weights(state: Mapping[str, torch.Tensor], weights: Weights | None = None
                   ) -> tuple[dict[str, torch.Tensor], Weights]:
    """The chosen copy of the network, its prefix stripped: ``net_ema.`` for ``"ema"``, ``net.`` for ``"regular"``;
    None picks EMA when the checkpoint has it and the regular weights otherwise."""
    if weights is not None and weights not in SOURCE_PREFIXES:
        raise CheckpointLayoutError(f"weights must be 'ema' or 'regular', got {weights!r}")
    outside = sorted(k for k in state if not k.startswith(tuple(SOURCE_PREFIXES.values())))
    if outside:
        raise CheckpointLayoutError(
            f"unknown keys outside net. / net_ema.: {_listed(outside)}; this is not the training framework's "
            "Predict2 model state dict (Cosmos Policy's .pt keeps the DiT under net., its EMA under net_ema.)")
    present = [w for w, p in SOURCE_PREFIXES.items() if any(k.startswith(p) for k in state)]
    if weights is None:
        weights = "ema" if "ema" in present else "regular"
    if weights not in present:
        other = [w for w in present if w != weights]
        hint = f"; use --weights {other[0]}" if other else ""
        raise CheckpointLayoutError(f"the checkpoint has no {weights} weights (no key under "
                                    f"{SOURCE_PREFIXES[weights]}){hint}")
    prefix = SOURCE_PREFIXES[weights]
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}, weights


# ---- the architecture ----------------------------------------------------------------------------------------------
def _need(net: Mapping[str, torch.Tensor], key: str, ndim: int) -> torch.Tensor:
    if key not in net:
        raise CheckpointLayoutError(f"missing key {key!r}, needed to read the architecture from the checkpoint; "
                                    "this is not a Predict2 DiT state dict in the training framework's layout")
    value = net[key]
    if value.dim() != ndim:
        raise CheckpointLayoutError(f"mis-shaped key {key!r}: {tuple(value.shape)}, expected {ndim} dimensions")
    return value


def _whole(numerator: int, denominator: int, what: str) -> int:
    if denominator <= 0 or numerator % denominator:
        raise CheckpointLayoutError(f"mis-shaped checkpoint: {what} ({numerator} / {denominator} is not whole)")
    return numerator // denominator


def infer_config(net: Mapping[str, torch.Tensor], preset: str | Mapping[str, Any] = DEFAULT_PRESET
                 ) -> tuple[dict[str, Any], dict[str, str]]:
    """diffusers' constructor arguments for the network in ``net`` (keys without prefix), and where each came from
    (``"checkpoint"`` or ``"preset"``).

    From the shapes: D = rows of ``x_embedder.proj.1.weight``; layers = the ``blocks.<i>`` indices; head width =
    length of ``blocks.0.self_attn.q_norm.weight`` (heads = D / head width); MLP ratio = rows of ``mlp.layer1`` / D;
    text width = columns of ``cross_attn.k_proj``; LoRA rank = rows of ``adaln_modulation_self_attn.1``; output
    channels = rows of ``final_layer.linear`` / (p_t p_h p_w); input channels (with the condition mask) = columns
    of the patch embedding / (p_t p_h p_w), less the padding-mask channel; a learnable positional embedding and its
    lengths (max_size = lengths x patch) from ``extra_pos_embedder.pos_emb_{t,h,w}``.
    """
    if isinstance(preset, str) and preset not in PRESETS:
        raise CheckpointLayoutError(f"unknown preset {preset!r}; one of {sorted(PRESETS)}")
    base = dict(PRESETS[preset]) if isinstance(preset, str) else dict(preset)
    p_t, p_h, p_w = (int(v) for v in base["patch_size"])
    patch = p_t * p_h * p_w
    embed = _need(net, "x_embedder.proj.1.weight", 2)
    width = int(embed.shape[0])
    indices = sorted({int(m.group(1)) for k in net if (m := _BLOCK.match(k))})
    if not indices:
        raise CheckpointLayoutError("missing keys blocks.<i>.*: the checkpoint has no transformer block")
    num_layers = indices[-1] + 1
    head_dim = int(_need(net, "blocks.0.self_attn.q_norm.weight", 1).numel())
    lora_first = _need(net, "blocks.0.adaln_modulation_self_attn.1.weight", 2)
    if "blocks.0.adaln_modulation_self_attn.2.weight" not in net:
        raise CheckpointLayoutError(
            "blocks.0.adaln_modulation_self_attn has one linear layer (AdaLN without LoRA, use_adaln_lora=False); "
            "diffusers' CosmosTransformer3DModel has only the AdaLN-LoRA form that Predict2 uses")
    num_in = _whole(int(embed.shape[1]), patch, "patch-embedding columns over the preset's patch volume")
    inferred: dict[str, Any] = {
        "in_channels": num_in - (1 if base["concat_padding_mask"] else 0),
        "out_channels": _whole(int(_need(net, "final_layer.linear.weight", 2).shape[0]), patch,
                               "final_layer.linear rows over the preset's patch volume"),
        "num_attention_heads": _whole(width, head_dim, "width over the per-head q_norm width"),
        "attention_head_dim": head_dim,
        "num_layers": num_layers,
        "mlp_ratio": int(_need(net, "blocks.0.mlp.layer1.weight", 2).shape[0]) / width,
        "text_embed_dim": int(_need(net, "blocks.0.cross_attn.k_proj.weight", 2).shape[1]),
        "adaln_lora_dim": int(lora_first.shape[0]),
        "extra_pos_embed_type": None,
    }
    learnable = [f"extra_pos_embedder.pos_emb_{a}" for a in "thw"]
    if any(k.startswith("extra_pos_embedder.") for k in net):
        lengths = [int(_need(net, k, 2).shape[0]) for k in learnable]
        inferred["extra_pos_embed_type"] = "learnable"
        inferred["max_size"] = (lengths[0] * p_t, lengths[1] * p_h, lengths[2] * p_w)
    config = {**base, **inferred}
    sources = {k: ("checkpoint" if k in inferred else "preset") for k in config}
    _check_rope_tables(net, config)
    return config, sources


def _check_rope_tables(net: Mapping[str, torch.Tensor], config: Mapping[str, Any]) -> None:
    """The dropped RoPE tables must fit the head width and the maximum size they are recomputed from."""
    head = int(config["attention_head_dim"])
    dim_h = head // 6 * 2
    dim_t = head - 2 * dim_h
    lengths = [int(s) // int(p) for s, p in zip(config["max_size"], config["patch_size"])]
    expected = {"pos_embedder.dim_spatial_range": dim_h // 2, "pos_embedder.dim_temporal_range": dim_t // 2,
                "pos_embedder.seq": max(lengths)}
    bad = [f"{k}: {tuple(net[k].shape)}, expected ({n},)" for k, n in expected.items()
           if k in net and tuple(net[k].shape) != (n,)]
    if bad:
        raise CheckpointLayoutError(
            f"mis-shaped keys {bad}: the RoPE tables do not fit head width {head} and max_size "
            f"{tuple(config['max_size'])} / patch {tuple(config['patch_size'])}; the checkpoint is not the preset's "
            "network (pass --preset of the network it is)")


# ---- the mapping ---------------------------------------------------------------------------------------------------
def _listed(keys: list[str]) -> str:
    shown = ", ".join(keys[:_NUM_LISTED])
    return f"{shown} (and {len(keys) - _NUM_LISTED} more)" if len(keys) > _NUM_LISTED else shown


def build_empty_transformer(config: Mapping[str, Any]) -> torch.nn.Module:
    """diffusers' ``CosmosTransformer3DModel(**config)`` on the meta device (shapes only, no memory)."""
    from scvc_lightning import diffusers_backend

    cls = diffusers_backend.transformer_class()
    with torch.device("meta"):
        return cls(**dict(config))


def convert_state_dict(net: Mapping[str, torch.Tensor], config: Mapping[str, Any]
                       ) -> tuple[dict[str, torch.Tensor], list[str]]:
    """``net`` (training-framework keys, no prefix) renamed to diffusers' keys, and the dropped keys. Every tensor
    must map to a parameter of the shape ``config``'s model has; unknown, missing and mis-shaped keys are named."""
    mapping = key_map(int(config["num_layers"]), config.get("extra_pos_embed_type") == "learnable")
    target = {k: tuple(v.shape) for k, v in build_empty_transformer(config).state_dict().items()}
    uncovered = sorted(set(target) - set(mapping.values()))
    if uncovered:
        raise CheckpointLayoutError(
            f"diffusers' CosmosTransformer3DModel has parameters this converter does not map: {_listed(uncovered)}; "
            "it maps diffusers 0.42's layout (the cosmos extra pins it)")
    dropped = sorted(k for k in net if _is_dropped(k))
    unknown = sorted(set(net) - set(mapping) - set(dropped))
    missing = sorted(set(mapping) - set(net))
    misshaped = [f"{k} {tuple(net[k].shape)} (expected {target[mapping[k]]})" for k in sorted(mapping)
                 if k in net and tuple(net[k].shape) != target[mapping[k]]]
    problems = [f"{name} keys: {_listed(keys)}" for name, keys in
                (("unknown", unknown), ("missing", missing), ("mis-shaped", misshaped)) if keys]
    if problems:
        arch = ", ".join(f"{k}={config[k]}" for k in ("num_layers", "num_attention_heads", "attention_head_dim",
                                                       "text_embed_dim", "adaln_lora_dim", "patch_size"))
        raise CheckpointLayoutError(
            f"the checkpoint does not map onto CosmosTransformer3DModel({arch}): " + "; ".join(problems) +
            ". Convert the Cosmos Policy / Cosmos-Predict2 Video2World DiT checkpoint as released (keys under net. "
            "or net_ema.), or pass --preset of the network it is")
    return {mapping[k]: net[k] for k in mapping}, dropped


# ---- the command's work --------------------------------------------------------------------------------------------
def convert_checkpoint(path: str | Path, out_dir: str | Path, weights: Weights | None = None,
                       preset: str = DEFAULT_PRESET, overwrite: bool = False) -> dict[str, Any]:
    """Convert the checkpoint at ``path`` into the diffusers directory ``out_dir`` and return its provenance (also
    written to ``out_dir/scvc_conversion.json``). The model is loaded strictly (every parameter from the checkpoint,
    no key left over) before it is saved."""
    path, out_dir = Path(path), Path(out_dir)
    if preset not in PRESETS:
        raise CheckpointLayoutError(f"unknown preset {preset!r}; one of {sorted(PRESETS)}")
    if (out_dir / CONFIG_NAME).exists() and not overwrite:
        raise CheckpointLayoutError(f"{out_dir} already holds a model ({CONFIG_NAME}); choose another --out or pass "
                                    "--overwrite")
    state = read_checkpoint(path)
    net, weights = select_weights(state, weights)
    config, sources = infer_config(net, preset)
    converted, dropped = convert_state_dict(net, config)
    model = build_empty_transformer(config)
    model.load_state_dict(converted, strict=True, assign=True)
    differs = {k: {"checkpoint": _plain(config[k]), "preset": _plain(PRESETS[preset][k])}
               for k in config if sources[k] == "checkpoint" and _plain(config[k]) != _plain(PRESETS[preset][k])}
    if differs:
        log.warning("the checkpoint's network differs from preset %r in %s", preset, sorted(differs))
    out_dir.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(out_dir, safe_serialization=True)
    provenance = {
        "converter": __name__,
        "source": str(path.resolve()),
        "source_sha256": sha256_file(path),
        "source_size_bytes": path.stat().st_size,
        "weights": weights,
        "source_prefix": SOURCE_PREFIXES[weights],
        "other_weights_present": [w for w, p in SOURCE_PREFIXES.items()
                                  if w != weights and any(k.startswith(p) for k in state)],
        "preset": preset,
        "config": {k: _plain(v) for k, v in config.items()},
        "config_sources": sources,
        "differs_from_preset": differs,
        "num_parameters": sum(int(v.numel()) for v in converted.values()),
        "dtypes": sorted({str(v.dtype).removeprefix("torch.") for v in converted.values()}),
        "dropped_keys": dropped,
        "diffusers_version": importlib.metadata.version("diffusers"),
        "denoiser_init_args": denoiser_init_args(out_dir),
    }
    write_json_atomic(out_dir / PROVENANCE_NAME, provenance)
    return provenance


def denoiser_init_args(out_dir: str | Path) -> dict[str, Any]:
    """``CosmosPredict2Denoiser`` arguments that load a converted directory as the released network runs: the
    directory itself (no pipeline subfolder), nothing downloaded, and ``fps: null`` because the released network
    was trained with RoPE FPS modulation off (diffusers rescales the temporal positions by 24 / fps whenever an fps
    is given)."""
    return {"pretrained": str(Path(out_dir)), "subfolder": None, "local_files_only": True, "fps": None}


def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


__all__ = ["CheckpointLayoutError", "PRESETS", "DEFAULT_PRESET", "PROVENANCE_NAME", "SOURCE_PREFIXES", "key_map",
           "read_checkpoint", "select_weights", "infer_config", "convert_state_dict", "convert_checkpoint",
           "denoiser_init_args", "build_empty_transformer"]
