import math

import torch

from scvc_lightning import edm


def test_preconditioning_matches_karras_table_1():
    sd = 0.5
    for s in (0.01, 0.3, 1.0, 7.0, 80.0):
        sigma = torch.tensor([s], dtype=torch.float64)
        assert math.isclose(edm.c_skip(sigma, sd).item(), sd**2 / (s**2 + sd**2), rel_tol=1e-12)
        assert math.isclose(edm.c_out(sigma, sd).item(), s * sd / math.sqrt(s**2 + sd**2), rel_tol=1e-12)
        assert math.isclose(edm.c_in(sigma, sd).item(), 1 / math.sqrt(s**2 + sd**2), rel_tol=1e-12)
        assert math.isclose(edm.c_noise(sigma).item(), math.log(s) / 4, rel_tol=1e-12)
        assert math.isclose(edm.loss_weight(sigma, sd).item(), (s**2 + sd**2) / (s * sd) ** 2, rel_tol=1e-12)


def test_weighted_error_of_preconditioned_output_is_unit_scale():
    # lambda(sigma) c_out(sigma)^2 = 1: the EDM weight makes the raw network's effective target unit-weighted.
    sigma = torch.logspace(-2, 2, 9, dtype=torch.float64)
    assert torch.allclose(edm.loss_weight(sigma, 0.5) * edm.c_out(sigma, 0.5) ** 2, torch.ones_like(sigma))


def test_log_normal_sigma_moments():
    sigma = edm.sample_sigma(200_000, p_mean=-1.2, p_std=1.2, generator=torch.Generator().manual_seed(0))
    log = sigma.log()
    assert abs(log.mean().item() + 1.2) < 0.01
    assert abs(log.std().item() - 1.2) < 0.01


def test_karras_schedule_endpoints_and_monotonicity():
    s = edm.karras_sigmas(6, sigma_min=0.002, sigma_max=80.0)
    assert s.shape == (7,)
    assert math.isclose(s[0].item(), 80.0, rel_tol=1e-5) and math.isclose(s[5].item(), 0.002, rel_tol=1e-4)
    assert s[6].item() == 0.0
    assert bool((s[:-1] > s[1:]).all())
