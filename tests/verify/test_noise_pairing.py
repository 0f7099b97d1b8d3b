"""Proposition 3: independent noise adds 2 tr Cov_n(D0, Dp) to the consistency term (Monte Carlo, seeded)."""

import pytest
import torch

from scvc_testing import make_batch, make_stats
from scvc_lightning.blocks import BlockSpec, FrameRole
from scvc_lightning.verify.noise_pairing import RandomDenoiser, noise_pairing_check, noise_pairing_for_module

SPEC = BlockSpec.cosmos_scene_only()


def two_view_targets(num_pairs=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    u0 = 0.5 * torch.randn(num_pairs, SPEC.num_frames, 2, 2, 2, generator=g, dtype=torch.float64)
    up = u0.clone()
    cov = SPEC.mask((FrameRole.COVARIANT,))
    up[:, cov] = 0.5 * torch.randn(up[:, cov].shape, generator=g, dtype=torch.float64)
    return u0, up


def test_linear_denoisers_match_the_closed_form_covariance():
    """D_v(x) = A_v x + c_v: Cov_n(D0, Dp) = sigma^2 A0 Ap^T, so both sides equal 2 sigma^2 tr(A0 Ap^T)."""
    u0, up = two_view_targets()
    n = u0[0].numel()
    g = torch.Generator().manual_seed(1)
    a0 = torch.randn(n, n, generator=g, dtype=torch.float64) / n ** 0.5
    ap = a0 + 0.5 * torch.randn(n, n, generator=g, dtype=torch.float64) / n ** 0.5
    c = torch.randn(n, generator=g, dtype=torch.float64)

    def linear(a):
        return lambda x, sigma: (x.flatten(1) @ a.T + c).reshape(x.shape)

    sigma = 0.7
    exact = 2 * sigma ** 2 * float(torch.trace(a0 @ ap.T))
    r = noise_pairing_check(linear(a0), linear(ap), u0, up, sigma, num_draws=400, seed=0)
    assert abs(r.two_trace_cov - exact) < 4 * r.two_trace_cov_se
    assert abs(r.gap - exact) < 4 * r.gap_se
    assert r.agrees()
    assert r.independent - r.shared == pytest.approx(r.gap)


@pytest.mark.parametrize("sigma", [0.05, 0.5, 3.0])
def test_nonlinear_denoiser_sides_agree_within_monte_carlo_error(sigma):
    u0, up = two_view_targets()
    net = RandomDenoiser(u0[0].numel(), seed=2).double()
    r = noise_pairing_check(net, net, u0, up, sigma, num_draws=200, seed=1, frame_mask=SPEC.mask((FrameRole.INVARIANT,)))
    assert r.two_trace_cov > 10 * r.two_trace_cov_se  # the term is clearly non-zero at every sigma
    assert abs(r.z) < 4


def test_exact_invariance_leaves_twice_the_variance():
    """D0 == Dp == D: the shared-noise term is exactly 0, the independent one 2 tr Var(D) > 0."""
    u0, _ = two_view_targets()
    net = RandomDenoiser(u0[0].numel(), seed=3).double()
    r = noise_pairing_check(net, net, u0, u0, 0.5, num_draws=100, seed=0)
    assert r.shared == 0.0
    assert r.gap > 0 and r.two_trace_cov > 0 and r.agrees()


def test_a_branch_that_changes_between_draws_is_caught():
    """The identity needs n and n' to reach the same denoiser; one that drifts on its second call breaks it."""
    u0, up = two_view_targets()
    net = RandomDenoiser(u0[0].numel(), seed=4).double()
    calls = {"n": 0}

    def drifting(x, sigma):
        calls["n"] += 1
        return net(x, sigma) + (0.3 if calls["n"] % 2 == 0 else 0.0)  # every fresh-draw call is shifted

    r = noise_pairing_check(net, drifting, u0, up, 0.5, num_draws=100, seed=0)
    assert not r.agrees()


def test_bad_arguments_are_refused():
    u0, up = two_view_targets()
    net = RandomDenoiser(u0[0].numel()).double()
    with pytest.raises(ValueError, match="num_draws"):
        noise_pairing_check(net, net, u0, up, 0.5, num_draws=2)
    with pytest.raises(ValueError, match="sigma"):
        noise_pairing_check(net, net, u0, up, 0.0)
    with pytest.raises(ValueError, match="shape"):
        noise_pairing_check(net, net, u0, up[:, :3], 0.5)


def test_module_contract_runs_through_denoise_pairs():
    """The --ckpt path on an in-memory SCVCModule: pair rows only, invariant frames, both sides agree."""
    from scvc_lightning.denoisers import ReferenceDenoiser
    from scvc_lightning.latents import SpaceToDepthCodec
    from scvc_lightning.module import SCVCModule

    torch.manual_seed(0)
    denoiser = ReferenceDenoiser(num_frames=7, frame_channels=12, frame_height=8, frame_width=8, patch_size=4,
                                 dim=32, depth=1, num_heads=2)
    module = SCVCModule(codec=SpaceToDepthCodec(2), denoiser=denoiser).eval()
    module.set_normalization(make_stats())
    batch = make_batch(batch_size=4, num_rollout=1)
    (r,) = noise_pairing_for_module(module, batch, [0.5], num_draws=48, seed=0)
    assert r.num_draws == 48 and r.two_trace_cov > 0
    assert abs(r.z) < 4
