"""The two parameterisations against their closed forms, and how the objective and the module take them up."""

from __future__ import annotations

import pytest
import torch

from scvc_lightning import edm
from scvc_lightning.blocks import BlockSpec, FrameRole
from scvc_lightning.consistency import SelectiveConsistency, selective_consistency_loss
from scvc_lightning.preconditioning import (EDMPreconditioning, RectifiedFlowPreconditioning, by_name)

SIGMAS = torch.tensor([[1e-4, 0.02, 0.3, 1.0], [2.0, 5.0, 40.0, 80.0]], dtype=torch.float64)  # (B, T)


def test_edm_is_exactly_the_edm_functions():
    pre = EDMPreconditioning(0.5)
    for sigma in (SIGMAS, SIGMAS[:, 0]):
        assert torch.equal(pre.c_skip(sigma), edm.c_skip(sigma, 0.5))
        assert torch.equal(pre.c_out(sigma), edm.c_out(sigma, 0.5))
        assert torch.equal(pre.c_in(sigma), edm.c_in(sigma, 0.5))
        assert torch.equal(pre.c_noise(sigma), edm.c_noise(sigma))
        assert torch.equal(pre.loss_weight(sigma), edm.loss_weight(sigma, 0.5))
    x = torch.randn(2, 4, 3, 2, 2, dtype=torch.float64)
    net = lambda x_in, c_noise: x_in * 0.3 + c_noise[..., None, None, None]  # noqa: E731
    assert torch.equal(pre.precondition(net, x, SIGMAS), edm.precondition(net, x, SIGMAS, 0.5))


def test_rectified_flow_closed_forms():
    """t = sigma / (sigma + 1); c_in x_sigma is the straight path (1 - t) x0 + t n; the true velocity n - x0 gives
    D = x0 exactly; the loss weight is (sigma^2 + 1) / sigma^2; sigma_data is 1."""
    pre = RectifiedFlowPreconditioning()
    s = SIGMAS
    t = s / (s + 1)
    assert pre.sigma_data == 1.0
    torch.testing.assert_close(pre.c_noise(s), t, rtol=0, atol=0)
    torch.testing.assert_close(pre.c_in(s), 1 - t, rtol=0, atol=0)
    torch.testing.assert_close(pre.c_skip(s), 1 - t, rtol=0, atol=0)
    torch.testing.assert_close(pre.c_out(s), -t, rtol=0, atol=0)
    torch.testing.assert_close(pre.loss_weight(s), (s ** 2 + 1) / s ** 2, rtol=1e-15, atol=0)
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(2, 4, 3, 2, 2, generator=g, dtype=torch.float64)
    n = torch.randn(x0.shape, generator=g, dtype=torch.float64)
    se, te = s[..., None, None, None], t[..., None, None, None]
    x_sigma = x0 + se * n
    torch.testing.assert_close(pre.c_in(se) * x_sigma, (1 - te) * x0 + te * n, rtol=1e-12, atol=1e-12)
    oracle = lambda x_in, c_noise: n - x0  # noqa: E731  the velocity of the straight path
    torch.testing.assert_close(pre.precondition(oracle, x_sigma, s), x0, rtol=1e-10, atol=1e-10)


def test_defaults_and_sigma_data_rules():
    assert by_name("edm") == EDMPreconditioning(0.5) and by_name("rectified_flow") == RectifiedFlowPreconditioning()
    with pytest.raises(ValueError, match="unknown parameterisation"):
        by_name("v_prediction")
    with pytest.raises(ValueError, match="sigma_data 1 by construction"):
        RectifiedFlowPreconditioning().with_sigma_data(0.5)
    assert EDMPreconditioning().with_sigma_data(0.2).sigma_data == 0.2
    rf = SelectiveConsistency(preconditioning=RectifiedFlowPreconditioning())
    assert rf.sigma_data == 1.0
    schedule = rf.noise_schedule  # Predict2's training levels: ln(sigma) ~ N(0, 1), times sqrt(frames)
    assert (schedule.p_mean, schedule.p_std, schedule.frame_scaling) == (0.0, 1.0, True)
    edm_default = SelectiveConsistency()
    assert edm_default.preconditioning == EDMPreconditioning(0.5)
    assert (edm_default.noise_schedule.p_mean, edm_default.noise_schedule.p_std) == (-1.2, 1.2)
    with pytest.raises(ValueError, match="sigma_data=0.5 but RectifiedFlowPreconditioning"):
        SelectiveConsistency(sigma_data=0.5, preconditioning=RectifiedFlowPreconditioning())


def test_objective_under_rectified_flow_is_the_closed_form():
    """Per pair: w(sigma) [1/2 |D0 - x0|^2 + 1/2 |Dp - xp|^2 + lambda |Pi_I (D0 - Dp)|^2] / N_supervised, with the
    rectified-flow weight (sigma^2 + 1) / sigma^2 on both sums."""
    spec = BlockSpec.cosmos_scene_only()
    sup = spec.mask((FrameRole.INVARIANT, FrameRole.COVARIANT))
    inv = spec.mask((FrameRole.INVARIANT,))
    g = torch.Generator().manual_seed(1)
    shape = (3, spec.num_frames, 2, 2, 2)
    d0, x0, dp, xp = (torch.randn(shape, generator=g, dtype=torch.float64) for _ in range(4))
    sigma = torch.tensor([0.1, 1.0, 7.0], dtype=torch.float64)
    terms = selective_consistency_loss(d0, x0, dp, xp, sigma, supervised_mask=sup, consistency_mask=inv,
                                       lambda_cv=2.0, sigma_data=1.0, preconditioning=RectifiedFlowPreconditioning())
    n = int(sup.sum()) * 8
    w = (sigma ** 2 + 1) / sigma ** 2
    supervised = w * 0.5 * (((d0 - x0)[:, sup] ** 2).flatten(1).sum(1) + ((dp - xp)[:, sup] ** 2).flatten(1).sum(1)) / n
    consistency = w * 2.0 * ((d0 - dp)[:, inv] ** 2).flatten(1).sum(1) / n
    torch.testing.assert_close(terms.supervised, supervised, rtol=1e-12, atol=0)
    torch.testing.assert_close(terms.consistency, consistency, rtol=1e-12, atol=0)


def test_module_takes_the_parameterisation_from_its_denoiser():
    from scvc_lightning.denoisers import ReferenceDenoiser
    from scvc_lightning.module import SCVCModule

    small = dict(num_frames=7, frame_channels=12, frame_height=8, frame_width=8, patch_size=4, dim=16, depth=1,
                 num_heads=2)
    rf = SCVCModule(denoiser=ReferenceDenoiser(**small, preconditioning=RectifiedFlowPreconditioning()))
    assert rf.objective.preconditioning == RectifiedFlowPreconditioning() and rf.objective.sigma_data == 1.0
    assert rf.sampler == "euler"  # Predict2's sampler
    assert SCVCModule(denoiser=ReferenceDenoiser(**small)).sampler == "euler"  # EDM's here, by measurement
    assert SCVCModule(denoiser=ReferenceDenoiser(**small, preconditioning=RectifiedFlowPreconditioning()),
                      sampler="heun").sampler == "heun"
    with pytest.raises(ValueError, match="sigma_data=1.0 but model.sigma_data=0.5"):
        SCVCModule(denoiser=ReferenceDenoiser(**small, preconditioning=RectifiedFlowPreconditioning()),
                   sigma_data=0.5)
    with pytest.raises(ValueError, match="sigma_data 1 by construction"):
        ReferenceDenoiser(**small, preconditioning=RectifiedFlowPreconditioning(), vector_sigma_data=0.1)
