"""EDM preconditioning, schedules and sigma layout, checked against identities and values worked out by hand."""

import math

import pytest
import torch

from scvc_lightning import edm

SD = 0.5


def test_preconditioning_identities_hold_at_every_sigma():
    sigma = torch.logspace(-3, 3, 25, dtype=torch.float64)
    c_skip, c_out, c_in = edm.c_skip(sigma, SD), edm.c_out(sigma, SD), edm.c_in(sigma, SD)
    # D = c_skip x + c_out F is unbiased for unit-variance F: c_skip + c_out^2 / sd^2 = 1 (Karras et al. App. B.6)
    torch.testing.assert_close(c_skip + c_out**2 / SD**2, torch.ones_like(sigma), rtol=0, atol=1e-12)
    # the weight makes the raw network's effective target unit-weighted: w(sigma) c_out^2 = 1
    torch.testing.assert_close(edm.loss_weight(sigma, SD) * c_out**2, torch.ones_like(sigma), rtol=0, atol=1e-12)
    # the network input has unit variance for data of std sd: c_in^2 (sigma^2 + sd^2) = 1
    torch.testing.assert_close(c_in**2 * (sigma**2 + SD**2), torch.ones_like(sigma), rtol=0, atol=1e-12)
    # limits: identity at sigma -> 0, pure prediction at sigma -> inf
    assert edm.c_skip(torch.tensor(1e-9), SD) == pytest.approx(1.0) and edm.c_out(torch.tensor(1e9), SD) == pytest.approx(SD)


def test_preconditioning_values_worked_by_hand():
    # sigma = sd: c_skip = 1/2, c_out = sd / sqrt(2), c_in = 1 / (sd sqrt(2)), w = 2 / sd^2
    s = torch.tensor([SD], dtype=torch.float64)
    assert edm.c_skip(s, SD).item() == pytest.approx(0.5, abs=1e-15)
    assert edm.c_out(s, SD).item() == pytest.approx(0.5 / math.sqrt(2), abs=1e-15)
    assert edm.c_in(s, SD).item() == pytest.approx(math.sqrt(2), abs=1e-15)
    assert edm.loss_weight(s, SD).item() == pytest.approx(8.0, abs=1e-12)
    # sigma = 1.5 = 3 sd: c_skip = 1/10, c_in = 1 / sqrt(2.5), c_noise = ln(1.5) / 4
    s = torch.tensor([1.5], dtype=torch.float64)
    assert edm.c_skip(s, SD).item() == pytest.approx(0.1, abs=1e-15)
    assert edm.c_in(s, SD).item() == pytest.approx(1 / math.sqrt(2.5), abs=1e-15)
    assert edm.c_noise(s).item() == pytest.approx(0.10136627702704110, abs=1e-15)
    # c_out = 3 sd^2 / (sd sqrt(10)) = 3 sd / sqrt(10); w = (10 sd^2) / (9 sd^4) = 10 / (9 sd^2)
    assert edm.c_out(s, SD).item() == pytest.approx(1.5 / math.sqrt(10), abs=1e-15)
    assert edm.loss_weight(s, SD).item() == pytest.approx(40 / 9, abs=1e-12)
    # c_noise = ln(sigma) / 4: 1 at sigma = e^4, 0 at sigma = 1
    assert edm.c_noise(torch.tensor([math.exp(4.0), 1.0], dtype=torch.float64)).tolist() == pytest.approx([1.0, 0.0])


def test_per_frame_sigma_keeps_clean_frames_at_their_own_level():
    sigma = torch.tensor([0.1, 80.0])
    mask = torch.tensor([True, True, False, False])
    levels = edm.frame_sigma(sigma, mask, 1e-4)
    torch.testing.assert_close(levels, torch.tensor([[1e-4, 1e-4, 0.1, 0.1], [1e-4, 1e-4, 80.0, 80.0]]))
    rows = torch.tensor([[True, False, False, False], [True, True, True, False]])  # per-row clean frames
    torch.testing.assert_close(edm.frame_sigma(sigma, rows, 1e-4),
                               torch.tensor([[1e-4, 0.1, 0.1, 0.1], [1e-4, 1e-4, 1e-4, 80.0]]))


def test_precondition_takes_per_frame_sigma_and_feeds_clean_frames_unscaled():
    seen = {}

    def raw(x_in, c_noise):
        seen["x_in"], seen["c_noise"] = x_in, c_noise
        return torch.zeros_like(x_in)

    x = torch.ones(2, 3, 1, 2, 2)
    levels = edm.frame_sigma(torch.tensor([0.1, 80.0]), torch.tensor([True, False, False]), 1e-4)
    out = edm.precondition(raw, x, levels, SD)
    # the clean frame enters as c_in(1e-4) x at both noise levels; the others at their own c_in
    assert torch.equal(seen["x_in"][0, 0], seen["x_in"][1, 0])
    assert seen["x_in"][1, 1, 0, 0, 0].item() == pytest.approx(1 / math.sqrt(80.0**2 + SD**2))
    assert seen["c_noise"].shape == (2, 3)
    assert out[1, 2, 0, 0, 0].item() == pytest.approx(SD**2 / (80.0**2 + SD**2))


def test_log_normal_schedule_moments_cdf_and_quantiles():
    schedule = edm.LogNormalSchedule(p_mean=-1.2, p_std=1.2)
    sigma = schedule.sample(200_000, num_frames=7, generator=torch.Generator().manual_seed(0))
    assert abs(sigma.log().mean().item() + 1.2) < 0.01 and abs(sigma.log().std().item() - 1.2) < 0.01
    # the median of a log-normal is exp(p_mean); the 84.13 % quantile exp(p_mean + p_std)
    assert schedule.quantile(0.5, num_frames=7) == pytest.approx(math.exp(-1.2), rel=1e-9)
    assert schedule.cdf(math.exp(0.0), num_frames=7) == pytest.approx(0.5 * (1 + math.erf(1 / math.sqrt(2))), rel=1e-9)
    low, high = schedule.sampling_range(7)  # the 5 % and 99.9 % quantiles by default
    assert (sigma < low).float().mean().item() == pytest.approx(0.05, abs=2e-3)
    assert (sigma > high).float().mean().item() == pytest.approx(0.001, abs=3e-4)
    assert low == pytest.approx(math.exp(-1.2 - 1.6448536 * 1.2), rel=1e-6)


def test_hybrid_schedule_is_cosmos_policys_mixture_scaled_by_sqrt_frames():
    schedule = edm.HybridSchedule()  # 70 % exp(N(ln 4, 1.2^2)), 30 % U(1, 85), times sqrt(T)
    sigma = schedule.sample(400_000, num_frames=9, generator=torch.Generator().manual_seed(1)) / 3.0  # sqrt(9)
    uniform = (sigma > 1) & (sigma < 85)
    # P(1 < s < 85) = 0.3 + 0.7 (Phi((ln 85 - ln 4) / 1.2) - Phi(-ln 4 / 1.2))
    phi = lambda z: 0.5 * (1 + math.erf(z / math.sqrt(2)))
    expected = 0.3 + 0.7 * (phi(math.log(85 / 4) / 1.2) - phi(-math.log(4) / 1.2))
    assert uniform.float().mean().item() == pytest.approx(expected, abs=3e-3)
    # the CDF of the scaled draw, at 3 x 4: 0.7 Phi(0) + 0.3 (4 - 1) / 84
    assert schedule.cdf(12.0, num_frames=9) == pytest.approx(0.35 + 0.3 * 3 / 84, rel=1e-9)
    assert schedule.quantile(schedule.cdf(30.0, num_frames=9), num_frames=9) == pytest.approx(30.0, rel=1e-6)
    unscaled = edm.HybridSchedule(frame_scaling=False)
    assert unscaled.quantile(0.4, num_frames=9) * 3 == pytest.approx(schedule.quantile(0.4, num_frames=9), rel=1e-6)


def test_hybrid_mixture_fractions_are_the_documented_constants():
    """Seeded draws, unscaled: the mass below 1 and above 85 can only come from the 70 % log-normal branch, and the
    uniform branch spreads its 30 % evenly over (1, 85)."""
    phi = lambda z: 0.5 * (1 + math.erf(z / math.sqrt(2)))  # noqa: E731
    schedule = edm.HybridSchedule(frame_scaling=False)
    sigma = schedule.sample(400_000, num_frames=9, generator=torch.Generator().manual_seed(2)).double()
    below, above = (sigma < 1).double().mean().item(), (sigma > 85).double().mean().item()
    assert below == pytest.approx(0.7 * phi(-math.log(4) / 1.2), abs=3e-3)  # 0.7 * 0.1233
    assert above == pytest.approx(0.7 * (1 - phi(math.log(85 / 4) / 1.2)), abs=3e-4)  # 0.7 * 0.0055
    # between 40 and 80 the log-normal branch holds 0.7 * (Phi((ln 20) / 1.2) - Phi((ln 10) / 1.2)); the rest is
    # the uniform branch's 0.3 * 40 / 84
    middle = ((sigma > 40) & (sigma < 80)).double().mean().item()
    expected = 0.7 * (phi(math.log(20) / 1.2) - phi(math.log(10) / 1.2)) + 0.3 * 40 / 84
    assert middle == pytest.approx(expected, abs=3e-3)
    one_branch = edm.HybridSchedule(uniform_fraction=1.0, frame_scaling=False)
    pure = one_branch.sample(100_000, num_frames=1, generator=torch.Generator().manual_seed(3))
    assert 1.0 <= pure.min().item() and pure.max().item() <= 85.0
    assert pure.mean().item() == pytest.approx(43.0, abs=0.3)  # the mean of U(1, 85)


@pytest.mark.parametrize("schedule", [edm.LogNormalSchedule(), edm.LogNormalSchedule(0.0, 1.0, frame_scaling=True),
                                      edm.HybridSchedule(), edm.HybridSchedule(frame_scaling=False)], ids=repr)
def test_quantile_and_cdf_are_inverses(schedule):
    for q in (0.001, 0.05, 0.3, 0.5, 0.9, 0.999):
        assert schedule.cdf(schedule.quantile(q, num_frames=4), num_frames=4) == pytest.approx(q, rel=1e-9)
    for sigma in (0.01, 0.5, 3.0, 50.0):
        assert schedule.quantile(schedule.cdf(sigma, num_frames=4), num_frames=4) == pytest.approx(sigma, rel=1e-6)
    assert schedule.cdf(0.0, num_frames=4) == 0.0
    grid = [schedule.cdf(s, num_frames=4) for s in (0.01, 0.1, 1.0, 10.0, 100.0)]
    assert grid == sorted(grid) and len(set(grid)) == len(grid)  # strictly increasing


@pytest.mark.parametrize("kwargs, match", [({"p_std": 0}, "p_std"), ({"uniform_fraction": 1.5}, "uniform_fraction"),
                                           ({"uniform_min": 5, "uniform_max": 2}, "uniform_min"),
                                           ({"sampler_quantiles": (0.5, 0.2)}, "sampler_quantiles")])
def test_schedules_refuse_bad_constants(kwargs, match):
    with pytest.raises(ValueError, match=match):
        edm.HybridSchedule(**kwargs)


def test_karras_schedule_endpoints_and_monotonicity():
    s = edm.karras_sigmas(6, sigma_min=0.002, sigma_max=80.0)
    assert s.shape == (7,)
    assert math.isclose(s[0].item(), 80.0, rel_tol=1e-5) and math.isclose(s[5].item(), 0.002, rel_tol=1e-4)
    assert s[6].item() == 0.0
    assert bool((s[:-1] > s[1:]).all())
    # rho = 1 is uniform in sigma
    assert edm.karras_sigmas(4, 1.0, 4.0, rho=1.0).tolist() == pytest.approx([4.0, 3.0, 2.0, 1.0, 0.0])
    # rho = 2 is uniform in sqrt(sigma): sqrt 3, 2, 1 -> 9, 4, 1
    assert edm.karras_sigmas(3, 1.0, 9.0, rho=2.0).tolist() == pytest.approx([9.0, 4.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="num_steps"):
        edm.karras_sigmas(0)


def test_expand_like_broadcasts_per_sample_and_per_frame_levels():
    x = torch.zeros(2, 3, 4, 5, 6)  # (B, T, C, H, W)
    per_sample, per_frame = torch.tensor([1.0, 2.0]), torch.arange(6.0).reshape(2, 3)
    assert edm.expand_like(per_sample, x).shape == (2, 1, 1, 1, 1)
    assert torch.equal((x + edm.expand_like(per_sample, x))[1], torch.full((3, 4, 5, 6), 2.0))
    assert edm.expand_like(per_frame, x).shape == (2, 3, 1, 1, 1)
    assert torch.equal((x + edm.expand_like(per_frame, x))[1, 2], torch.full((4, 5, 6), 5.0))
