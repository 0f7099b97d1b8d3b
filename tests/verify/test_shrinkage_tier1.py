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
