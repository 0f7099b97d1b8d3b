"""The Cosmos-Predict2-2B rows of ``scvc bench --device cuda``, run here at a tiny size on CPU in float32: the
parameter formula against built networks, the saved-activation count against a closed form and its extrapolation
against a wider, deeper network, the 2B geometry against the package's own checks, and every row's code path."""

from __future__ import annotations

import pytest
import torch

from scvc_lightning.benchmarks import cosmos2b, step
from scvc_lightning.benchmarks.cosmos2b import Cosmos2BSetup

pytestmark = pytest.mark.usefixtures("cosmos_extra", "one_thread")

CPU = torch.device("cpu")


@pytest.fixture
def one_thread():
    """Tiny networks run fastest on one thread, and do not fight the other processes of a shared machine for cores."""
    from scvc_lightning.verify import single_thread

    with single_thread():
        yield


def tiny_transformer(**overrides) -> dict:
    from scvc_lightning.denoisers.cosmos import TINY_TRANSFORMER

    return {**TINY_TRANSFORMER, "in_channels": 17, "out_channels": 16, "text_embed_dim": 16, **overrides}


# 32 px images -> tiny-VAE latents 16 x 4 x 4 (room for the 16 x 7 action chunk) -> 4 tokens a frame; 4 text tokens
TINY = Cosmos2BSetup(transformer=tiny_transformer(), vae={}, image_size=32, text_tokens=4, label="tiny Cosmos")


def built(config: dict) -> torch.nn.Module:
    from scvc_lightning import diffusers_backend

    return diffusers_backend.build_model(diffusers_backend.transformer_class(), config, seed=0)


@pytest.mark.parametrize("overrides", [
    {},
    {"extra_pos_embed_type": "learnable"},
    {"use_crossattn_projection": True, "crossattn_proj_in_channels": 24, "encoder_hidden_states_channels": 16},
    {"concat_padding_mask": False, "mlp_ratio": 2.5, "adaln_lora_dim": 4, "num_layers": 3},
    {"patch_size": (1, 1, 1), "num_attention_heads": 3, "attention_head_dim": 12, "out_channels": 8,
     "in_channels": 9},
], ids=["tiny", "learnable-pos", "t5-projection", "no-padding-mask-ratio-2.5", "patch-1-heads-3"])
def test_the_parameter_formula_is_the_built_networks_count(overrides) -> None:
    config = tiny_transformer(**overrides)
    assert cosmos2b.transformer_parameter_count(config) == sum(p.numel() for p in built(config).parameters())


def test_the_released_2b_network_has_the_formulas_two_billion_parameters() -> None:
    """The formula at the released sizes against diffusers' network built on the meta device (no memory)."""
    from scvc_lightning import diffusers_backend

    config = Cosmos2BSetup().transformer
    with torch.device("meta"):
        network = diffusers_backend.transformer_class()(**config)
    counted = sum(p.numel() for p in network.parameters())
    assert cosmos2b.transformer_parameter_count(config) == counted
    assert 1.9e9 < counted < 2.0e9  # "2B": width 2048, 28 blocks


def test_the_formula_refuses_what_it_does_not_count() -> None:
    with pytest.raises(ValueError, match="img_context_dim_in"):
        cosmos2b.transformer_parameter_count(tiny_transformer(img_context_dim_in=32))


def test_the_2b_geometry_is_what_the_package_accepts() -> None:
    """Cosmos Policy's 224 px images give Wan latents 16 x 28 x 28 (1,372 tokens over the 7 frames), which the 2B
    denoiser's own check accepts, and the Wan 2.1 VAE of the rows compresses 224 px to 28 (built on meta)."""
    from scvc_lightning.denoisers import CosmosPredict2Denoiser
    from scvc_lightning.wan import WanVAECodec

    setup = Cosmos2BSetup()
    assert setup.frame_shape == (16, 28, 28) and setup.num_frames == 7 and setup.tokens_per_row == 7 * 14 * 14
    assert setup.text_width == 1024 and setup.text_tokens == 512
    with torch.device("meta"):
        denoiser = CosmosPredict2Denoiser(frame_channels=16, transformer=dict(setup.transformer), missing_text="error")
        codec = WanVAECodec(config=dict(setup.vae))
    denoiser.check_latents(setup.num_frames, setup.frame_shape)
    assert codec.latent_shape(setup.image_size, setup.image_size) == setup.frame_shape
    assert int(denoiser.config["num_layers"]) == 28 and denoiser.text_dim == 1024


def test_the_saved_tensor_count_of_a_known_graph() -> None:
    """(exp(x).sin() * w).sum(): exp keeps its output (4,000 bytes), sin keeps the same tensor as its input, the
    product keeps sin's output (4,000) and w, which is excluded like a parameter; sum keeps no tensor."""
    x = torch.randn(1000, requires_grad=True)
    w = torch.randn(1000, requires_grad=True)
    assert cosmos2b.count_saved_bytes(lambda: (x.exp().sin() * w).sum(), [w]) == 8000
    assert cosmos2b.count_saved_bytes(lambda: (x.exp().sin() * w).sum()) == 12000


@pytest.mark.parametrize("autocast_dtype", [None, torch.bfloat16], ids=["float32", "cpu-autocast-bf16"])
def test_the_activation_estimate_predicts_a_wider_deeper_network(autocast_dtype) -> None:
    """The line in width fitted on heads of width 12 and 24 and 1 and 2 blocks, read at width 36 and 3 blocks, is
    the count of that network (every saved tensor is linear in the width); and a checkpointed forward keeps less than
    half of it."""
    from scvc_lightning.denoisers import CosmosPredict2Denoiser

    wide = Cosmos2BSetup(transformer=tiny_transformer(attention_head_dim=36, num_layers=3), vae={}, image_size=64,
                         text_tokens=8)
    estimate = cosmos2b.activation_estimate(wide, autocast_dtype=autocast_dtype, head_dims=(12, 24))
    denoiser = CosmosPredict2Denoiser(frame_channels=16, transformer=dict(wide.transformer), missing_text="error",
                                      fps=None).train()
    counted = cosmos2b.saved_bytes_per_row(denoiser, wide, CPU, autocast_dtype)
    assert estimate.per_row == pytest.approx(counted, rel=1e-9)
    assert estimate.num_layers == 3 and "estimate" in estimate.how
    element = 4 if autocast_dtype is None else 2
    assert estimate.hidden == wide.tokens_per_row * 72 * element  # one block input: N tokens x width 72
    denoiser.transformer.enable_gradient_checkpointing()
    checkpointed = cosmos2b.saved_bytes_per_row(denoiser, wide, CPU, autocast_dtype)
    assert checkpointed < 0.5 * counted


def test_the_step_memory_estimate_adds_states_copies_and_activations() -> None:
    est = cosmos2b.ActivationEstimate(per_block=10.0, base=5.0, hidden=2.0, num_layers=3, how="estimate")
    assert est.per_row == 35.0 and est.per_row_checkpointed == 5.0 + 3 * 2.0 + 10.0
    assert cosmos2b.step_memory_estimate(100, 4, est, checkpointing=False, autocast=True) == 100 * 18 + 4 * 35.0
    assert cosmos2b.step_memory_estimate(100, 4, est, checkpointing=True, autocast=False) == 100 * 16 + 4 * 21.0
    assert cosmos2b.step_memory_estimate(100, 4, est, True, False, frozen_params=7) == 100 * 16 + 7 * 4 + 4 * 21.0


def test_checkpointing_switches_on_and_off_without_changing_a_gradient() -> None:
    module = cosmos2b.build_module(TINY, CPU)
    batch = cosmos2b.synthetic_batch(TINY, 2)
    inputs = step.branch_inputs_of(module, batch)
    grads = []
    for enabled in (True, False):
        cosmos2b.set_checkpointing(module, enabled)
        assert module.denoiser.transformer.gradient_checkpointing is enabled
        step.make_branch_pass(module, *inputs, batched=True)()
        grads.append({n: p.grad.clone() for n, p in module.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) > 10
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], rtol=1e-5, atol=1e-7, msg=name)


def test_the_sequential_branches_keep_each_rows_text_embeddings() -> None:
    """With text embeddings in the batch (the 2B configuration refuses a batch without), the two sequential halves
    give the batched pass's gradients: each half is conditioned on its own rows' instructions."""
    module = cosmos2b.build_module(TINY, CPU)
    batch = cosmos2b.synthetic_batch(TINY, 2)
    inputs = step.branch_inputs_of(module, batch)
    assert inputs[3].text_embeddings.shape == (4, TINY.text_tokens, TINY.text_width)
    grads = []
    for batched in (True, False):
        step.make_branch_pass(module, *inputs, batched=batched)()
        grads.append({n: p.grad.clone() for n, p in module.named_parameters() if p.grad is not None})
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], rtol=1e-4, atol=1e-6, msg=name)
    shuffled = (*inputs[:3], inputs[3].select(torch.tensor([1, 0, 3, 2])))  # other rows' instructions
    step.make_branch_pass(module, *shuffled, batched=False)()
    moved = {n: p.grad for n, p in module.named_parameters() if p.grad is not None}
    assert any(not torch.allclose(moved[n], grads[1][n], rtol=1e-4, atol=1e-6) for n in moved)


def test_one_chunk_is_sampled_with_the_released_steps() -> None:
    module = cosmos2b.build_module(TINY, CPU).eval()
    calls = []
    forward = module.denoiser.forward
    module.denoiser.forward = lambda *a, **k: (calls.append(1), forward(*a, **k))[1]
    cosmos2b.chunk_fn(module, cosmos2b.synthetic_batch(TINY, 1, stored_latents=False), True, None)()
    assert len(calls) == cosmos2b.RELEASED_ACTION_STEPS == 5 and module.sampler == "euler"


@pytest.mark.slow
def test_every_row_runs_on_cpu_at_a_tiny_size() -> None:
    """The rows scvc bench --device cuda shows, through the same functions with a tiny network, float32, on CPU."""
    rows = cosmos2b.bench_cosmos2b(CPU, batch_size=2, small_batch_size=1, num_rounds=1, setup=TINY,
                                   autocast_dtype=None, require_cuda=False)
    figures = [r.figure for r in rows]
    expected = ["tiny Cosmos transformer: parameters",
                "tiny Cosmos: saved activations of one forward, per transformer row",
                "tiny Cosmos: one action chunk, batch 1, float32",
                "tiny Cosmos: training step with / without gradient checkpointing, batch 1 pair (2 transformer rows)",
                "tiny Cosmos: peak memory of a training step with / without checkpointing, batch 1 pair (2 transformer "
                "rows)",
                "tiny Cosmos: two branches, one batched fwd+bwd / two sequential, batch 1",
                "tiny Cosmos: two branches, peak memory batched / sequential, batch 1",
                "tiny Cosmos: training step, gradient checkpointing, batch 2 pairs (4 transformer rows)",
                "tiny Cosmos: peak memory of a training step, gradient checkpointing, batch 2 pairs (4 transformer "
                "rows)",
                "tiny Cosmos: two branches, one batched fwd+bwd / two sequential, batch 2",
                "tiny Cosmos: two branches, peak memory batched / sequential, batch 2"]
    assert figures == expected, figures
    assert not [r for r in rows if r.measured.startswith("not measured")]
    params = rows[0]
    assert params.ratio == "1.0000" and params.measured == params.reference.replace("from its config", "counted")
    assert rows[1].measured == "not counted: no CUDA device" and "estimated" in rows[1].reference
    assert rows[2].measured.endswith("ms / chunk") and float(rows[2].ratio) > 0
    assert all(r.measured.endswith("ms / step") for r in rows if "training step" in r.figure
               and "peak" not in r.figure)


def test_without_cuda_the_rows_say_where_they_run() -> None:
    (row,) = cosmos2b.bench_cosmos2b(CPU)
    assert row.measured.startswith("not measured: no CUDA device") and "--device cuda --only cosmos2b" in row.measured


@pytest.mark.slow
def test_a_step_that_does_not_fit_without_checkpointing_is_reported_and_the_rest_run(monkeypatch) -> None:
    """Without checkpointing one pair may not fit on the GPU: the checkpointed arm is still timed and measured, the
    other names the out-of-memory error, and the rows after it run."""
    switch = cosmos2b.set_checkpointing

    def no_room_without(module, enabled: bool) -> None:
        if not enabled:
            raise torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 9.00 GiB")
        switch(module, enabled)

    monkeypatch.setattr(cosmos2b, "set_checkpointing", no_room_without)
    rows = cosmos2b.bench_cosmos2b(CPU, batch_size=1, small_batch_size=1, num_rounds=1, setup=TINY,
                                   autocast_dtype=None, require_cuda=False)
    time_row, peak_row = (r for r in rows if "with / without" in r.figure)
    assert time_row.measured.endswith("ms / step") and peak_row.measured.endswith("iB")
    for row in (time_row, peak_row):
        assert row.reference == "CUDA out of memory without checkpointing (CUDA out of memory. Tried to allocate " \
                                "9.00 GiB)" and row.ratio == ""
    assert [r.figure for r in rows][-2:] == ["tiny Cosmos: two branches, one batched fwd+bwd / two sequential, batch 1",
                                             "tiny Cosmos: two branches, peak memory batched / sequential, batch 1"]
    assert not [r for r in rows if r.measured.startswith("not measured")]


def test_a_row_group_out_of_memory_becomes_one_row() -> None:
    def measure():
        raise torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 1.00 GiB\nmore detail")

    (row,) = cosmos2b._guarded("2B step", "at batch 8", measure, CPU)
    assert row.measured == ("not measured: CUDA out of memory at batch 8 (CUDA out of memory. Tried to allocate "
                            "1.00 GiB); lower the batch")
