"""Power before running (``scvc_lightning.report.power``): the components against a model with known ones, the
closed-form variance against the spread of simulated means, the simulated interval against the normal one, and the
choice against its stated rule. The pilot read from real records: ``tests/experiment/test_job_kinds.py``."""

from __future__ import annotations

import numpy as np
import pytest

from scvc_lightning.report.power import (Components, Costs, Design, PilotError, candidate_designs, choose_design,
                                         estimate_components, expected_variance, normal_half_width, simulate_design)

TRUE = {"mean": -3.0, "seed": 36.0, "cell": 64.0, "seed_cell": 16.0, "episode": 900.0, "rho": 0.5}


def crossed(rng, num_ckpt, num_seeds, num_cells, num_trials, truth=TRUE):
    """(M, S, C, K) draws of the crossed model; an episode's residual correlates ``rho`` between checkpoints."""
    shape = (1, num_seeds, num_cells, num_trials)
    shared = rng.normal(0, 1, shape)
    own = rng.normal(0, 1, (num_ckpt, num_seeds, num_cells, num_trials))
    episode = np.sqrt(truth["episode"]) * (np.sqrt(truth["rho"]) * shared + np.sqrt(1 - truth["rho"]) * own)
    return (truth["mean"] + rng.normal(0, np.sqrt(truth["seed"]), (1, num_seeds, 1, 1))
            + rng.normal(0, np.sqrt(truth["cell"]), (1, 1, num_cells, 1))
            + rng.normal(0, np.sqrt(truth["seed_cell"]), (1, num_seeds, num_cells, 1)) + episode)


def components(**kw) -> Components:
    values = {"mean": 0.0, "seed": 36.0, "cell": 64.0, "seed_cell": 16.0, "episode": 900.0,
              "checkpoint_correlation": 0.5, "pilot_shape": (2, 3, 4, 5), "residuals": tuple(np.linspace(-1.7, 1.7, 9))}
    values.update(kw)
    return Components(**values)


def test_the_components_of_a_known_crossed_model_are_recovered():
    d = crossed(np.random.default_rng(0), 2, 80, 80, 6)
    est = estimate_components(d)
    assert est.mean == pytest.approx(TRUE["mean"], abs=2.5)
    for name in ("seed", "cell", "seed_cell", "episode"):
        assert getattr(est, name) == pytest.approx(TRUE[name], rel=0.4), name
    assert est.checkpoint_correlation == pytest.approx(TRUE["rho"], abs=0.05)
    assert est.pilot_shape == (2, 80, 80, 6) and est.cell_estimable


def test_without_a_cell_spread_the_cell_terms_are_estimated_near_zero_and_one_cell_folds_them():
    truth = {**TRUE, "cell": 0.0, "seed_cell": 0.0}
    est = estimate_components(crossed(np.random.default_rng(1), 1, 60, 40, 5, truth))
    assert est.cell < 5.0 and est.seed_cell < 10.0 and est.checkpoint_correlation == 1.0
    one = estimate_components(crossed(np.random.default_rng(2), 1, 200, 1, 20, truth))
    assert not one.cell_estimable and one.cell == one.seed_cell == 0.0
    assert one.seed == pytest.approx(TRUE["seed"], rel=0.5)


def test_the_closed_form_variance_is_the_spread_of_simulated_means():
    rng = np.random.default_rng(3)
    design = Design(seeds=4, cells=3, trials=5, checkpoints=2)
    means = [crossed(rng, design.checkpoints, design.seeds, design.cells, design.trials).mean() for _ in range(4000)]
    truth = components(**{k: TRUE[k] for k in ("seed", "cell", "seed_cell", "episode")},
                       checkpoint_correlation=TRUE["rho"])
    assert np.var(means) == pytest.approx(expected_variance(truth, design), rel=0.08)
    # the terms, written out: 36/4 + 64/3 + 16/12 + 900 * (1 + 0.5) / 2 / 60
    assert expected_variance(truth, design) == pytest.approx(9 + 64 / 3 + 16 / 12 + 11.25)


def test_the_simulated_interval_covers_and_is_wider_than_the_normal_one_most_with_few_seeds():
    """The hierarchical bootstrap of a crossed design is conservative: near the normal width with 16 seeds, a third
    wider with 3 (its cells and trials resampled on top of the seeds, the seed level inflated)."""
    truth = components(residuals=tuple(np.random.default_rng(4).normal(0, 1, 500)))
    many, few = Design(seeds=16, cells=8, trials=10), Design(seeds=3, cells=8, trials=10)
    sim_many = simulate_design(truth, many, simulations=150, resamples=600, seed=0)
    sim_few = simulate_design(truth, few, simulations=150, resamples=600, seed=0)
    assert sim_many.mean_half_width == pytest.approx(normal_half_width(truth, many), rel=0.2)
    assert sim_few.mean_half_width > 1.15 * normal_half_width(truth, few)
    assert sim_many.mean_half_width / normal_half_width(truth, many) < sim_few.mean_half_width / normal_half_width(
        truth, few)
    for sim in (sim_many, sim_few):
        assert sim.coverage >= 0.9 and sim.low_half_width <= sim.mean_half_width <= sim.high_half_width


def test_the_choice_is_the_cheapest_design_under_the_target_within_the_budget():
    truth = components(residuals=tuple(np.random.default_rng(5).normal(0, 1, 500)))
    costs = Costs(fit_seconds=600.0, episode_seconds=2.0, buckets=12, arms=2, parallel=2)
    designs = candidate_designs([3, 6, 12], [4, 8], [5, 10], [1])
    out = choose_design(truth, costs, designs, target=9.0, budget_hours=10.0, simulations=60, resamples=400)
    within = [r for r in out["designs"] if "simulated" in r]
    meeting = [r for r in within if r["simulated"]["mean_half_width"] <= 9.0]
    assert out["target_reached"] and meeting
    assert out["chosen"]["wall_hours"] == min(r["wall_hours"] for r in meeting)
    assert all(r["wall_hours"] <= 10.0 for r in within)
    # a cost, written out: 2 arms x 3 seeds x (600 s + 1 checkpoint x (4 x 5 x 12 episodes) x 2 s) / 2 in parallel
    assert costs.wall_hours(Design(3, 4, 5)) == pytest.approx(2 * 3 * (600 + 240 * 2) / 2 / 3600)
    tight = choose_design(truth, costs, designs, target=1.0, budget_hours=1.0, simulations=30, resamples=300)
    assert not tight["target_reached"]
    narrowest = min((r for r in tight["designs"] if "simulated" in r), key=lambda r: r["simulated"]["mean_half_width"])
    assert tight["chosen"] == narrowest
    with pytest.raises(PilotError, match="no candidate design fits in 0.01 h"):
        choose_design(truth, costs, designs, target=8.0, budget_hours=0.01, simulations=5, resamples=100)


def test_a_pilot_that_cannot_separate_the_seed_spread_is_refused():
    with pytest.raises(PilotError, match="at least 2 seeds and 2 trials"):
        estimate_components(np.zeros((1, 1, 4, 5)))
    with pytest.raises(PilotError, match="at least 2 seeds and 2 trials"):
        estimate_components(np.zeros((1, 3, 4, 1)))
    with pytest.raises(PilotError, match=r"\(checkpoints, seeds, cells, trials\)"):
        estimate_components(np.zeros((3, 4, 5)))
    with pytest.raises(PilotError, match="at least 2 seeds"):
        Design(seeds=1, cells=2, trials=3)


def test_pooled_components_average_the_buckets_and_keep_the_endpoints_mean_and_shape():
    from scvc_lightning.report.power import pool_components

    endpoint = components(mean=-4.0, seed=0.0, cell=30.0)
    other = components(mean=9.0, seed=50.0, cell=10.0, episode=700.0, checkpoint_correlation=0.3,
                       pilot_shape=(2, 3, 2, 5), residuals=(0.5, -0.5))
    pooled = pool_components([endpoint, other], endpoint)
    assert (pooled.mean, pooled.pilot_shape) == (-4.0, endpoint.pilot_shape)
    assert (pooled.seed, pooled.cell, pooled.episode) == (25.0, 20.0, 800.0)
    assert pooled.checkpoint_correlation == pytest.approx(0.4)
    assert len(pooled.residuals) == len(endpoint.residuals) + 2
    with pytest.raises(PilotError, match="at least one bucket"):
        pool_components([], endpoint)
