"""The objective of Eq. (1) against Lemma 1, Proposition 2 and its stated contracts."""

import math

import pytest
import torch

from scvc_lightning import edm
from scvc_lightning.blocks import BlockSpec
from scvc_lightning.consistency import (
    InvariantTargetMismatch, SelectiveConsistency, check_invariant_targets, lambda_at, random_derangement,
    selective_consistency_loss,
)

SPEC = BlockSpec.cosmos_scene_only()
T, C, H, W = 7, 2, 3, 3
SD = 0.5


def rand(*shape, seed=0):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def masks(frames="invariant"):
    obj = SelectiveConsistency(SPEC, frames=frames)
    return obj.supervised_mask, obj.consistency_mask


@pytest.mark.parametrize("lam", [0.0, 0.1, 0.5, 2.0, 7.3])
def test_lemma_1_mean_residual_identity_float64(lam):
    # On the invariant block both branches share the target u. Lemma 1: 1/2(|D0-u|^2+|Dp-u|^2) + lam |D0-Dp|^2
    # = |Dbar-u|^2 + (1+4 lam)|delta|^2. Restrict everything to the invariant frames so the package's per-sample
    # value, times the element count and divided by w(sigma), is exactly the left side.
    sup = torch.zeros(T, dtype=torch.bool)
    sup[list(SPEC.invariant)] = True
    d0, dp, u = rand(4, T, C, H, W, seed=1), rand(4, T, C, H, W, seed=2), rand(4, T, C, H, W, seed=3)
    sigma = torch.tensor([0.1, 0.7, 2.0, 11.0], dtype=torch.float64)
    terms = selective_consistency_loss(d0, u, dp, u, sigma, supervised_mask=sup, consistency_mask=sup,
                                       lambda_cv=lam, sigma_data=SD)
    n = int(sup.sum()) * C * H * W
    w = (sigma**2 + SD**2) / (sigma * SD) ** 2
    package = terms.loss * n / w
    inv = list(SPEC.invariant)
    dbar, delta = (d0 + dp) / 2, (d0 - dp) / 2
    right = ((dbar - u)[:, inv] ** 2).flatten(1).sum(-1) + (1 + 4 * lam) * (delta[:, inv] ** 2).flatten(1).sum(-1)
    assert torch.allclose(package, right, rtol=1e-12, atol=0)


def test_per_element_normalisation_is_the_supervised_count():
    # One element differs on the invariant block: the consistency term must be lam * w * diff^2 / (supervised
    # elements), NOT divided by the (smaller) invariant count.
    sup, cons = masks()
    d0 = torch.zeros(1, T, C, H, W, dtype=torch.float64)
    dp = d0.clone()
    dp[0, 3, 0, 0, 0] = 1.0
    sigma = torch.tensor([1.0], dtype=torch.float64)
    terms = selective_consistency_loss(d0, d0, dp, d0, sigma, supervised_mask=sup, consistency_mask=cons,
                                       lambda_cv=2.0, sigma_data=SD)
    w = (1 + SD**2) / SD**2
    num_supervised = 4 * C * H * W  # frames 3, 4, 5, 6
    assert math.isclose(terms.consistency.item(), 2.0 * w / num_supervised, rel_tol=1e-12)


@pytest.mark.parametrize("lam", [0.1, 0.5, 2.0])
def test_proposition_2_minimiser_recovered_by_gradient_descent(lam):
    # Wrong-coordinate setting: consistency also on the covariant frame whose targets differ across views.
    sup, cons = masks("invariant_and_covariant")
    u0, up = rand(2, T, C, H, W, seed=4), rand(2, T, C, H, W, seed=5)
    u0[:, :3] = 0
    up[:, :3] = 0
    u0[:, list(SPEC.invariant)] = up[:, list(SPEC.invariant)]  # invariant targets shared
    d0 = torch.zeros_like(u0, requires_grad=True)
    dp = torch.zeros_like(up, requires_grad=True)
    sigma = torch.tensor([0.8, 3.0], dtype=torch.float64)
    opt = torch.optim.SGD([d0, dp], lr=0.15)  # Hessian eigenvalues 1 and 1 + 4 lam
    scale = 4 * C * H * W / edm.loss_weight(sigma, SD)  # undo the normalisation for a well-conditioned step
    for _ in range(400):
        opt.zero_grad()
        terms = selective_consistency_loss(d0, u0, dp, up, sigma, supervised_mask=sup, consistency_mask=cons,
                                           lambda_cv=lam, sigma_data=SD)
        (terms.loss * scale).sum().backward()
        opt.step()
    cov = list(SPEC.covariant)
    expected_diff = (u0 - up)[:, cov] / (1 + 4 * lam)
    assert torch.allclose((d0 - dp)[:, cov].detach(), expected_diff, atol=1e-9)
    assert torch.allclose(((d0 + dp) / 2)[:, cov].detach(), ((u0 + up) / 2)[:, cov], atol=1e-9)
    bias = -(2 * lam / (1 + 4 * lam)) * (u0 - up)[:, cov]
    assert torch.allclose((d0 - u0)[:, cov].detach(), bias, atol=1e-9)


@pytest.mark.parametrize("frames, covariant_grad_nonzero", [("invariant", False), ("invariant_and_covariant", True)])
def test_consistency_gradient_support(frames, covariant_grad_nonzero):
    sup, cons = masks(frames)
    d0 = rand(3, T, C, H, W, seed=6).requires_grad_(True)
    dp = rand(3, T, C, H, W, seed=7).requires_grad_(True)
    x = rand(3, T, C, H, W, seed=8)
    terms = selective_consistency_loss(d0, x, dp, x, torch.ones(3, dtype=torch.float64), supervised_mask=sup,
                                       consistency_mask=cons, lambda_cv=2.0, sigma_data=SD)
    (g0,) = torch.autograd.grad(terms.consistency.sum(), d0)
    for i in SPEC.conditioning:
        assert bool((g0[:, i] == 0).all())
    assert bool((g0[:, 5] != 0).any()) == covariant_grad_nonzero
    if not covariant_grad_nonzero:
        assert bool((g0[:, 5] == 0).all())
    for i in SPEC.invariant:
        assert bool((g0[:, i] != 0).any())


def test_lambda_zero_is_the_two_view_supervised_loss():
    sup, cons = masks()
    d0, dp = rand(4, T, C, H, W, seed=9), rand(4, T, C, H, W, seed=10)
    x0, xp = rand(4, T, C, H, W, seed=11), rand(4, T, C, H, W, seed=12)
    sigma = torch.tensor([0.2, 0.5, 1.0, 4.0], dtype=torch.float64)
    terms = selective_consistency_loss(d0, x0, dp, xp, sigma, supervised_mask=sup, consistency_mask=cons,
                                       lambda_cv=0.0, sigma_data=SD)
    w = edm.loss_weight(sigma, SD)
    n = 4 * C * H * W
    sq = lambda a, b: ((a - b)[:, 3:] ** 2).flatten(1).sum(-1)  # frames 3..6 are supervised
    expected = 0.5 * w * (sq(d0, x0) + sq(dp, xp)) / n
    assert torch.equal(terms.consistency, torch.zeros(4, dtype=torch.float64))
    assert torch.allclose(terms.loss, expected, rtol=1e-12)


def test_rollout_rows_are_supervised_once_and_have_no_consistency():
    sup, cons = masks()
    d0, dp, x0 = rand(2, T, C, H, W, seed=13), rand(2, T, C, H, W, seed=14), rand(2, T, C, H, W, seed=15)
    sigma = torch.ones(2, dtype=torch.float64)
    is_pair = torch.tensor([True, False])
    terms = selective_consistency_loss(d0, x0, dp, x0, sigma, supervised_mask=sup, consistency_mask=cons,
                                       lambda_cv=2.0, sigma_data=SD, is_pair=is_pair)
    w = edm.loss_weight(sigma, SD)[1]
    n = 4 * C * H * W
    assert terms.consistency[1].item() == 0.0 and terms.consistency[0].item() > 0
    assert math.isclose(terms.supervised[1].item(), (w * ((d0 - x0)[1, 3:] ** 2).sum() / n).item(), rel_tol=1e-12)


def test_lambda_ramp_values():
    assert lambda_at(0, 1000, 2.0, 0.02) == 0.0
    assert lambda_at(10, 1000, 2.0, 0.02) == pytest.approx(1.0)
    assert lambda_at(20, 1000, 2.0, 0.02) == pytest.approx(2.0)
    assert lambda_at(500, 1000, 2.0, 0.02) == pytest.approx(2.0)
    assert lambda_at(5, 1000, 2.0, 0.0) == 2.0
    assert lambda_at(5, None, 2.0, 0.02) == 2.0
    assert lambda_at(5, 1000, 0.0, 0.02) == 0.0
    obj = SelectiveConsistency(SPEC, lambda_cv=3.0, ramp_fraction=0.1)
    assert obj.lambda_at(25, 1000) == pytest.approx(0.75)


def test_shared_noise_is_identical_and_independent_noise_is_not():
    x = torch.zeros(5, T, C, H, W)
    shared = SelectiveConsistency(SPEC, noise="shared").draw_noise(x, torch.Generator().manual_seed(0))
    assert torch.equal(shared.sigma_0, shared.sigma_p) and torch.equal(shared.noise_0, shared.noise_p)
    indep = SelectiveConsistency(SPEC, noise="independent").draw_noise(x, torch.Generator().manual_seed(0))
    assert not torch.equal(indep.noise_0, indep.noise_p)
    assert not bool((indep.sigma_0 == indep.sigma_p).any())
    # same generator state, same first draw: independence adds a second draw, it does not change the first
    assert torch.equal(indep.noise_0, shared.noise_0)


def test_derangement_has_no_fixed_points_and_skips_rollout_rows():
    obj = SelectiveConsistency(SPEC, pairing="derangement")
    is_pair = torch.tensor([True, False, True, True, False, True, True])
    gen = torch.Generator().manual_seed(0)
    for _ in range(200):
        perm = obj.pair_permutation(is_pair, gen)
        pairs = is_pair.nonzero().flatten()
        assert bool((perm[pairs] != pairs).all())
        assert sorted(perm[pairs].tolist()) == pairs.tolist()
        assert perm[1].item() == 1 and perm[4].item() == 4
    for n in (2, 3, 10):
        assert not bool((random_derangement(n, gen) == torch.arange(n)).any())
    with pytest.raises(ValueError, match="at least 2 pair rows"):
        obj.pair_permutation(torch.tensor([True, False]), gen)
    assert torch.equal(SelectiveConsistency(SPEC).pair_permutation(is_pair), torch.arange(7))


def test_invariant_target_check_fires_on_a_mismatched_pair():
    x0 = rand(3, T, C, H, W, seed=16)
    xp = x0.clone()
    xp[:, 5] += 1.0  # covariant frame may differ
    check_invariant_targets(x0, xp, SPEC.mask(["invariant"]), torch.ones(3, dtype=torch.bool))
    xp[1, 4, 0, 0, 0] += 1e-12
    with pytest.raises(InvariantTargetMismatch, match=r"sample-b \(frames \['future_proprio'\]\)"):
        check_invariant_targets(x0, xp, SPEC.mask(["invariant"]), torch.ones(3, dtype=torch.bool),
                                keys=["sample-a", "sample-b", "sample-c"], frame_names=[f.name for f in SPEC.frames])
    # a rollout row is exempt
    check_invariant_targets(x0, xp, SPEC.mask(["invariant"]), torch.tensor([True, False, True]))


@pytest.mark.parametrize("kwargs, message", [
    ({"lambda_cv": -1.0}, "lambda_cv must be a finite number >= 0"),
    ({"lambda_cv": float("nan")}, "lambda_cv must be a finite number >= 0"),
    ({"ramp_fraction": 1.5}, "ramp_fraction must lie in"),
    ({"frames": "all"}, "frames must be one of"),
    ({"noise": "fresh"}, "noise must be one of"),
    ({"pairing": "random"}, "pairing must be one of"),
])
def test_bad_options_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SelectiveConsistency(SPEC, **kwargs)


# ---- blocks beyond frames -----------------------------------------------------------------------------------------

from scvc_lightning.blocks import BlockLayout  # noqa: E402


def mixed_layout(action_shape=(4, 3)):
    """cosmos3_policy with frames of 8 elements and an action block of another size."""
    return BlockLayout.of(BlockSpec.cosmos3_policy(), (2, 2, 2), {"actions": action_shape})


@pytest.mark.parametrize("action_shape", [(4, 3), (16, 7), (1, 1)])
def test_on_blocks_of_any_size_both_sums_share_the_supervised_element_count(action_shape):
    """Per element exactly 1/2|D0-u0|^2 + 1/2|Dp-up|^2 + lambda|D0-Dp|^2 over the supervised elements (future frame
    and action block), whatever the action block's size: the objective written out here by hand."""
    layout = mixed_layout(action_shape)
    g = torch.Generator().manual_seed(0)
    b = 3
    d0, u0, dp, up = (torch.randn(layout.shape(b), generator=g, dtype=torch.float64) for _ in range(4))
    sigma = torch.rand(b, generator=g, dtype=torch.float64) + 0.5
    scvc = SelectiveConsistency("cosmos3_policy", lambda_cv=0.7, ramp_fraction=0.0)
    terms = scvc(d0, u0, dp, up, sigma, layout=layout)
    sup = torch.zeros(layout.num_elements, dtype=torch.bool)
    sup[8:] = True  # the future frame and the action block
    action = torch.zeros_like(sup)
    action[16:] = True
    w = edm.loss_weight(sigma, 0.5)
    count = 8 + math.prod(action_shape)
    expected_sup = w * 0.5 * (((d0 - u0) ** 2)[:, sup].sum(1) + ((dp - up) ** 2)[:, sup].sum(1)) / count
    expected_cons = 0.7 * w * ((d0 - dp) ** 2)[:, action].sum(1) / count
    torch.testing.assert_close(terms.supervised, expected_sup)
    torch.testing.assert_close(terms.consistency, expected_cons)


def test_blocks_need_their_layout_and_packed_tensors():
    scvc = SelectiveConsistency("cosmos3_policy")
    x = torch.zeros(2, 28)
    with pytest.raises(ValueError, match=r"blocks \['action'\] beside its frames: pass their layout"):
        scvc(x, x, x, x, torch.ones(2))
    with pytest.raises(ValueError, match=r"packed \(B, 28\), got \(2, 2, 2, 2, 2\)"):
        y = torch.zeros(2, 2, 2, 2, 2)
        scvc(y, y, y, y, torch.ones(2), layout=mixed_layout())
    with pytest.raises(ValueError, match="the layout is of spec"):
        SelectiveConsistency("cosmos_scene_only").masks(mixed_layout())


def test_noise_on_blocks_is_shared_per_pair_and_scaled_by_the_latent_frame_count():
    from scvc_lightning.edm import LogNormalSchedule

    layout = mixed_layout()
    target = torch.zeros(layout.shape(5))
    scvc = SelectiveConsistency("cosmos3_policy", noise_schedule=LogNormalSchedule(frame_scaling=True))
    draw = scvc.draw_noise(target, generator=torch.Generator().manual_seed(0))
    assert draw.noise_0.shape == (5, 28) and draw.noise_p is draw.noise_0 and draw.sigma_p is draw.sigma_0
    # the schedule sees the 2 latent frames, not the 28 packed elements
    again = LogNormalSchedule(frame_scaling=True).sample(5, num_frames=2, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(draw.sigma_0, again.to(draw.sigma_0.dtype))
    independent = SelectiveConsistency("cosmos3_policy", noise="independent").draw_noise(target)
    assert not torch.equal(independent.noise_0, independent.noise_p)


def test_wrong_coordinate_on_blocks_covers_the_future_frame_too():
    layout = mixed_layout()
    masks = SelectiveConsistency("cosmos3_policy", frames="invariant_and_covariant").masks(layout)
    assert masks.consistency.tolist() == [False] * 8 + [True] * 20
    assert SelectiveConsistency("cosmos3_policy").masks(layout).consistency.tolist() == [False] * 16 + [True] * 12
    assert masks.conditioning.tolist() == [True] * 8 + [False] * 20
