"""Tiny stand-ins for the released Cosmos Policy files, written in the release's own layouts (no download).

- :func:`released_net_state`: a Cosmos-Predict2 DiT state dict under the training framework's key names (every key
  of the released network: MinimalV1LVGDiT over MiniTrainDIT with AdaLN-LoRA, its RoPE tables and training
  counters, a TransformerEngine ``_extra_state``), shapes scaled down; :func:`write_released_checkpoint` saves it
  under ``net.`` (and ``net_ema.``) as the training framework's ``model.state_dict()`` does.
- :func:`write_released_embeddings_pickle`: ``libero_t5_embeddings.pkl``'s structure, {instruction: (1, L, D)
  bfloat16}, zero past each instruction's tokens.
- :func:`write_tiny_t5`: a random T5 encoder built from a config and a Unigram tokenizer built from a word list,
  saved as a transformers directory.

The key names and shapes are the facts of the release (cosmos-policy, ``cosmos_policy/_src/predict2/networks/
minimal_v4_dit.py`` and ``minimal_v1_lvg_dit.py``), written out here by hand, independently of the converter.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Mapping

import torch

# the tiny network: D = 24 (2 heads of 12), 2 blocks, LoRA rank 8, T5 width 8, 4 latent channels
TINY = {"width": 24, "num_heads": 2, "num_blocks": 2, "lora": 8, "text_dim": 8, "channels": 4, "mlp_ratio": 4,
        "patch": (1, 2, 2)}
# the released network's RoPE maximum (max_size / patch = 128, 120, 120): the seq table has max() = 128 entries
RELEASED_MAX_SIZE = (128, 240, 240)


def released_net_state(width: int = 24, num_heads: int = 2, num_blocks: int = 2, lora: int = 8, text_dim: int = 8,
                       channels: int = 4, mlp_ratio: int = 4, patch: tuple[int, int, int] = (1, 2, 2),
                       max_size: tuple[int, int, int] = RELEASED_MAX_SIZE, learnable_pos_emb: bool = False,
                       seed: int = 0) -> dict[str, torch.Tensor]:
    """Every key of the released DiT (no ``net.`` prefix), random weights of the given tiny sizes.

    The patch embedding takes the latent channels, the condition-mask channel (MinimalV1LVGDiT) and the padding
    mask channel (concat_padding_mask): (channels + 2) p_t p_h p_w inputs."""
    g = torch.Generator().manual_seed(seed)
    p_t, p_h, p_w = patch
    head = width // num_heads

    def w(rows: int, cols: int) -> torch.Tensor:
        return torch.randn(rows, cols, generator=g) / cols ** 0.5

    def norm(n: int) -> torch.Tensor:
        return 1.0 + 0.1 * torch.randn(n, generator=g)

    sd: dict[str, torch.Tensor] = {
        "x_embedder.proj.1.weight": w(width, (channels + 2) * p_t * p_h * p_w),
        "t_embedder.1.linear_1.weight": w(width, width),
        "t_embedder.1.linear_2.weight": w(3 * width, width),
        "t_embedding_norm.weight": norm(width),
        "final_layer.adaln_modulation.1.weight": w(lora, width),
        "final_layer.adaln_modulation.2.weight": w(2 * width, lora),
        "final_layer.linear.weight": w(p_h * p_w * p_t * channels, width),
    }
    for i in range(num_blocks):
        b = f"blocks.{i}."
        for attn, context in (("self_attn", width), ("cross_attn", text_dim)):
            sd[b + f"{attn}.q_proj.weight"] = w(width, width)
            sd[b + f"{attn}.k_proj.weight"] = w(width, context)
            sd[b + f"{attn}.v_proj.weight"] = w(width, context)
            sd[b + f"{attn}.output_proj.weight"] = w(width, width)
            sd[b + f"{attn}.q_norm.weight"] = norm(head)
            sd[b + f"{attn}.k_norm.weight"] = norm(head)
        sd[b + "mlp.layer1.weight"] = w(mlp_ratio * width, width)
        sd[b + "mlp.layer2.weight"] = w(width, mlp_ratio * width)
        for mod in ("adaln_modulation_self_attn", "adaln_modulation_cross_attn", "adaln_modulation_mlp"):
            sd[b + f"{mod}.1.weight"] = w(lora, width)
            sd[b + f"{mod}.2.weight"] = w(3 * width, lora)
    if learnable_pos_emb:
        lengths = [s // p for s, p in zip(max_size, patch)]
        for axis, n in zip("thw", lengths):
            sd[f"extra_pos_embedder.pos_emb_{axis}"] = torch.randn(n, width, generator=g) / width ** 0.5
    # non-learned state: VideoRopePosition3DEmb's persistent tables, WeightTrainingStat's counters, TE metadata
    dim_h = head // 6 * 2
    dim_t = head - 2 * dim_h
    sd["pos_embedder.seq"] = torch.arange(max(s // p for s, p in zip(max_size, patch)), dtype=torch.float)
    sd["pos_embedder.dim_spatial_range"] = torch.arange(0, dim_h, 2)[: dim_h // 2].float() / dim_h
    sd["pos_embedder.dim_temporal_range"] = torch.arange(0, dim_t, 2)[: dim_t // 2].float() / dim_t
    sd["accum_video_sample_counter"] = torch.tensor(12, dtype=torch.int64)
    sd["accum_image_sample_counter"] = torch.tensor(0, dtype=torch.int64)
    sd["accum_iteration"] = torch.tensor(3, dtype=torch.int64)
    sd["accum_train_in_hours"] = torch.tensor(0.5)
    for te_module in ("t_embedding_norm", "blocks.0.self_attn.q_norm", "blocks.0.cross_attn.k_norm"):
        sd[f"{te_module}._extra_state"] = torch.zeros(0, dtype=torch.uint8)
    return sd


def write_released_checkpoint(path: Path, net: Mapping[str, torch.Tensor],
                              ema: Mapping[str, torch.Tensor] | None = None) -> Path:
    """``torch.save`` of the model's state dict as the training framework writes it: ``net.`` (+ ``net_ema.``)."""
    state = {f"net.{k}": v for k, v in net.items()}
    if ema is not None:
        state.update({f"net_ema.{k}": v for k, v in ema.items()})
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, path)
    return path


def released_embedding(num_tokens: int, max_length: int = 16, width: int = 8, seed: int = 0) -> torch.Tensor:
    """(1, L, D) bfloat16, random on the first ``num_tokens`` positions and zero after, as the release stores."""
    g = torch.Generator().manual_seed(seed)
    emb = torch.zeros(1, max_length, width)
    emb[0, :num_tokens] = torch.randn(num_tokens, width, generator=g)
    return emb.to(torch.bfloat16)


def write_released_embeddings_pickle(path: Path, embeddings: Mapping[str, torch.Tensor]) -> Path:
    """``pickle.dump`` of {instruction: tensor}, as the release's save_embeddings writes libero_t5_embeddings.pkl."""
    with open(path, "wb") as f:
        pickle.dump(dict(embeddings), f)
    return path


def write_tiny_t5(directory: Path, words: list[str], d_model: int = 16, seed: int = 0) -> Path:
    """A random T5 encoder (2 layers, width ``d_model``) and a tokenizer over ``words``, saved to ``directory``."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors
    from transformers import T5Config, T5EncoderModel, T5TokenizerFast

    pieces = [("<pad>", 0.0), ("</s>", 0.0), ("<unk>", 0.0)] + [("\u2581" + w, -1.0) for w in sorted(set(words))]
    pieces += [(c, -6.0) for c in "abcdefghijklmnopqrstuvwxyz,.'"] + [("\u2581", -3.0)]
    tok = Tokenizer(models.Unigram(pieces, unk_id=2, byte_fallback=False))
    tok.pre_tokenizer = pre_tokenizers.Metaspace()
    tok.decoder = decoders.Metaspace()
    tok.post_processor = processors.TemplateProcessing(single="$A </s>", pair="$A </s> $B </s>",
                                                       special_tokens=[("</s>", 1)])
    tokenizer = T5TokenizerFast(tokenizer_object=tok, pad_token="<pad>", eos_token="</s>", unk_token="<unk>",
                                extra_ids=0)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = T5EncoderModel(T5Config(vocab_size=len(pieces), d_model=d_model, d_kv=4, d_ff=32, num_layers=2,
                                        num_heads=4, relative_attention_num_buckets=8)).eval()
    directory.mkdir(parents=True, exist_ok=True)
    tokenizer.save_pretrained(directory)
    model.save_pretrained(directory)
    return directory
