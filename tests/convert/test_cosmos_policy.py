"""``scvc convert cosmos-policy``: the released layout converted, checked against the original layout's own maths.

A synthetic checkpoint in the release's layout (every key name of the released DiT, tiny shapes:
``tests/cosmos_release_fixtures.py``) is converted with a strict load; the converted diffusers model is then
compared with a computation written here, with plain torch ops on the ORIGINAL tensors under their original names,
of what the training framework's network computes (cosmos-policy ``minimal_v4_dit.py``: patch embedding,
timestep embedding, AdaLN-LoRA blocks with RoPE self-attention, cross-attention and GELU MLP, final layer,
unpatchify). The patch embedding and unpatchify are gathered element by element from the original rearrange
patterns, not reshaped the way diffusers does.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

pytest.importorskip("diffusers")

from cosmos_release_fixtures import TINY, released_net_state, write_released_checkpoint  # noqa: E402

from scvc_lightning.cli import main  # noqa: E402
from scvc_lightning.convert.cosmos_policy import (  # noqa: E402
    PROVENANCE_NAME, CheckpointLayoutError, convert_checkpoint, infer_config)
from scvc_lightning.errors import SCVCError  # noqa: E402

ROPE_RATIOS = {"t": 1.0, "h": 3.0, "w": 3.0}  # the released network's RoPE extrapolation (preset predict2-2b)
RELEASED_EPS = 1e-6  # the training framework's q/k RMSNorm eps (TransformerEngine RMSNorm)
DIFFUSERS_EPS = 1e-5  # diffusers' Attention RMSNorm default


# ---- the original layout's computation, plain torch on the original tensors --------------------------------------
def rms(x, weight, eps):
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps) * weight


def layer_norm(x):
    return F.layer_norm(x, x.shape[-1:], eps=1e-6)


def patchify(x, patch):
    """'b c (t r) (h m) (w n) -> b t h w (c r m n)', element by element."""
    b, c, t, h, w = x.shape
    r, m, n = patch
    out = torch.empty(b, t // r, h // m, w // n, c * r * m * n)
    for ti, hi, wi in itertools.product(range(t // r), range(h // m), range(w // n)):
        feats = [x[:, ci, ti * r + dr, hi * m + dm, wi * n + dn]
                 for ci, dr, dm, dn in itertools.product(range(c), range(r), range(m), range(n))]
        out[:, ti, hi, wi] = torch.stack(feats, dim=-1)
    return out


def unpatchify(y, patch, channels):
    """'B T H W (p1 p2 t C) -> B C (T t) (H p1) (W p2)', element by element."""
    b, t, h, w, _ = y.shape
    r, p1, p2 = patch
    out = torch.empty(b, channels, t * r, h * p1, w * p2)
    for ti, hi, wi, i, j, dt, c in itertools.product(range(t), range(h), range(w), range(p1), range(p2), range(r),
                                                      range(channels)):
        out[:, c, ti * r + dt, hi * p1 + i, wi * p2 + j] = y[:, ti, hi, wi, ((i * p2 + j) * r + dt) * channels + c]
    return out


def time_embedding(sd, t, width):
    """Timesteps (cos, sin) -> (RMSNorm of the sinusoid, AdaLN-LoRA term (B, T, 3D))."""
    half = width // 2
    freqs = torch.exp(-math.log(10000) * torch.arange(half, dtype=torch.float32) / half)
    arg = t[..., None].float() * freqs
    sinusoid = torch.cat([torch.cos(arg), torch.sin(arg)], dim=-1)
    hidden = F.silu(sinusoid @ sd["t_embedder.1.linear_1.weight"].T)
    lora = hidden @ sd["t_embedder.1.linear_2.weight"].T
    return rms(sinusoid, sd["t_embedding_norm.weight"], 1e-6), lora


def rope_tables(head, t, h, w):
    """VideoRopePosition3DEmb without FPS modulation: angles [t | h | w] twice, (T H W, head)."""
    dim_h = head // 6 * 2
    dim_t = head - 2 * dim_h

    def freqs(dim, ratio):
        theta = 10000.0 * ratio ** (dim / (dim - 2))
        return 1.0 / theta ** (torch.arange(0, dim, 2)[: dim // 2].float() / dim)

    at = torch.outer(torch.arange(t).float(), freqs(dim_t, ROPE_RATIOS["t"]))
    ah = torch.outer(torch.arange(h).float(), freqs(dim_h, ROPE_RATIOS["h"]))
    aw = torch.outer(torch.arange(w).float(), freqs(dim_h, ROPE_RATIOS["w"]))
    grid = torch.cat([at[:, None, None].expand(t, h, w, -1), ah[None, :, None].expand(t, h, w, -1),
                      aw[None, None, :].expand(t, h, w, -1)], dim=-1)
    angles = torch.cat([grid, grid], dim=-1).reshape(t * h * w, head)
    return torch.cos(angles), torch.sin(angles)


def rotate(x, cos, sin):
    """Non-interleaved RoPE on (B, S, heads, head): x cos + rotate_half(x) sin."""
    x1, x2 = x.chunk(2, dim=-1)
    return x * cos[None, :, None] + torch.cat([-x2, x1], dim=-1) * sin[None, :, None]


def attention(sd, prefix, x, context, num_heads, rope, eps):
    b, s, d = x.shape
    context = x if context is None else context
    q = (x @ sd[prefix + "q_proj.weight"].T).reshape(b, s, num_heads, -1)
    k = (context @ sd[prefix + "k_proj.weight"].T).reshape(b, context.shape[1], num_heads, -1)
    v = (context @ sd[prefix + "v_proj.weight"].T).reshape(b, context.shape[1], num_heads, -1)
    q, k = rms(q, sd[prefix + "q_norm.weight"], eps), rms(k, sd[prefix + "k_norm.weight"], eps)
    if rope is not None:
        q, k = rotate(q, *rope), rotate(k, *rope)
    weights = torch.softmax(torch.einsum("bshd,blhd->bhsl", q, k) / math.sqrt(q.shape[-1]), dim=-1)
    return torch.einsum("bhsl,blhd->bshd", weights, v).reshape(b, s, d) @ sd[prefix + "output_proj.weight"].T


def block(sd, i, x, emb, lora, context, num_heads, rope, eps):
    """One Block on x (B, T, H, W, D): AdaLN-LoRA (shift, scale, gate) per sub-layer, residual, gate."""
    b, t, h, w, d = x.shape
    p = f"blocks.{i}."

    def modulation(name):
        out = F.silu(emb) @ sd[p + f"{name}.1.weight"].T @ sd[p + f"{name}.2.weight"].T + lora
        return [c[:, :, None, None, :] for c in out.chunk(3, dim=-1)]

    def flat(y):
        return y.reshape(b, t * h * w, d)

    shift, scale, gate = modulation("adaln_modulation_self_attn")
    out = attention(sd, p + "self_attn.", flat(layer_norm(x) * (1 + scale) + shift), None, num_heads, rope, eps)
    x = x + gate * out.reshape(x.shape)
    shift, scale, gate = modulation("adaln_modulation_cross_attn")
    out = attention(sd, p + "cross_attn.", flat(layer_norm(x) * (1 + scale) + shift), context, num_heads, None, eps)
    x = x + gate * out.reshape(x.shape)
    shift, scale, gate = modulation("adaln_modulation_mlp")
    hidden = F.gelu((layer_norm(x) * (1 + scale) + shift) @ sd[p + "mlp.layer1.weight"].T)
    return x + gate * (hidden @ sd[p + "mlp.layer2.weight"].T)


def final_layer(sd, x, emb, lora):
    d = x.shape[-1]
    out = F.silu(emb) @ sd["final_layer.adaln_modulation.1.weight"].T @ sd["final_layer.adaln_modulation.2.weight"].T
    shift, scale = [c[:, :, None, None, :] for c in (out + lora[..., : 2 * d]).chunk(2, dim=-1)]
    return (layer_norm(x) * (1 + scale) + shift) @ sd["final_layer.linear.weight"].T


def learnable_pos_emb(sd, t, h, w):
    emb = (sd["extra_pos_embedder.pos_emb_t"][:t, None, None] + sd["extra_pos_embedder.pos_emb_h"][None, :h, None]
           + sd["extra_pos_embedder.pos_emb_w"][None, None, :w])
    norm = torch.linalg.vector_norm(emb, dim=-1, keepdim=True)
    return emb / (1e-6 + norm / math.sqrt(emb.shape[-1]))


def original_forward(sd, x, condition_mask, padding_mask, t, context, num_heads, eps=RELEASED_EPS):
    """MinimalV1LVGDiT's forward: x (B, C, T, H, W), condition_mask (B, 1, T, H, W), padding_mask (1, 1, H, W),
    t (B, T) -> (B, C, T, H, W)."""
    b, c, frames = x.shape[:3]
    patch = TINY["patch"]
    x_in = torch.cat([x, condition_mask, padding_mask[:, :, None].expand(b, 1, frames, *x.shape[-2:])], dim=1)
    h = patchify(x_in, patch) @ sd["x_embedder.proj.1.weight"].T  # (B, T, H', W', D)
    emb, lora = time_embedding(sd, t, h.shape[-1])
    _, tt, hh, ww, d = h.shape
    rope = rope_tables(d // num_heads, tt, hh, ww)
    extra = learnable_pos_emb(sd, tt, hh, ww) if "extra_pos_embedder.pos_emb_t" in sd else None
    for i in range(len({k.split(".")[1] for k in sd if k.startswith("blocks.")})):
        if extra is not None:
            h = h + extra
        h = block(sd, i, h, emb, lora, context, num_heads, rope, eps)
    return unpatchify(final_layer(sd, h, emb, lora), patch, c)


# ---- fixtures -------------------------------------------------------------------------------------------------
def load_converted(out: Path):
    from scvc_lightning import diffusers_backend

    cls = diffusers_backend.transformer_class()
    return diffusers_backend.load_pretrained(cls, str(out), None, local_files_only=True).eval()


def inputs(seed=1, b=2, frames=2, side=4):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, TINY["channels"], frames, side, side, generator=g)
    cond = (torch.rand(b, 1, frames, 1, 1, generator=g) > 0.5).float().expand(b, 1, frames, side, side)
    padding = (torch.rand(1, 1, side, side, generator=g) > 0.5).float()
    t = torch.rand(b, frames, generator=g)
    context = torch.randn(b, 5, TINY["text_dim"], generator=g)
    return x, cond, padding, t, context


def diffusers_forward(model, x, cond, padding, t, context):
    b, _, frames = x.shape[:3]
    with torch.no_grad():
        return model(hidden_states=x, timestep=t.reshape(b, 1, frames, 1, 1), encoder_hidden_states=context,
                     fps=None, condition_mask=cond, padding_mask=padding, return_dict=False)[0]


@pytest.fixture(scope="module")
def released(tmp_path_factory):
    """A training checkpoint (net. and a different net_ema.) and its conversion with the default (EMA) weights."""
    root = tmp_path_factory.mktemp("released")
    net, ema = released_net_state(seed=0), released_net_state(seed=1)
    ckpt = write_released_checkpoint(root / "model.pt", net, ema)
    record = convert_checkpoint(ckpt, root / "converted")
    return {"net": net, "ema": ema, "ckpt": ckpt, "out": root / "converted", "record": record,
            "model": load_converted(root / "converted")}


# ---- the maths ------------------------------------------------------------------------------------------------------
def test_patch_embedding_matches_the_original_rearrange(released):
    sd, model = released["ema"], released["model"]
    x, cond, padding, *_ = inputs()
    x_in = torch.cat([x, cond, padding[:, :, None].expand(2, 1, 2, 4, 4)], dim=1)
    with torch.no_grad():
        ours = model.patch_embed(x_in)
    torch.testing.assert_close(ours, patchify(x_in, TINY["patch"]) @ sd["x_embedder.proj.1.weight"].T,
                               rtol=1e-5, atol=1e-6)


def test_one_block_with_its_adaln_lora_modulation_matches_the_original(released):
    sd, model = released["ema"], released["model"]
    g = torch.Generator().manual_seed(3)
    b, t, h, w, d = 2, 2, 2, 2, TINY["width"]
    x = torch.randn(b, t, h, w, d, generator=g)
    emb, lora = time_embedding(sd, torch.rand(b, t, generator=g), d)
    context = torch.randn(b, 5, TINY["text_dim"], generator=g)
    rope = rope_tables(d // TINY["num_heads"], t, h, w)

    def tokens(y):  # (B, T, ·) per frame -> (B, T H W, ·) per token, as diffusers takes the modulation inputs
        return y[:, :, None, None].expand(b, t, h, w, y.shape[-1]).reshape(b, t * h * w, -1)

    with torch.no_grad():
        ours = model.transformer_blocks[0](x.reshape(b, t * h * w, d), context, tokens(emb), tokens(lora), rope)
    same_eps = block(sd, 0, x, emb, lora, context, TINY["num_heads"], rope, DIFFUSERS_EPS).reshape(b, t * h * w, d)
    released_eps = block(sd, 0, x, emb, lora, context, TINY["num_heads"], rope, RELEASED_EPS).reshape(ours.shape)
    torch.testing.assert_close(ours, same_eps, rtol=1e-5, atol=1e-5)  # the mapping is exact
    torch.testing.assert_close(ours, released_eps, rtol=1e-3, atol=1e-3)  # diffusers' q/k eps: 1e-5, not 1e-6
    assert (ours - x.reshape(ours.shape)).abs().max() > 0.1  # the block did something


def test_final_layer_matches_the_original(released):
    sd, model = released["ema"], released["model"]
    g = torch.Generator().manual_seed(4)
    b, t, h, w, d = 2, 2, 2, 2, TINY["width"]
    x = torch.randn(b, t, h, w, d, generator=g)
    emb, lora = time_embedding(sd, torch.rand(b, t, generator=g), d)

    def tokens(y):
        return y[:, :, None, None].expand(b, t, h, w, y.shape[-1]).reshape(b, t * h * w, -1)

    with torch.no_grad():
        ours = model.proj_out(model.norm_out(x.reshape(b, t * h * w, d), tokens(emb), tokens(lora)))
    torch.testing.assert_close(ours, final_layer(sd, x, emb, lora).reshape(ours.shape), rtol=1e-5, atol=1e-5)


def test_timestep_embedding_matches_the_original(released):
    sd, model = released["ema"], released["model"]
    t = torch.rand(6)
    with torch.no_grad():
        lora, emb = model.time_embed(torch.zeros(1, 1, TINY["width"]), t)
    ref_emb, ref_lora = time_embedding(sd, t[None], TINY["width"])
    torch.testing.assert_close(emb, ref_emb[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(lora, ref_lora[0], rtol=1e-5, atol=1e-5)


def test_whole_network_matches_the_original_forward(released):
    sd, model = released["ema"], released["model"]
    x, cond, padding, t, context = inputs()
    ours = diffusers_forward(model, x, cond, padding, t, context)
    exact = original_forward(sd, x, cond, padding, t, context, TINY["num_heads"], eps=DIFFUSERS_EPS)
    torch.testing.assert_close(ours, exact, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(ours, original_forward(sd, x, cond, padding, t, context, TINY["num_heads"]),
                               rtol=2e-3, atol=2e-3)
    # the comparison can fail: the regular weights' network gives another output
    other = original_forward(released["net"], x, cond, padding, t, context, TINY["num_heads"], eps=DIFFUSERS_EPS)
    assert (ours - other).abs().max() > 0.1


def test_learnable_positional_embedding_is_converted_and_sets_max_size(tmp_path):
    sd = released_net_state(seed=2, learnable_pos_emb=True, max_size=(8, 16, 16))
    ckpt = write_released_checkpoint(tmp_path / "model.pt", sd)
    record = convert_checkpoint(ckpt, tmp_path / "out")
    assert record["config"]["extra_pos_embed_type"] == "learnable"
    assert record["config"]["max_size"] == [8, 16, 16] and record["config_sources"]["max_size"] == "checkpoint"
    x, cond, padding, t, context = inputs(seed=5)
    ours = diffusers_forward(load_converted(tmp_path / "out"), x, cond, padding, t, context)
    exact = original_forward(sd, x, cond, padding, t, context, TINY["num_heads"], eps=DIFFUSERS_EPS)
    torch.testing.assert_close(ours, exact, rtol=1e-4, atol=1e-5)


# ---- the architecture and the record -------------------------------------------------------------------------------
def test_architecture_is_read_from_the_shapes_and_the_rest_from_the_preset(released):
    record = released["record"]
    config, sources = record["config"], record["config_sources"]
    assert {k: config[k] for k in ("in_channels", "out_channels", "num_attention_heads", "attention_head_dim",
                                   "num_layers", "mlp_ratio", "text_embed_dim", "adaln_lora_dim")} == {
        "in_channels": TINY["channels"] + 1, "out_channels": TINY["channels"], "num_attention_heads": 2,
        "attention_head_dim": 12, "num_layers": 2, "mlp_ratio": 4.0, "text_embed_dim": 8, "adaln_lora_dim": 8}
    assert all(sources[k] == "checkpoint" for k in ("num_layers", "attention_head_dim", "text_embed_dim"))
    assert {k: sources[k] for k in ("patch_size", "rope_scale", "max_size", "concat_padding_mask")} == dict.fromkeys(
        ("patch_size", "rope_scale", "max_size", "concat_padding_mask"), "preset")
    assert config["rope_scale"] == [1.0, 3.0, 3.0] and config["max_size"] == [128, 240, 240]
    assert "num_layers" in record["differs_from_preset"]  # 2 here, 28 in the released network
    on_disk = json.loads((released["out"] / "config.json").read_text())
    assert on_disk["num_layers"] == 2 and on_disk["in_channels"] == TINY["channels"] + 1


def test_the_released_2b_shapes_give_the_preset_exactly():
    shapes = released_shapes_2b()
    config, _ = infer_config(shapes)
    from scvc_lightning.convert.cosmos_policy import PRESETS

    assert config == PRESETS["predict2-2b"]


def released_shapes_2b():
    """Meta tensors (shapes only) of the keys the architecture is read from, at the released 2B network's sizes
    (D 2048, 16 heads of 128, 28 blocks, LoRA 256, T5 width 1024, 16 latent channels, patch (1, 2, 2))."""
    d, lora, text, head = 2048, 256, 1024, 128
    meta = {"x_embedder.proj.1.weight": (d, 18 * 4), "final_layer.linear.weight": (4 * 16, d)}
    for i in range(28):
        meta[f"blocks.{i}.self_attn.q_norm.weight"] = (head,)
        meta[f"blocks.{i}.adaln_modulation_self_attn.1.weight"] = (lora, d)
        meta[f"blocks.{i}.adaln_modulation_self_attn.2.weight"] = (3 * d, lora)
        meta[f"blocks.{i}.mlp.layer1.weight"] = (4 * d, d)
        meta[f"blocks.{i}.cross_attn.k_proj.weight"] = (d, text)
    meta.update({"pos_embedder.seq": (128,), "pos_embedder.dim_spatial_range": (21,),
                 "pos_embedder.dim_temporal_range": (22,)})
    return {k: torch.empty(s, device="meta") for k, s in meta.items()}


def test_provenance_records_the_sha256_and_the_weights_chosen(released):
    record = json.loads((released["out"] / PROVENANCE_NAME).read_text())
    assert record["source_sha256"] == hashlib.sha256(released["ckpt"].read_bytes()).hexdigest()
    assert record["weights"] == "ema" and record["source_prefix"] == "net_ema."
    assert record["other_weights_present"] == ["regular"]
    assert "pos_embedder.seq" in record["dropped_keys"] and "accum_iteration" in record["dropped_keys"]
    assert "t_embedding_norm._extra_state" in record["dropped_keys"]
    assert record["denoiser_init_args"] == {"pretrained": str(released["out"]), "subfolder": None,
                                            "local_files_only": True, "fps": None}


def test_ema_and_regular_weights_are_selected(released, tmp_path):
    ema_model = released["model"]
    assert torch.equal(ema_model.proj_out.weight, released["ema"]["final_layer.linear.weight"])
    convert_checkpoint(released["ckpt"], tmp_path / "regular", weights="regular")
    regular = load_converted(tmp_path / "regular")
    assert torch.equal(regular.proj_out.weight, released["net"]["final_layer.linear.weight"])
    assert json.loads((tmp_path / "regular" / PROVENANCE_NAME).read_text())["weights"] == "regular"
    only_net = write_released_checkpoint(tmp_path / "net_only.pt", released["net"])
    assert convert_checkpoint(only_net, tmp_path / "auto")["weights"] == "regular"  # no EMA: the regular weights
    with pytest.raises(CheckpointLayoutError, match=r"no ema weights .*--weights regular"):
        convert_checkpoint(only_net, tmp_path / "refused", weights="ema")


def test_the_denoiser_takes_the_converted_directory(released):
    from scvc_lightning.denoisers import Conditioning, CosmosPredict2Denoiser

    den = CosmosPredict2Denoiser(**released["record"]["denoiser_init_args"]).eval()
    assert den.frame_channels == TINY["channels"] and den.text_dim == TINY["text_dim"] and den.fps is None
    assert torch.equal(den.transformer.proj_out.weight, released["ema"]["final_layer.linear.weight"])
    cond = Conditioning(frame_roles=torch.zeros(2, dtype=torch.long),
                        conditioning_mask=torch.tensor([True, False]), text_embeddings=torch.randn(1, 5, 8))
    with torch.no_grad():
        out = den(torch.randn(1, 2, TINY["channels"], 4, 4), torch.tensor([[1e-4, 2.0]]), cond)
    assert out.shape == (1, 2, TINY["channels"], 4, 4) and torch.isfinite(out).all()


# ---- refusals --------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("change, named", [
    (lambda sd: sd.update({"blocks.0.self_attn.extra_proj.weight": torch.zeros(3)}),
     r"unknown keys: blocks\.0\.self_attn\.extra_proj\.weight"),
    (lambda sd: sd.pop("blocks.1.mlp.layer2.weight"), r"missing keys: blocks\.1\.mlp\.layer2\.weight"),
    (lambda sd: sd.update({"blocks.1.cross_attn.v_proj.weight": torch.zeros(24, 9)}),
     r"mis-shaped keys: blocks\.1\.cross_attn\.v_proj\.weight \(24, 9\) \(expected \(24, 8\)\)"),
    (lambda sd: sd.update({"pos_embedder.dim_spatial_range": torch.zeros(5)}),
     r"pos_embedder\.dim_spatial_range: \(5,\), expected \(2,\)"),
])
def test_unknown_missing_and_misshaped_keys_are_named(tmp_path, change, named):
    sd = released_net_state()
    change(sd)
    ckpt = write_released_checkpoint(tmp_path / "model.pt", sd)
    with pytest.raises(CheckpointLayoutError, match=named) as caught:
        convert_checkpoint(ckpt, tmp_path / "out")
    assert isinstance(caught.value, SCVCError) and isinstance(caught.value, ValueError)
    assert not (tmp_path / "out" / "config.json").exists()


def test_keys_outside_net_and_net_ema_are_named(tmp_path):
    path = tmp_path / "model.pt"
    torch.save({**{f"net.{k}": v for k, v in released_net_state().items()}, "optimizer.step": torch.tensor(1)}, path)
    with pytest.raises(CheckpointLayoutError, match=r"unknown keys outside net\. / net_ema\.: optimizer\.step"):
        convert_checkpoint(path, tmp_path / "out")


class _Payload:
    """An object whose unpickling would write a marker file: the converter must never run it."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (self.marker, "unpickled"))


def test_the_checkpoint_is_read_weights_only(tmp_path):
    marker = tmp_path / "marker"
    path = tmp_path / "model.pt"
    torch.save({**{f"net.{k}": v for k, v in released_net_state().items()}, "net.payload": _Payload(marker)}, path)
    with pytest.raises(CheckpointLayoutError, match=r"weights_only=True\) refused"):
        convert_checkpoint(path, tmp_path / "out")
    assert not marker.exists()


def test_an_existing_output_is_not_overwritten(released):
    with pytest.raises(CheckpointLayoutError, match="--overwrite"):
        convert_checkpoint(released["ckpt"], released["out"])


# ---- the command ----------------------------------------------------------------------------------------------------
def test_scvc_convert_cosmos_policy(released, tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["convert", "cosmos-policy", str(released["ckpt"]), "--out", str(out), "--weights", "regular"]) == 0
    printed = capsys.readouterr().out
    sha = hashlib.sha256(released["ckpt"].read_bytes()).hexdigest()
    assert sha in printed and "regular weights from net." in printed and '"fps": null' in printed
    assert json.loads((out / PROVENANCE_NAME).read_text())["source_sha256"] == sha
    assert main(["convert", "cosmos-policy", str(tmp_path / "absent.pt"), "--out", str(tmp_path / "x")]) == 2
    assert "does not exist" in capsys.readouterr().err
