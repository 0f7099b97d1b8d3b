"""The Cosmos Policy step estimate: its parameter count against diffusers' own network, its arithmetic against the
formulas of its docstring written out here (an estimate: nothing of it ran on a GPU)."""

from __future__ import annotations

import pytest
import torch
from scvc_testing import require_extra

from scvc_lightning.cosmos_estimate import (GIB, DiTShape, Hardware, Recipe, count_parameters, estimate,
                                            estimate_table, on_gpus, tokens_per_row)


@pytest.mark.parametrize("shape", [DiTShape(), DiTShape(width=24, num_blocks=2, num_heads=2, text_dim=8, lora=8,
                                                        channels=4)])
def test_the_parameter_count_is_diffusers_networks(shape):
    require_extra("diffusers", "cosmos")
    from diffusers.models.transformers.transformer_cosmos import CosmosTransformer3DModel

    from scvc_lightning.convert.cosmos_policy import PRESETS

    config = {**PRESETS["predict2-2b"], "in_channels": shape.channels + 1, "out_channels": shape.channels,
              "num_attention_heads": shape.num_heads, "attention_head_dim": shape.width // shape.num_heads,
              "num_layers": shape.num_blocks, "text_embed_dim": shape.text_dim, "adaln_lora_dim": shape.lora}
    with torch.device("meta"):
        model = CosmosTransformer3DModel(**config)
    assert count_parameters(shape) == sum(p.numel() for p in model.parameters())


def test_the_memory_and_time_follow_the_formulas():
    n = count_parameters()
    assert n == 1_956_413_440
    assert tokens_per_row(7) == 7 * 14 * 14 and tokens_per_row(9) == 1764
    hw = Hardware()
    one = estimate(Recipe(), hardware=hw)
    assert one["estimate"] is True
    assert one["static_gib"] == pytest.approx((18 * n + 4 * n) / GIB)
    tokens, d = 1372, 2048
    assert one["activation_gib_per_row"] == pytest.approx((28 * tokens * d * 2 + 20 * tokens * d * 2) / GIB)
    rows = int((80 * GIB - 4 * GIB - 22 * n) // (one["activation_gib_per_row"] * GIB))
    assert one["max_micro_batch_pairs"] == rows // 2 and one["accumulation"] == -(-720 // (rows // 2))
    assert one["peak_gib_at_micro_batch"] <= 80
    flops_row = 2 * n * tokens * 4 + 4 * 28 * (4 * tokens**2 * d + 4 * tokens * 512 * d)
    assert one["flops_per_step"] == pytest.approx(flops_row * 1440)
    assert one["seconds_per_step"] == pytest.approx(flops_row * 1440 / (989e12 * 0.4))
    eight = estimate(on_gpus(Recipe(), 8), hardware=hw)
    assert eight["static_gib"] == pytest.approx((18 * n / 8 + 4 * n) / GIB)
    assert eight["seconds_per_step"] == pytest.approx(one["seconds_per_step"] / 8)
    plain = estimate(Recipe(gradient_checkpointing=False), hardware=hw)
    assert plain["activation_gib_per_row"] == pytest.approx(28 * 20 * tokens * d * 2 / GIB)
    assert plain["max_micro_batch_pairs"] < one["max_micro_batch_pairs"]
    table = estimate_table()
    assert table.startswith("| ESTIMATE (not measured)") and table.count("\n") == 5
