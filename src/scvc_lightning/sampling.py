"""Deterministic few-step samplers in which conditioning frames stay clean.

Implements the EDM deterministic sampler (Karras et al. 2022, Algorithm 1: Euler steps with a Heun correction)
over the latent sequence. At every evaluation the conditioning frames of the input and of the x0 prediction are
replaced by their clean latents ("frame replace"), so only the generated frames move.
"""

from __future__ import annotations

from typing import Callable, Sequence

import torch

from scvc_lightning import edm
from scvc_lightning.denoisers.base import Conditioning


def replace_frames(x: torch.Tensor, clean: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """x with the frames selected by ``mask`` (T,) taken from ``clean``; both (B, T, C, H, W)."""
    m = mask.to(x.device).reshape(1, -1, *([1] * (x.dim() - 2)))
    return torch.where(m, clean, x)


def initial_noise(like: torch.Tensor, generator: torch.Generator | Sequence[torch.Generator] | None) -> torch.Tensor:
    """Unit Gaussian noise shaped like ``like`` (B, T, C, H, W), on ``like``'s device.

    ``generator`` is one generator for the whole batch, or one per row: row ``i`` is then what ``generator[i]``
    alone draws for a batch of one, so episodes sampled together get the noise they get when sampled one by one.
    """
    if generator is None or isinstance(generator, torch.Generator):
        device = like.device if generator is None else generator.device
        return torch.randn(like.shape, generator=generator, device=device).to(like.device)
    if len(generator) != like.shape[0]:
        raise ValueError(f"{len(generator)} generators for a batch of {like.shape[0]} rows; give one per row")
    return torch.cat([torch.randn((1, *like.shape[1:]), generator=g, device=g.device).to(like.device)
                      for g in generator])


def denoise(denoiser, x_sigma: torch.Tensor, sigma: torch.Tensor, clean: torch.Tensor, cond: Conditioning) -> torch.Tensor:
    """One x0 prediction with frame replace on the input and on the output."""
    mask = cond.conditioning_mask
    return replace_frames(denoiser(replace_frames(x_sigma, clean, mask), sigma, cond), clean, mask)


@torch.no_grad()
def sample(
    denoiser,
    clean: torch.Tensor,
    cond: Conditioning,
    num_steps: int = 8,
    sigma_min: float = 0.002,
    sigma_max: float = 80.0,
    rho: float = 7.0,
    heun: bool = True,
    generator: torch.Generator | Sequence[torch.Generator] | None = None,
    callback: Callable[[dict], None] | None = None,
) -> torch.Tensor:
    """Sample the non-conditioning frames given the clean conditioning frames of ``clean`` (B, T, C, H, W).

    The only randomness is the initial noise, drawn from ``generator`` (one, or one per row; see
    :func:`initial_noise`): same generator state, same output.
    ``callback`` receives ``{"i", "sigma", "x", "denoised"}`` after each step (k-diffusion's convention).
    """
    sigmas = edm.karras_sigmas(num_steps, sigma_min, sigma_max, rho, device=clean.device)
    noise = initial_noise(clean, generator)
    x = replace_frames(noise.to(clean.device, clean.dtype) * sigmas[0], clean, cond.conditioning_mask)
    batch = clean.shape[0]
    denoised = x
    for i in range(num_steps):
        s_cur, s_next = sigmas[i], sigmas[i + 1]
        denoised = denoise(denoiser, x, s_cur.expand(batch), clean, cond)
        d_cur = (x - denoised) / s_cur
        x_next = x + (s_next - s_cur) * d_cur
        if heun and s_next > 0:
            denoised_next = denoise(denoiser, x_next, s_next.expand(batch), clean, cond)
            d_next = (x_next - denoised_next) / s_next
            x_next = x + (s_next - s_cur) * 0.5 * (d_cur + d_next)
        x = replace_frames(x_next, clean, cond.conditioning_mask)
        if callback is not None:
            callback({"i": i, "sigma": s_cur, "x": x, "denoised": denoised})
    return x
