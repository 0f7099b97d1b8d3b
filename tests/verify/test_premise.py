"""The premise measurement: Lemma 1's shift in closed form, and the measurement against known answers."""

from __future__ import annotations

from pathlib import Path

import pytest

from scvc_lightning.verify.premise import lemma_shift, measure, table

REPO = Path(__file__).resolve().parents[2]
CKPT = REPO / "checkpoints" / "lift_reference.ckpt"


def test_lemma_shift_is_the_pointwise_optimum_of_the_nominal_branch():
    """Minimise 1/2 (D0 - m0)^2 + 1/2 (Dp - mp)^2 + l (D0 - Dp)^2 numerically and compare with 2l/(1+4l)."""
    import numpy as np

    for lam in (0.1, 0.5, 2.0):
        m0, mp = 1.0, 0.0
        grid = np.linspace(-0.5, 1.5, 2001)
        d0, dp = np.meshgrid(grid, grid, indexing="ij")
        loss = 0.5 * (d0 - m0) ** 2 + 0.5 * (dp - mp) ** 2 + lam * (d0 - dp) ** 2
        i, j = np.unravel_index(loss.argmin(), loss.shape)
        assert m0 - grid[i] == pytest.approx(lemma_shift(lam) * (m0 - mp), abs=1e-3)
        assert grid[i] - grid[j] == pytest.approx((m0 - mp) / (1 + 4 * lam), abs=1e-3)
    assert lemma_shift(0.0) == 0.0 and lemma_shift(2.0) == pytest.approx(4 / 9)


def test_a_method_equal_to_its_control_moved_nothing_and_the_views_of_the_reference_differ_a_little():
    rows = measure(CKPT, REPO / "shards", methods={2.0: CKPT}, num_pairs=16, sigmas=[2.0, 60.0])
    assert [r.sigma for r in rows] == [2.0, 60.0] and all(r.num_pairs == 16 for r in rows)
    for r in rows:
        assert r.methods["2"]["shift_measured"] == pytest.approx(0.0, abs=1e-9)  # the same weights: no shift
        assert r.methods["2"]["gap_ratio_measured"] == pytest.approx(1.0)
        assert r.methods["2"]["shift_predicted"] == pytest.approx(4 / 9)
        assert 0 < r.gap < r.error_nominal  # one network, two views: the means differ, by less than the error
    assert "gap / error" in table(rows)
