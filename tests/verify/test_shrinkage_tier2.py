"""Tier 2 --quick: a trained own-view network shrinks the covariant view difference in the predicted direction."""

import json

import pytest

from scvc_lightning.commands.verify import main
from scvc_lightning.verify.laws import own_view_shrinkage, pointwise_shrinkage


def test_own_view_law_closed_form():
    assert own_view_shrinkage(2.0, -1.0) == pytest.approx(pointwise_shrinkage(2.0))  # antithetic = Proposition 2
    assert own_view_shrinkage(2.0, 0.0) == pytest.approx(1 / 5)
    assert own_view_shrinkage(0.5, 1.0) == 1.0  # identical views: nothing to shrink
    with pytest.raises(ValueError, match="rho"):
        own_view_shrinkage(1.0, 1.5)


@pytest.mark.slow
def test_quick_tier2_direction_and_order_of_magnitude(capsys):
    code = main(["shrinkage", "--tier", "2", "--quick", "--json"])
    cells = json.loads(capsys.readouterr().out)["cells"]
    assert code == 0
    assert {(c["rho"], c["lambda"]) for c in cells} == {(r, l) for r in (0.0, -1.0) for l in (0.1, 0.5, 2.0)}
    for rho in (0.0, -1.0):
        row = sorted((c for c in cells if c["rho"] == rho), key=lambda c: c["lambda"])
        measured = [c["measured"] for c in row]
        assert all(a > b for a, b in zip(measured, measured[1:])), f"not monotone in lambda at rho={rho}: {measured}"
        assert all(0 < m < 1 for m in measured)
        for c in row:  # order of magnitude: within a factor 1.5 of the own-view law
            assert c["predicted"] == pytest.approx(1 / (1 + 2 * c["lambda"] * (1 - rho)))
            assert c["predicted"] / 1.5 < c["measured"] < 1.5 * c["predicted"], c
    # the regimes differ as derived: antithetic views shrink further than independent ones at equal lambda
    by = {(c["rho"], c["lambda"]): c["measured"] for c in cells}
    assert by[(-1.0, 2.0)] < 0.75 * by[(0.0, 2.0)]
