"""The premise measurement: Lemma 1's shift in closed form, and the measurement against known answers."""

from __future__ import annotations

from pathlib import Path

import pytest

from scvc_lightning.verify.premise import lemma_shift, measure, perturbation_groups, table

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


def test_groups_by_camera_perturbation_partition_the_pairs_of_each_level():
    rows = measure(CKPT, REPO / "shards", methods={2.0: CKPT}, num_pairs=16, sigmas=[2.0], by="azimuth", bins=3)
    everyone = [r for r in rows if r.group == "all"]
    groups = [r for r in rows if r.group != "all"]
    assert len(everyone) == 1 and 1 <= len(groups) <= 3
    assert all(g.group.startswith("|azimuth| ") for g in groups)
    # the groups split the same pairs under the same noise: counts add up, means average back to the whole
    assert sum(g.num_pairs for g in groups) == everyone[0].num_pairs == 16
    for key in ("error_nominal", "error_perturbed", "gap"):
        pooled = sum(getattr(g, key) * g.num_pairs for g in groups) / 16
        assert pooled == pytest.approx(getattr(everyone[0], key), rel=1e-9)
    lows = [float(g.group.split()[1].split("-")[0]) for g in groups]
    assert lows == sorted(lows)  # ordered from the mildest perturbation up
    assert "pairs measured" in table(rows) and "|azimuth|" in table(rows)


def test_grouping_by_an_unknown_camera_parameter_names_the_choices():
    with pytest.raises(ValueError, match="not a camera parameter; choose one of azimuth"):
        measure(CKPT, REPO / "shards", num_pairs=4, sigmas=[2.0], by="roll")


def test_perturbation_groups_cut_at_quantiles_and_merge_ties():
    import torch

    even = perturbation_groups(torch.arange(12.0), "azimuth", 3)
    assert [(label, int(mask.sum())) for label, mask in even] == [
        ("|azimuth| 0-3", 4), ("|azimuth| 4-7", 4), ("|azimuth| 8-11", 4)]
    # half the pairs leave elevation at nominal: the cuts at 0 merge and each label spans what its pairs span
    tied = perturbation_groups(torch.tensor([0.0, 0, 0, 0, 0, 8, 8, 8, 3, 4]), "elevation", 4)
    assert [(label, int(mask.sum())) for label, mask in tied] == [
        ("|elevation| 0", 5), ("|elevation| 3-4", 2), ("|elevation| 8", 3)]
    assert sum(int(mask.sum()) for _, mask in tied) == 10
    # most pairs at nominal (every quantile cut at 0): the nominal ones and the perturbed ones still part
    mostly = perturbation_groups(torch.tensor([0.0] * 9 + [30.0, 40.0]), "scale", 4)
    assert [(label, int(mask.sum())) for label, mask in mostly] == [("|scale| 0", 9), ("|scale| 30-40", 2)]
    with pytest.raises(ValueError, match="--bins must be >= 1"):
        perturbation_groups(torch.arange(3.0), "azimuth", 0)


def test_the_command_reports_the_groups(capsys):
    from scvc_lightning.cli import main

    assert main(["verify", "premise", "--control", str(CKPT), "--shards", str(REPO / "shards"), "--num-pairs", "8",
                 "--sigmas", "2", "--by", "elevation", "--bins", "2"]) == 0
    out = capsys.readouterr().out
    assert "pairs measured" in out and "| all |" in out and "|elevation|" in out
