import math

import torch

from scvc_lightning.blocks import BlockSpec
from scvc_lightning.denoisers import Conditioning
from scvc_lightning.sampling import sample

SPEC = BlockSpec.cosmos_scene_only()
SD = 0.5


def gaussian_denoiser(x_sigma, sigma, cond):
    """The exact x0 estimator for zero-mean Gaussian data of std SD: E[x0 | x_sigma] = x_sigma SD^2/(sigma^2+SD^2)."""
    s = sigma.reshape(*sigma.shape, 1, 1, 1)  # per-frame levels (B, T)
    return x_sigma * SD**2 / (s**2 + SD**2)


def cond():
    return Conditioning(SPEC.role_ids(), SPEC.mask(["conditioning"]))


def test_heun_sampler_converges_to_the_probability_flow_ode_at_second_order():
    # For Gaussian data the ODE dx/dsigma = (x - D)/sigma has x(0) = x(sigma_max) SD / sqrt(sigma_max^2 + SD^2).
    clean = torch.zeros(3, 7, 2, 2, 2, dtype=torch.float64)
    x_t = torch.randn(clean.shape, generator=torch.Generator().manual_seed(0)).double() * 80.0
    expected = x_t * SD / math.sqrt(80.0**2 + SD**2)
    free = ~SPEC.mask(["conditioning"])
    errors = []
    for steps in (32, 64, 128):
        out = sample(gaussian_denoiser, clean, cond(), num_steps=steps, sigma_max=80.0,
                     generator=torch.Generator().manual_seed(0))
        errors.append(((out - expected)[:, free].abs().max() / expected[:, free].abs().max()).item())
    assert errors[1] < 5e-3
    assert 3.0 < errors[0] / errors[1] < 5.0 and 3.0 < errors[1] / errors[2] < 5.0  # Heun: error ~ h^2


def test_conditioning_frames_stay_clean_and_sampling_is_deterministic():
    clean = torch.randn(2, 7, 3, 2, 2, generator=torch.Generator().manual_seed(1))
    steps = []
    a = sample(gaussian_denoiser, clean, cond(), num_steps=5, generator=torch.Generator().manual_seed(3),
               callback=steps.append)
    b = sample(gaussian_denoiser, clean, cond(), num_steps=5, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    assert len(steps) == 5
    for i in SPEC.conditioning:
        assert torch.equal(a[:, i], clean[:, i])
        for s in steps:
            assert torch.equal(s["x"][:, i], clean[:, i])
    c = sample(gaussian_denoiser, clean, cond(), num_steps=5, generator=torch.Generator().manual_seed(4))
    assert not torch.equal(a, c)
