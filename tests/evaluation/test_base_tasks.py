"""The camera track of chosen base tasks, and a policy that knows its instructions (no simulator)."""

from __future__ import annotations

from collections import Counter

import pytest
import torch

from scvc_lightning.evaluation.liberoplus import LiberoEvalConfig, empty_buckets, plan_cells

BASES = ["pick_up_the_chocolate_pudding_and_place_it_in_the_basket", "pick_up_the_ketchup_and_place_it_in_the_basket"]


def test_base_tasks_select_their_camera_tasks_and_name_the_empty_buckets():
    config = LiberoEvalConfig(suites=["libero_object"], buckets="all", trials=1, base_tasks=BASES)
    cells = plan_cells(config)
    assert {c.base_task for c in cells} == set(BASES)
    counts = Counter(c.bucket for c in cells)
    # from the benchmark's classification: pudding has 9 azimuth-interpolation tuples and no extrapolation,
    # ketchup 12 extrapolation and no interpolation; neither has a c3 endpoint +-2 tuple
    assert counts["c2_azimuth/interp"] == 9 and counts["c2_azimuth/extrap"] == 12 and counts["nominal"] == 2
    assert empty_buckets(config, cells) == ["c3_endpoint/pm2"]
    with pytest.raises(Exception, match="camera task"):
        plan_cells(LiberoEvalConfig(suites=["libero_object"], base_tasks=[
            "pick_up_the_ketchup_and_place_it_in_the_basket_view_0_0_100_2_350_initstate_0"]))
    with pytest.raises(Exception, match="not both"):
        LiberoEvalConfig(tasks=BASES, base_tasks=BASES)


def test_tuples_per_base_task_keep_every_base_task_of_a_bucket():
    """Per suite, 1 tuple per bucket keeps one base task's camera; per base task, every base task with tuples in
    a bucket keeps one (the within-task contrasts need both sides); spread as select_tuples spreads them."""
    both = BASES + ["pick_up_the_milk_and_place_it_in_the_basket"]
    per_suite = plan_cells(LiberoEvalConfig(suites=["libero_object"], buckets=["c2_azimuth/in_dist"], trials=1,
                                            base_tasks=both, tuples_per_bucket=1))
    per_task = plan_cells(LiberoEvalConfig(suites=["libero_object"], buckets=["c2_azimuth/in_dist"], trials=1,
                                           base_tasks=both, tuples_per_bucket=1, tuples_per="base_task"))
    everything = plan_cells(LiberoEvalConfig(suites=["libero_object"], buckets=["c2_azimuth/in_dist"], trials=1,
                                             base_tasks=both))
    assert len({c.camera for c in per_suite}) == 1
    with_tuples = {c.base_task for c in everything}
    assert len(with_tuples) == 3  # pudding 3, ketchup 2, milk 14 in-distribution azimuth tuples
    assert {c.base_task for c in per_task} == with_tuples
    assert all(len({c.camera for c in per_task if c.base_task == b}) == 1 for b in with_tuples)
    with pytest.raises(Exception, match="tuples_per"):
        LiberoEvalConfig(tuples_per="bucket")


def test_a_per_instruction_embedding_refuses_other_instructions_by_name():
    from scvc_lightning.denoisers.base import Conditioning
    from scvc_lightning.denoisers.reference import ReferenceDenoiser, UnknownInstructionError

    known = ["pick up the ketchup and place it in the basket", "pick up the milk and place it in the basket"]
    d = ReferenceDenoiser(frame_channels=12, dim=16, depth=1, num_heads=2, instructions=known)
    x = torch.randn(2, 7, 12, 8, 8)
    cond = Conditioning(frame_roles=torch.zeros(7, dtype=torch.long), conditioning_mask=torch.zeros(7, dtype=bool),
                        text=["Pick up the ketchup and place it in the basket.", known[1]])
    d(x, torch.ones(2, 7), cond)
    tokens, _ = d.network._text_tokens(cond, 2, torch.device("cpu"))
    assert tokens.shape == (2, 1, 16) and not torch.equal(tokens[0], tokens[1])  # one learned token each
    with pytest.raises(UnknownInstructionError, match="asked \\['lift the red cube'\\]"):
        d.network._text_tokens(Conditioning(frame_roles=cond.frame_roles, conditioning_mask=cond.conditioning_mask,
                                            text=["lift the red cube", known[0]]), 2, torch.device("cpu"))
    with pytest.raises(UnknownInstructionError, match="add them to model.denoiser.init_args.instructions"):
        d.check_instructions({"lift the red cube"})


def test_the_instruction_bias_starts_as_a_no_op_and_then_conditions_every_token():
    from scvc_lightning.denoisers.base import Conditioning
    from scvc_lightning.denoisers.reference import ReferenceDenoiser

    known = ["pick up the black bowl next to the ramekin and place it on the plate",
             "pick up the black bowl on the ramekin and place it on the plate"]
    torch.manual_seed(0)
    plain = ReferenceDenoiser(frame_channels=12, dim=16, depth=1, num_heads=2, instructions=known)
    with torch.no_grad():  # the output layers start at zero (D = c_skip x): give the tokens a say
        plain.network.patch_out.weight.normal_(0, 0.1)
        plain.network.vector_out.normal_(0, 0.1)
    torch.manual_seed(0)
    biased = ReferenceDenoiser(frame_channels=12, dim=16, depth=1, num_heads=2, instructions=known,
                               instruction_bias=True)
    missing = biased.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert missing == ["network.instruction_bias.weight"]  # its own table; everything else is the plain network's
    x, sigma = torch.randn(2, 7, 12, 8, 8), torch.full((2, 7), 1.5)
    cond = Conditioning(frame_roles=torch.zeros(7, dtype=torch.long), conditioning_mask=torch.zeros(7, dtype=bool),
                        text=known)
    assert torch.equal(plain(x, sigma, cond), biased(x, sigma, cond))  # zero at the start
    with torch.no_grad():
        biased.network.instruction_bias.weight[1] = 1.0  # the second instruction only
    moved = (biased(x, sigma, cond) - plain(x, sigma, cond)).abs().flatten(1).amax(dim=1)
    assert moved[0] == 0 and moved[1] > 0
    with pytest.raises(ValueError, match="instruction_bias adds the per-instruction embedding"):
        ReferenceDenoiser(frame_channels=12, dim=16, depth=1, num_heads=2, instruction_bias=True)



def test_text_film_starts_as_the_plain_network_and_scales_and_shifts_each_blocks_input():
    """text_film: zero at the start (the plain network's output); with weights, the input of block k is the
    previous block's output times (1 + gamma_k) plus beta_k, both read from the instruction's token, computed here
    from the embedding table by hand."""
    from scvc_lightning.denoisers.base import Conditioning
    from scvc_lightning.denoisers.reference import ReferenceDenoiser

    known = ["pick up the black bowl next to the ramekin and place it on the plate",
             "pick up the black bowl on the ramekin and place it on the plate"]
    torch.manual_seed(0)
    plain = ReferenceDenoiser(frame_channels=12, dim=16, depth=2, num_heads=2, instructions=known).eval()
    with torch.no_grad():
        plain.network.patch_out.weight.normal_(0, 0.1)
        plain.network.vector_out.normal_(0, 0.1)
    film = ReferenceDenoiser(frame_channels=12, dim=16, depth=2, num_heads=2, instructions=known,
                             text_film=True).eval()
    missing = film.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert missing == ["network.text_film.weight", "network.text_film.bias"]
    x, sigma = torch.randn(2, 7, 12, 8, 8), torch.full((2, 7), 1.5)
    cond = Conditioning(frame_roles=torch.zeros(7, dtype=torch.long), conditioning_mask=torch.zeros(7, dtype=bool),
                        text=known)
    with torch.no_grad():
        torch.testing.assert_close(film(x, sigma, cond), plain(x, sigma, cond), rtol=0, atol=1e-6)
        film.network.text_film.weight.normal_(0, 0.2)
        film.network.text_film.bias.normal_(0, 0.2)
    seen = {}
    layers = film.network.blocks.layers
    hooks = [layer.register_forward_pre_hook(lambda m, a, kw, k=k: seen.__setitem__(("in", k), a[0]),
                                             with_kwargs=True) for k, layer in enumerate(layers)]
    hooks += [layer.register_forward_hook(lambda m, a, out, k=k: seen.__setitem__(("out", k), out))
              for k, layer in enumerate(layers)]
    with torch.no_grad():
        moved = film(x, sigma, cond)
    for h in hooks:
        h.remove()
    context = film.network.instruction_embed.weight  # one token per instruction: its mean is itself
    params = (context @ film.network.text_film.weight.T + film.network.text_film.bias).reshape(2, 2, 2, 16)
    torch.testing.assert_close(seen[("in", 1)], seen[("out", 0)] * (1 + params[:, 1, 0, None]) + params[:, 1, 1, None])
    assert not torch.allclose(moved, plain(x, sigma, cond), atol=1e-3)


@pytest.mark.parametrize("overlay", ["reference_bias.yaml", "reference_film.yaml", "reference_shift.yaml"])
def test_each_libero_reference_overlay_builds_its_option_and_nothing_else(overlay):
    from pathlib import Path

    from scvc_lightning.augment import RandomShift
    from scvc_lightning.cli import lightning_cli

    repo = Path(__file__).resolve().parents[2]
    configs = ["method.yaml", "libero/model.yaml", "libero/reference.yaml", f"libero/{overlay}"]
    argv = [a for c in configs for a in ("--config", str(repo / "configs" / c))]
    cli = lightning_cli([*argv, "--data.shards", str(repo / "shards")], run=False)
    network = cli.model.denoiser.network
    options = {"reference_bias.yaml": network.instruction_bias is not None,
               "reference_film.yaml": network.text_film is not None,
               "reference_shift.yaml": isinstance(cli.model.augmentation, RandomShift)}
    assert [name for name, on in options.items() if on] == [overlay]
    assert network.instruction_embed.num_embeddings == 6
    assert cli.model.single_view and cli.trainer.max_steps == 10000
