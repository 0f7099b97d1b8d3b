"""Held-out guard metrics: exact values on hand-built predictions, the floor, DDP-style merging, determinism."""

import math

import numpy as np
import pytest
import torch

from scvc_lightning.blocks import BlockSpec
from scvc_lightning.metrics import (CovariantGuardRatio, InvariantDisagreement, covariant_guard_ratio, freeze_floor,
                                    invariant_disagreement)

SPEC = BlockSpec.cosmos_scene_only()  # covariant frame 5; invariant frames 3, 4, 6
SIGMAS = (0.1, 1.0)


def hand_built():
    """Three pairs, frames of 2 elements. On frame 5: D0 - Dp and x0 - xp chosen so every norm is an integer."""
    d0, dp, x0, xp = (torch.zeros(3, 7, 2, 1, 1) for _ in range(4))
    d0[:, 5, :, 0, 0] = torch.tensor([[1.0, 0.0], [0.0, 3.0], [1.0, 1.0]])  # num^2 = 1, 9, 2
    x0[:, 5, :, 0, 0] = torch.tensor([[2.0, 0.0], [0.0, 4.0], [0.1, 0.0]])  # den^2 = 4, 16, 0.01
    d0[:, 3, 0, 0, 0] = torch.tensor([1.0, 2.0, 2.0])  # invariant disagreement on frame 3 only
    # values on non-covariant frames must not enter the guard
    x0[:, 3] = 7.0
    return d0, dp, x0, xp


def test_exact_ratios_per_sigma_and_pooled():
    d0, dp, x0, xp = hand_built()
    sigma = torch.tensor([0.1, 1.0, 1.0])
    m = CovariantGuardRatio(sigmas=SIGMAS, block_spec=SPEC)
    m.update(d0, dp, x0, xp, sigma)
    out = m.compute()
    assert float(out["sigma_0.1"]) == pytest.approx(math.sqrt(1 / 4))
    assert float(out["sigma_1"]) == pytest.approx(math.sqrt(11 / 16.01))
    assert float(out["pooled"]) == pytest.approx(math.sqrt(12 / 20.01))
    pure = covariant_guard_ratio(d0, dp, x0, xp, sigma, covariant_mask=SPEC.mask(["covariant"]), sigmas=SIGMAS)
    assert pure.keys() == out.keys()
    for k in out:
        assert float(pure[k]) == pytest.approx(float(out[k]))


def test_floor_excludes_pairs_without_a_view_difference():
    d0, dp, x0, xp = hand_built()
    m = CovariantGuardRatio(sigmas=SIGMAS, block_spec=SPEC, floor=0.05)
    m.update(d0, dp, x0, xp, 1.0)
    assert float(m.compute()["pooled"]) == pytest.approx(math.sqrt(10 / 20))  # pair 2 (den^2 = 0.01) dropped
    assert m.num_excluded.tolist() == [0, 1] and m.num_pairs.tolist() == [0, 2]
    assert math.isnan(float(m.compute()["sigma_0.1"]))  # no pair evaluated there


def test_freeze_floor_takes_the_quantile_of_the_first_evaluation():
    rng = np.random.default_rng(0)
    den = rng.exponential(size=200)
    assert freeze_floor(torch.tensor(den), 0.05) == pytest.approx(float(np.quantile(den, 0.05)))
    d0, dp, x0, xp = hand_built()
    m = CovariantGuardRatio(sigmas=SIGMAS, block_spec=SPEC)
    m.update(d0, dp, x0, xp, 1.0)
    floor = m.freeze_floor(quantile=0.5)
    assert floor == pytest.approx(4.0)  # median of {0.01, 4, 16}
    m.reset()
    m.update(d0, dp, x0, xp, 1.0)
    assert float(m.compute()["pooled"]) == pytest.approx(math.sqrt(10 / 20))
    with pytest.raises(ValueError, match="quantile"):
        freeze_floor(torch.ones(3), 1.0)
    with pytest.raises(RuntimeError, match="first evaluation"):
        CovariantGuardRatio(sigmas=SIGMAS, block_spec=SPEC).freeze_floor()


def test_rollout_rows_and_off_grid_sigmas():
    d0, dp, x0, xp = hand_built()
    m = CovariantGuardRatio(sigmas=SIGMAS, block_spec=SPEC)
    m.update(d0, dp, x0, xp, 1.0, is_pair=torch.tensor([True, False, True]))
    assert float(m.compute()["pooled"]) == pytest.approx(math.sqrt(3 / 4.01))
    with pytest.raises(ValueError, match="not on the guard grid"):
        m.update(d0, dp, x0, xp, 0.5)
    with pytest.raises(ValueError, match="sigmas"):
        CovariantGuardRatio(sigmas=(1.0, 1.0))


def test_split_and_merged_updates_equal_one_pass_in_any_order():
    """What DDP's sum reduction does: states of two ranks added give the same ratio as one process."""
    g = torch.Generator().manual_seed(0)
    d0, dp, x0, xp = (torch.randn(10, 7, 3, 2, 2, generator=g) for _ in range(4))
    sigma = torch.tensor(SIGMAS)[torch.randint(0, 2, (10,), generator=g)]
    whole = CovariantGuardRatio(sigmas=SIGMAS, block_spec=SPEC, floor=0.5)
    whole.update(d0, dp, x0, xp, sigma)
    rank0, rank1 = (CovariantGuardRatio(sigmas=SIGMAS, block_spec=SPEC, floor=0.5) for _ in range(2))
    perm = torch.randperm(10, generator=g)
    a, b = perm[:4], perm[4:]
    rank0.update(d0[a], dp[a], x0[a], xp[a], sigma[a])
    rank1.update(d0[b], dp[b], x0[b], xp[b], sigma[b])
    rank0.merge_state(rank1)
    for key, value in whole.compute().items():
        assert float(rank0.compute()[key]) == pytest.approx(float(value), rel=1e-12)
    again = CovariantGuardRatio(sigmas=SIGMAS, block_spec=SPEC, floor=0.5)
    again.update(d0, dp, x0, xp, sigma)
    assert all(torch.equal(again.compute()[k], v) for k, v in whole.compute().items())


def test_invariant_disagreement_is_the_rms_per_frame():
    d0, dp, _, _ = hand_built()
    m = InvariantDisagreement(block_spec=SPEC)
    m.update(d0[:2], dp[:2])
    m.update(d0[2:], dp[2:])
    out = m.compute()
    assert list(out) == ["action", "future_proprio", "value"]
    # frame 3 holds one non-zero element per pair (1, 2, 2) out of 3 pairs x 2 elements
    assert float(out["action"]) == pytest.approx(math.sqrt((1 + 4 + 4) / 6))
    assert float(out["future_proprio"]) == 0.0 and float(out["value"]) == 0.0
    pure = invariant_disagreement(d0, dp, SPEC.mask(["invariant"]))
    assert pure.tolist() == pytest.approx([float(v) for v in out.values()])
    only_pairs = invariant_disagreement(d0, dp, SPEC.mask(["invariant"]), is_pair=torch.tensor([True, False, False]))
    assert float(only_pairs[0]) == pytest.approx(math.sqrt(1 / 2))


# ---- blocks beyond frames -----------------------------------------------------------------------------------------

def test_the_guard_and_the_disagreement_on_packed_blocks():
    """On cosmos3_policy the ratio is the future frame's, as for the same frame in a frame sequence, and the
    disagreement is the action block's RMS."""
    from scvc_lightning.blocks import BlockLayout

    layout = BlockLayout.of(BlockSpec.cosmos3_policy(), (2, 2, 2), {"actions": (4, 3)})
    g = torch.Generator().manual_seed(0)
    d0, dp, t0, tp = (torch.randn(layout.shape(6), generator=g) for _ in range(4))
    metric = CovariantGuardRatio(sigmas=(0.5, 2.0), block_spec="cosmos3_policy", layout=layout)
    sigma = torch.tensor([0.5, 0.5, 2.0, 2.0, 2.0, 0.5])
    metric.update(d0, dp, t0, tp, sigma)
    got = metric.compute()
    future = slice(8, 16)
    for s in (0.5, 2.0):
        rows = sigma == s
        expected = ((d0 - dp)[rows, future].pow(2).sum() / (t0 - tp)[rows, future].pow(2).sum()).sqrt()
        assert float(got[f"sigma_{s:g}"]) == pytest.approx(float(expected), rel=1e-6)
    disagreement = InvariantDisagreement("cosmos3_policy", layout=layout)
    disagreement.update(d0, dp)
    rms = disagreement.compute()
    assert list(rms) == ["action"]
    assert float(rms["action"]) == pytest.approx(float((d0 - dp)[:, 16:].pow(2).mean().sqrt()), rel=1e-6)
    with pytest.raises(ValueError, match="needs the layout of its packed tensors"):
        CovariantGuardRatio(block_spec="cosmos3_policy")
