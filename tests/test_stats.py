"""Wilson interval and paired task bootstrap against independent references, closed forms and coverage."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from scipy import integrate
from scipy.stats import binom, binomtest, norm

from scvc_lightning.stats import (
    bootstrap_mean_deltas,
    normal_quantile,
    paired_task_bootstrap,
    wilson_interval,
)

# ---------------------------------------------------------------------------------------------------- Wilson


@pytest.mark.parametrize("confidence", [0.9, 0.95, 0.99])
def test_wilson_matches_scipy_binomtest(confidence):
    for n in (1, 2, 7, 10, 50, 1200):
        for k in sorted({0, 1, n // 3, n // 2, n - 1, n}):
            ref = binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
            low, high = wilson_interval(k, n, confidence)
            assert low == pytest.approx(ref.low, abs=1e-12), (k, n)
            assert high == pytest.approx(ref.high, abs=1e-12), (k, n)


def test_wilson_solves_the_score_quadratic():
    # Independent closed form: the bounds are the roots p of (p_hat - p)^2 = z^2 p (1 - p) / n.
    z = norm.ppf(0.975)
    for k, n in [(3, 10), (17, 20), (966, 1200), (1, 4)]:
        p_hat = k / n
        roots = np.sort(np.roots([1 + z * z / n, -(2 * p_hat + z * z / n), p_hat * p_hat]).real)
        assert wilson_interval(k, n) == pytest.approx(tuple(roots), abs=1e-12)


def test_wilson_exact_at_zero_and_all_successes():
    for n in (1, 5, 10, 1200):
        low0, high0 = wilson_interval(0, n)
        lown, highn = wilson_interval(n, n)
        assert low0 == 0.0 and highn == 1.0  # exactly, not up to rounding
        assert high0 == pytest.approx(1.0 - lown, abs=1e-15)  # symmetry k <-> n - k
        assert 0.0 < high0 < 1.0 and 0.0 < lown < 1.0


def test_wilson_reproduces_the_paper_masking_audit():
    # Sec. VI-B: 1,200 rollouts per condition; unmasked 80.5% [78.2, 82.6], scene black 66.6% [63.9, 69.2],
    # scene noise 69.7% [67.0, 72.2], wrist black 0.2% [0.1, 0.7] (966, 799, 836 and 3 successes).
    for k, expected in [(966, (78.2, 82.6)), (799, (63.9, 69.2)), (836, (67.0, 72.2)), (3, (0.1, 0.7))]:
        low, high = wilson_interval(k, 1200)
        assert (round(100 * low, 1), round(100 * high, 1)) == expected


def test_wilson_vectorises_and_broadcasts():
    k = np.array([0, 3, 10])
    low, high = wilson_interval(k, 10)
    assert low.shape == high.shape == (3,)
    for i, ki in enumerate(k):
        assert (low[i], high[i]) == wilson_interval(int(ki), 10)
    low2, _ = wilson_interval([[1], [2]], [4, 8])  # (2, 1) with (2,) -> (2, 2)
    assert low2.shape == (2, 2)


@pytest.mark.parametrize(
    "successes, trials, confidence, match",
    [(11, 10, 0.95, "successes"), (-1, 10, 0.95, "successes"), (0, 0, 0.95, "trials"),
     (1.5, 10, 0.95, "whole numbers"), (1, 10, 1.0, "confidence"), (float("nan"), 10, 0.95, "finite")],
)
def test_wilson_rejects_bad_input(successes, trials, confidence, match):
    with pytest.raises(ValueError, match=match):
        wilson_interval(successes, trials, confidence)


def test_wilson_coverage_is_near_nominal():
    # Exact coverage sum_k Binom(k; n, p) 1[p in CI(k)], averaged over p in [0.1, 0.9]: Wilson's mean coverage is
    # close to nominal (Brown, Cai & DasGupta 2001), with oscillation of a couple of points at any one p.
    n = 40
    k = np.arange(n + 1)
    low, high = wilson_interval(k, n)
    coverage = np.array([binom.pmf(k, n, p)[(low <= p) & (p <= high)].sum() for p in np.linspace(0.1, 0.9, 161)])
    assert 0.945 < coverage.mean() < 0.955
    assert coverage.min() > 0.92
    # And by simulation at one rate: 20,000 experiments of 60 episodes at p = 0.3.
    rng = np.random.default_rng(7)
    draws = rng.binomial(60, 0.3, size=20_000)
    lo, hi = wilson_interval(draws, 60)
    assert 0.935 < np.mean((lo <= 0.3) & (0.3 <= hi)) < 0.965


def test_normal_quantile():
    assert normal_quantile(0.95) == pytest.approx(norm.ppf(0.975), abs=1e-12)
    assert normal_quantile(0.9) == pytest.approx(norm.ppf(0.95), abs=1e-12)


# -------------------------------------------------------------------------------------------------- bootstrap


def _loop_reference(control, method, num_resamples, seed, confidence):
    """Slow reference: one resample at a time, difference of the two arms' means, hand-rolled percentile."""
    rng = np.random.default_rng(seed)
    n = len(control)
    deltas = []
    for _ in range(num_resamples):
        idx = rng.integers(0, n, size=n)
        deltas.append(sum(method[i] for i in idx) / n - sum(control[i] for i in idx) / n)
    deltas.sort()

    def percentile(q):
        # numpy's default ("linear", type 7): position q (R - 1) between order statistics.
        position = q * (num_resamples - 1)
        lo = int(np.floor(position))
        hi = min(lo + 1, num_resamples - 1)
        return deltas[lo] + (position - lo) * (deltas[hi] - deltas[lo])

    alpha = 1 - confidence
    return percentile(alpha / 2), percentile(1 - alpha / 2)


@pytest.mark.parametrize("seed, confidence", [(0, 0.95), (3, 0.9)])
def test_bootstrap_matches_loop_reference(seed, confidence):
    rng = np.random.default_rng(11)
    control = (rng.integers(0, 11, size=9) * 10.0).tolist()
    method = (rng.integers(0, 11, size=9) * 10.0).tolist()
    result = paired_task_bootstrap(control, method, num_resamples=500, seed=seed, confidence=confidence)
    low, high = _loop_reference(control, method, 500, seed, confidence)
    assert result.low == pytest.approx(low, abs=1e-9)
    assert result.high == pytest.approx(high, abs=1e-9)
    assert result.delta == pytest.approx(np.mean(method) - np.mean(control), abs=1e-12)
    assert result.num_tasks == 9 and result.num_resamples == 500 and result.seed == seed


def test_bootstrap_is_independent_of_chunking():
    d = np.random.default_rng(2).normal(size=37)
    reference = bootstrap_mean_deltas(d, num_resamples=101, seed=5, chunk_rows=101)
    for chunk_rows in (1, 7, 50, None):
        np.testing.assert_array_equal(bootstrap_mean_deltas(d, num_resamples=101, seed=5, chunk_rows=chunk_rows),
                                      reference)


def test_bootstrap_spread_matches_closed_form():
    # Under resampling with replacement the mean has variance (1/N) * (1/N) sum (d_i - d_bar)^2 exactly.
    d = np.random.default_rng(4).normal(3.0, 10.0, size=80)
    deltas = bootstrap_mean_deltas(d, num_resamples=20_000, seed=1)
    expected_sd = np.sqrt(np.mean((d - d.mean()) ** 2) / d.size)
    assert deltas.std() == pytest.approx(expected_sd, rel=0.03)
    assert deltas.mean() == pytest.approx(d.mean(), abs=4 * expected_sd / np.sqrt(deltas.size))


def test_bootstrap_is_paired():
    # A constant per-task shift survives every paired resample unchanged, so the interval collapses onto it;
    # an unpaired bootstrap would give an interval as wide as the task-difficulty spread.
    control = np.random.default_rng(9).uniform(0, 100, size=50)
    result = paired_task_bootstrap(control, control + 7.5, num_resamples=2_000)
    assert result.delta == pytest.approx(7.5)
    assert result.low == pytest.approx(7.5) and result.high == pytest.approx(7.5)
    assert result.standard_error == pytest.approx(0.0, abs=1e-9)
    assert result.excludes_zero


def test_bootstrap_three_task_closed_form():
    # d = (+50, +50, 0): the resampled mean is 0 with probability 1/27 > 2.5% and 50 with probability 8/27 > 2.5%.
    result = paired_task_bootstrap([25.0, 50.0, 75.0], [75.0, 100.0, 75.0], num_resamples=10_000, seed=0)
    assert result.delta == pytest.approx(100 / 3)
    assert (result.low, result.high) == (pytest.approx(0.0), pytest.approx(50.0))
    assert not result.excludes_zero


def test_bootstrap_covers_the_true_difference_at_about_nominal_rate():
    # Super-population of tasks: logit difficulty a ~ N(1.5, 1.5^2); control succeeds with sigmoid(a), the method
    # with sigmoid(a + 0.4); 10 trials per task per arm. Estimand: E[sigmoid(a + 0.4) - sigmoid(a)] in points.
    mu, sd, effect, num_tasks, num_trials = 1.5, 1.5, 0.4, 60, 10

    def sigmoid(x):
        return 0.5 * (1.0 + np.tanh(x / 2.0))

    truth = 100 * integrate.quad(lambda a: (sigmoid(a + effect) - sigmoid(a)) * norm.pdf(a, mu, sd), -30, 30)[0]
    rng = np.random.default_rng(123)
    num_experiments, hits = 2_000, 0
    for experiment in range(num_experiments):
        a = rng.normal(mu, sd, size=num_tasks)
        control = 100.0 * rng.binomial(num_trials, sigmoid(a)) / num_trials
        method = 100.0 * rng.binomial(num_trials, sigmoid(a + effect)) / num_trials
        result = paired_task_bootstrap(control, method, num_resamples=1_000, seed=experiment)
        hits += result.low <= truth <= result.high
    # Percentile intervals run slightly narrow at N = 60 (variance factor (N - 1) / N); SE of the rate ~0.005.
    assert 0.925 <= hits / num_experiments <= 0.965


def test_bootstrap_full_benchmark_size_is_memory_safe():
    num_tasks = 1_599
    rng = np.random.default_rng(0)
    control = rng.integers(0, 11, size=num_tasks) * 10.0
    method = np.clip(control + rng.integers(-1, 3, size=num_tasks) * 10.0, 0, 100)
    tracemalloc.start()
    try:
        result = paired_task_bootstrap(control, method, num_resamples=10_000)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # Unchunked, the index array alone would be 10,000 x 1,599 x 8 B = 128 MB (and its gathered values as much).
    assert peak < 64e6, f"peak {peak / 1e6:.0f} MB"
    # and still the bootstrap: the spread of a resampled mean of N differences is their plug-in sd / sqrt(N)
    d = method - control
    assert result.standard_error == pytest.approx(d.std() / np.sqrt(num_tasks), rel=0.03)


def test_bootstrap_is_deterministic_for_a_seed():
    rng = np.random.default_rng(1)
    control, method = rng.uniform(0, 100, 30), rng.uniform(0, 100, 30)
    first = paired_task_bootstrap(control, method, num_resamples=300, seed=42)
    assert paired_task_bootstrap(control, method, num_resamples=300, seed=42) == first
    assert paired_task_bootstrap(control, method, num_resamples=300, seed=43) != first


@pytest.mark.parametrize(
    "control, method, kwargs, match",
    [([1.0, 2.0], [1.0], {}, "same length"), ([], [], {}, "empty"), ([1.0, np.nan], [1.0, 2.0], {}, "non-finite"),
     ([1.0], [2.0], {"num_resamples": 0}, "num_resamples"), ([1.0], [2.0], {"confidence": 95}, "confidence"),
     ([[1.0]], [[2.0]], {}, "1-D")],
)
def test_bootstrap_rejects_bad_input(control, method, kwargs, match):
    with pytest.raises(ValueError, match=match):
        paired_task_bootstrap(control, method, **kwargs)


# ---- the paired hierarchical bootstrap -----------------------------------------------------------------------------
from scvc_lightning.stats import hierarchical_bootstrap  # noqa: E402


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def _simulate(rng, num_seeds, num_cells, num_trials, seed_sd, trial_sd, cell_sd, effect):
    """Outcomes (S, C, K) of control and method: logit = cell + initial state (shared by every cell) + seed (one
    training run per arm and seed) + a seed x cell term + the method's effect, which varies by cell."""
    cell = rng.normal(0, cell_sd, num_cells)
    trial = rng.normal(0, trial_sd, num_trials)
    per_cell_effect = rng.normal(0, 0.2, num_cells)
    out = []
    for arm in (0, 1):
        run = rng.normal(0, seed_sd, num_seeds)
        seed_cell = rng.normal(0, 0.2, (num_seeds, num_cells))
        logit = (cell[None, :, None] + trial[None, None, :] + run[:, None, None] + seed_cell[:, :, None]
                 + arm * (effect + per_cell_effect[None, :, None]))
        out.append(_sigmoid(logit))
    return out


def _true_delta(seed_sd, trial_sd, cell_sd, effect):
    rng = np.random.default_rng(12345)
    return float(np.mean([np.subtract(*reversed(_simulate(rng, 40, 40, 40, seed_sd, trial_sd, cell_sd, effect))).mean()
                          for _ in range(100)]))


WIDTH_BAND = (0.8, 1.6)  # mean half-width / (z x the estimator's true standard deviation)


def _calibration(low, high, delta, truth, confidence=0.95):
    """(coverage of ``truth``, mean half-width over normal_quantile(confidence) x the spread of ``delta``): the
    intervals (low, high) and estimates ``delta`` of the experiments of one simulation, (E,) arrays each."""
    coverage = float(np.mean((low <= truth) & (truth <= high)))
    return coverage, float(np.mean(high - low) / 2 / (normal_quantile(confidence) * np.std(delta, ddof=1)))


def _calibrated(coverage, width):
    return coverage >= 0.90 and WIDTH_BAND[0] <= width <= WIDTH_BAND[1]


@pytest.mark.parametrize("regime", ["mixed", "seed_dominated"])
def test_hierarchical_interval_covers_the_truth_where_the_cell_bootstrap_does_not(regime):
    """Simulated experiments of the grid's shape (3 seeds, 8 cells, 5 trials with shared initial states) with a
    known effect and seed variance: the 95% hierarchical interval covers the true effect in >= 90% of 300
    experiments, and its half-width is that of a normal interval over the estimate's true spread (its standard
    deviation over the experiments) within WIDTH_BAND; today's cell-only bootstrap, blind to seeds and trials,
    covers it far less often.

    The band is wider above 1: the interval is conservative where the binary trial noise dominates ("mixed": 1.42
    here, coverage 0.99), since each level's resampling carries that noise again and the seed level's correction
    sqrt(S / (S - 1)) inflates it; with the seeds dominating it is 1.08."""
    sds = {"mixed": (0.6, 0.7, 1.0), "seed_dominated": (1.2, 0.2, 0.5)}[regime]
    truth = _true_delta(*sds, effect=-0.4)
    rng = np.random.default_rng(1)
    num, cell_hits = 300, 0
    low, high, delta = np.empty(num), np.empty(num), np.empty(num)
    for i in range(num):
        p_control, p_method = _simulate(rng, 3, 8, 5, *sds, effect=-0.4)
        y_control = (rng.random(p_control.shape) < p_control).astype(float)
        y_method = (rng.random(p_method.shape) < p_method).astype(float)
        h = hierarchical_bootstrap([y_method - y_control], shared_trials=True, num_resamples=2000, seed=i)
        low[i], high[i], delta[i] = h.low, h.high, h.delta
        c = paired_task_bootstrap(y_control.mean((0, 2)), y_method.mean((0, 2)), num_resamples=2000, seed=i)
        cell_hits += c.low <= truth <= c.high
    coverage, width = _calibration(low, high, delta, truth)
    assert _calibrated(coverage, width), (regime, coverage, width)
    assert cell_hits / num <= 0.75, (regime, cell_hits / num)
    # coverage alone passed an interval ten times too wide; the width bound refuses it, and one half as wide
    centre = (low + high) / 2
    for scale in (10.0, 0.5):
        scaled = _calibration(centre + scale * (low - centre), centre + scale * (high - centre), delta, truth)
        assert not _calibrated(*scaled), (regime, scale, scaled)


def test_hierarchical_levels_match_their_closed_forms():
    rng = np.random.default_rng(0)
    d = rng.normal(0, 1, (4, 30, 6))
    fixed = hierarchical_bootstrap([d], shared_trials=True, levels=(), num_resamples=200)
    assert fixed.low == pytest.approx(d.mean()) and fixed.high == pytest.approx(d.mean())
    # cells alone: the bootstrap variance of a mean of C cell means is their plug-in variance / C
    cells = hierarchical_bootstrap([d], shared_trials=True, levels=("cells",), num_resamples=40_000, seed=1)
    assert cells.standard_error == pytest.approx(np.sqrt(d.mean((0, 2)).var() / 30), rel=0.03)
    # seeds alone, corrected: the unbiased variance of S seed means / S
    seeds = hierarchical_bootstrap([d], shared_trials=True, levels=("seeds",), num_resamples=40_000, seed=2)
    assert seeds.standard_error == pytest.approx(np.sqrt(d.mean((1, 2)).var(ddof=1) / 4), rel=0.03)


def test_shared_initial_states_widen_the_interval_when_they_matter():
    """A difference carried by the initial states (the same in every cell) is one draw of K, not C x K draws."""
    rng = np.random.default_rng(3)
    d = np.broadcast_to(rng.normal(0, 1, 5)[None, None, :], (3, 12, 5)) + rng.normal(0, 0.05, (3, 12, 5))
    shared = hierarchical_bootstrap([d], shared_trials=True, levels=("trials",), num_resamples=20_000, seed=4)
    per_cell = hierarchical_bootstrap([d], shared_trials=False, levels=("trials",), num_resamples=20_000, seed=4)
    assert shared.standard_error > 2.5 * per_cell.standard_error


def test_a_contrast_resamples_the_seeds_of_both_buckets_together():
    """extrap minus in-dist cancels a shift common to every cell of a seed: the contrast is narrower than either."""
    rng = np.random.default_rng(5)
    seed_shift = rng.normal(0, 1.0, 3)[:, None, None]
    a = seed_shift + rng.normal(0, 0.1, (3, 8, 5))
    b = seed_shift + 0.5 + rng.normal(0, 0.1, (3, 8, 5))
    each = hierarchical_bootstrap([b], shared_trials=False, num_resamples=5000, seed=6)
    contrast = hierarchical_bootstrap([b, a], [1.0, -1.0], shared_trials=False, num_resamples=5000, seed=6)
    assert contrast.delta == pytest.approx(b.mean() - a.mean())
    assert contrast.standard_error < 0.25 * each.standard_error and contrast.low > 0.3
    with pytest.raises(ValueError, match="same seeds and trials"):
        hierarchical_bootstrap([a, a[:2]], shared_trials=True)


def test_trial_groups_share_initial_states_within_a_group_across_buckets():
    """LIBERO-Plus: camera tasks of one base task start from its initial states. With the base task as the
    label, the trials level matches its closed form sum_g (n_g / C)^2 var(t_g) / K; one label for every cell is
    shared_trials=True draw for draw; and a contrast of two buckets holding the same groups' effects cancels them."""
    rng = np.random.default_rng(7)
    effects = rng.normal(0, 1, (2, 8))  # two base tasks, 8 initial states each
    groups = ["pudding"] * 4 + ["ketchup"] * 2
    d = np.stack([effects[0]] * 4 + [effects[1]] * 2)[None].repeat(3, 0)  # (3 seeds, 6 cells, 8 trials)
    grouped = hierarchical_bootstrap([d], trial_groups=[groups], levels=("trials",), num_resamples=40_000, seed=8)
    closed = np.sqrt((4 / 6) ** 2 * effects[0].var() / 8 + (2 / 6) ** 2 * effects[1].var() / 8)
    assert grouped.standard_error == pytest.approx(closed, rel=0.03) and grouped.num_trial_groups == 2
    one = hierarchical_bootstrap([d], trial_groups=[["x"] * 6], num_resamples=500, seed=9)
    shared = hierarchical_bootstrap([d], shared_trials=True, num_resamples=500, seed=9)
    assert (one.low, one.high, one.standard_error) == (shared.low, shared.high, shared.standard_error)
    other = d[:, [0, 1, 4]]  # a second bucket with the base tasks in the same proportions (2:1)
    contrast = hierarchical_bootstrap([d, other], [1.0, -1.0], trial_groups=[groups, ["pudding"] * 2 + ["ketchup"]],
                                      levels=("trials",), num_resamples=5000, seed=10)
    apart = hierarchical_bootstrap([d, other], [1.0, -1.0], shared_trials=False, levels=("trials",),
                                   num_resamples=5000, seed=10)
    assert contrast.standard_error < 1e-9 and apart.standard_error > 0.1
    with pytest.raises(ValueError, match="one label per cell"):
        hierarchical_bootstrap([d], trial_groups=[groups[:5]])
    with pytest.raises(ValueError, match="not both"):
        hierarchical_bootstrap([d], shared_trials=True, trial_groups=[groups])
