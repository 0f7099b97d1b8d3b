"""EDM preconditioning, noise-level sampling and loss weight (Karras et al., 2022, Table 1).

Pure functions of ``sigma`` (B,) that broadcast against latents (B, T, C, H, W).
"""

from __future__ import annotations

import torch


def _expand(sigma: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return sigma.reshape(sigma.shape[0], *([1] * (like.dim() - 1)))


def c_skip(sigma: torch.Tensor, sigma_data: float) -> torch.Tensor:
    return sigma_data**2 / (sigma**2 + sigma_data**2)


def c_out(sigma: torch.Tensor, sigma_data: float) -> torch.Tensor:
    return sigma * sigma_data / (sigma**2 + sigma_data**2).sqrt()


def c_in(sigma: torch.Tensor, sigma_data: float) -> torch.Tensor:
    return 1.0 / (sigma**2 + sigma_data**2).sqrt()


def c_noise(sigma: torch.Tensor) -> torch.Tensor:
    return sigma.log() / 4.0


def loss_weight(sigma: torch.Tensor, sigma_data: float) -> torch.Tensor:
    """w(sigma) = (sigma^2 + sigma_data^2) / (sigma sigma_data)^2, which makes the effective target unit-variance."""
    return (sigma**2 + sigma_data**2) / (sigma * sigma_data) ** 2


def sample_sigma(
    num: int, p_mean: float = -1.2, p_std: float = 1.2, generator: torch.Generator | None = None,
    device: torch.device | None = None,
) -> torch.Tensor:
    """Log-normal training noise levels: ln(sigma) ~ N(P_mean, P_std^2). Returns (num,)."""
    z = torch.randn(num, generator=generator, device=device)
    return (p_mean + p_std * z).exp()


def precondition(network, x_sigma: torch.Tensor, sigma: torch.Tensor, sigma_data: float, **kwargs) -> torch.Tensor:
    """D(x; sigma) = c_skip x + c_out F(c_in x, c_noise) for a raw network F(x_in, c_noise, **kwargs)."""
    s = _expand(sigma, x_sigma)
    raw = network(c_in(s, sigma_data) * x_sigma, c_noise(sigma), **kwargs)
    return c_skip(s, sigma_data) * x_sigma + c_out(s, sigma_data) * raw


def karras_sigmas(num_steps: int, sigma_min: float = 0.002, sigma_max: float = 80.0, rho: float = 7.0,
                  device: torch.device | None = None) -> torch.Tensor:
    """The EDM time discretisation (Eq. 5) with a trailing zero: (num_steps + 1,)."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    ramp = torch.linspace(0, 1, num_steps, device=device, dtype=torch.float64)
    inv = sigma_max ** (1 / rho) + ramp * (sigma_min ** (1 / rho) - sigma_max ** (1 / rho))
    sigmas = inv**rho
    return torch.cat([sigmas, sigmas.new_zeros(1)]).float()
