"""Tier 1: exact minimisers of the package objective follow Proposition 2 to 1e-9."""

import pytest
import torch

from scvc_lightning.blocks import BlockSpec, FrameRole
from scvc_lightning.verify.shrinkage import (CONSISTENCY_SETTINGS, consistency_mask_for, exact_minimiser, run_tier1,
                                             two_view_targets)

SPEC = BlockSpec.cosmos_scene_only()
SUPERVISED = SPEC.mask((FrameRole.INVARIANT, FrameRole.COVARIANT))
COVARIANT = SPEC.mask((FrameRole.COVARIANT,))
INVARIANT = SPEC.mask((FrameRole.INVARIANT,))


def test_every_tier1_cell_matches_one_over_one_plus_four_lambda():
    cells = run_tier1()
    assert len(cells) == 3 * 2 * len(CONSISTENCY_SETTINGS)  # lambda {0.1, 0.5, 2} x rho {0, -1} x settings
    for cell in cells:
        assert cell.measured == pytest.approx(1.0 / (1.0 + 4.0 * cell.lambda_cv), rel=1e-9), cell
        assert cell.passed


@pytest.mark.parametrize("setting", CONSISTENCY_SETTINGS)
@pytest.mark.parametrize("lam", [0.0, 0.5, 2.0])
def test_minimiser_is_the_closed_form_of_proposition_2(setting, lam):
    """D_v* = mean(u) -/+ (u0 - up) / (2 (1 + 4 lambda)) on the covariant frame; shared targets are met exactly.

    With the consistency term on the covariant frame alone it covers 1 of the 4 supervised frames, so dividing the
    consistency sum by its own element count would give 1 / (1 + 16 lambda) here instead."""
    u0, up, sigma = two_view_targets(4, 0.0, SPEC, seed=3)
    m = exact_minimiser(u0, up, sigma, supervised_mask=SUPERVISED,
                        consistency_mask=consistency_mask_for(setting, SPEC), lambda_cv=lam)
    assert m.grad_norm < 1e-12
    mean, half_diff = (u0 + up) / 2, (u0 - up) / (2 * (1 + 4 * lam))
    torch.testing.assert_close(m.denoised_0[:, COVARIANT], (mean + half_diff)[:, COVARIANT], rtol=0, atol=1e-12)
    torch.testing.assert_close(m.denoised_p[:, COVARIANT], (mean - half_diff)[:, COVARIANT], rtol=0, atol=1e-12)
    torch.testing.assert_close(m.denoised_0[:, INVARIANT], u0[:, INVARIANT], rtol=0, atol=1e-12)
    torch.testing.assert_close(m.denoised_p[:, INVARIANT], up[:, INVARIANT], rtol=0, atol=1e-12)
    # conditioning frames are frame-replaced: the minimiser never touches them
    assert torch.equal(m.denoised_0[:, ~SUPERVISED], u0[:, ~SUPERVISED])


def test_antithetic_targets_are_built_as_stated():
    u0, up, _ = two_view_targets(3, -1.0, SPEC)
    assert torch.equal(up[:, COVARIANT], -u0[:, COVARIANT])
    assert torch.equal(up[:, INVARIANT], u0[:, INVARIANT])


def test_bad_inputs_are_refused():
    u0, up, sigma = two_view_targets(2, 0.0, SPEC)
    with pytest.raises(ValueError, match="float64"):
        exact_minimiser(u0.float(), up.float(), sigma.float(), supervised_mask=SUPERVISED,
                        consistency_mask=COVARIANT, lambda_cv=1.0)
    with pytest.raises(ValueError, match="rho"):
        two_view_targets(2, 0.5, SPEC)
    with pytest.raises(ValueError, match="setting"):
        consistency_mask_for("everything", SPEC)


def test_tier1_holds_under_the_rectified_flow_weight():
    """Predict2's weight (sigma^2 + 1) / sigma^2 multiplies both sums of a pair, so the minimisers follow the same law."""
    cells = run_tier1(preconditioning="rectified_flow")
    assert len(cells) == 3 * 2 * len(CONSISTENCY_SETTINGS)
    for cell in cells:
        assert cell.measured == pytest.approx(1.0 / (1.0 + 4.0 * cell.lambda_cv), rel=1e-9), cell


# ---- blocks beyond frames -----------------------------------------------------------------------------------------

from scvc_lightning.verify.shrinkage import TIER1_BLOCK_SHAPE, tier1_layout  # noqa: E402
from scvc_lightning.consistency import selective_consistency_loss  # noqa: E402


@pytest.mark.parametrize("preconditioning", ["edm", "rectified_flow"])
def test_tier1_holds_on_a_spec_with_blocks_of_another_size(preconditioning):
    """cosmos3_policy packed: a covariant frame of 8 elements beside an invariant action block of 12."""
    spec = BlockSpec.cosmos3_policy()
    layout = tier1_layout(spec)
    assert layout.block_shapes == (TIER1_BLOCK_SHAPE,) and layout.frame_numel == 8
    cells = run_tier1(block_spec=spec, preconditioning=preconditioning)
    assert len(cells) == 3 * 2 * len(CONSISTENCY_SETTINGS)
    for cell in cells:
        assert cell.measured == pytest.approx(1.0 / (1.0 + 4.0 * cell.lambda_cv), rel=1e-9), cell


@pytest.mark.parametrize("lam", [0.5, 2.0])
def test_mixed_spec_minimiser_is_the_closed_form_and_another_count_would_miss_it(lam):
    spec = BlockSpec.cosmos3_policy()
    layout = tier1_layout(spec, {"action": (5, 3)})
    sup, cov, inv = (layout.mask(r) for r in (("invariant", "covariant"), ("covariant",), ("invariant",)))
    u0, up, sigma = two_view_targets(4, 0.0, spec, seed=3, layout=layout)
    assert torch.equal(u0[:, inv], up[:, inv]) and not torch.equal(u0[:, cov], up[:, cov])
    m = exact_minimiser(u0, up, sigma, supervised_mask=sup, consistency_mask=cov, lambda_cv=lam)
    mean, half_diff = (u0 + up) / 2, (u0 - up) / (2 * (1 + 4 * lam))
    torch.testing.assert_close(m.denoised_0[:, cov], (mean + half_diff)[:, cov], rtol=0, atol=1e-12)
    torch.testing.assert_close(m.denoised_p[:, inv], up[:, inv], rtol=0, atol=1e-12)
    # the same objective with the consistency sum over its own 8 elements instead of the 23 supervised ones would
    # weigh lambda by 23 / 8: its minimiser shrinks to 1 / (1 + 4 (23/8) lambda), not the law
    ratio = int(sup.sum()) / int(cov.sum())
    wrong = exact_minimiser(u0, up, sigma, supervised_mask=sup, consistency_mask=cov, lambda_cv=lam * ratio)
    shrink = float(((wrong.denoised_0 - wrong.denoised_p)[:, cov].norm() / (u0 - up)[:, cov].norm()))
    assert shrink == pytest.approx(1 / (1 + 4 * lam * ratio), rel=1e-9)
    assert abs(shrink - 1 / (1 + 4 * lam)) > 0.05
    terms = selective_consistency_loss(m.denoised_0, u0, m.denoised_p, up, sigma, supervised_mask=sup,
                                       consistency_mask=cov, lambda_cv=lam, sigma_data=0.5)
    assert bool((terms.consistency > 0).all())
