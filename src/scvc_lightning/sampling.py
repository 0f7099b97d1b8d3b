"""Deterministic few-step samplers in which conditioning frames stay clean.

Implements the EDM deterministic sampler (Karras et al. 2022, Algorithm 1: Euler steps with a Heun correction)
over the latent sequence. At every evaluation the conditioning frames of the input and of the x0 prediction are
replaced by their clean latents ("frame replace"), so only the generated frames move, and the denoiser sees them
at their own noise level ``sigma_conditioning`` (per-frame levels, :func:`scvc_lightning.edm.frame_sigma`).
"""

from __future__ import annotations

from typing import Callable

import torch

from scvc_lightning import edm
from scvc_lightning.denoisers.base import Conditioning

DEFAULT_SIGMA_CONDITIONING = 1e-4  # Cosmos-Predict2's sigma_conditioning


def replace_frames(x: torch.Tensor, clean: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """x with the frames selected by ``mask`` ((T,) or per row (B, T)) taken from ``clean``; both (B, T, C, H, W)."""
    if mask.dim() == 1:  # one mask for every row: a concatenation of frame runs, the values of the where below
        chosen = mask.tolist()
        runs, start = [], 0
        for f in range(1, len(chosen) + 1):
            if f == len(chosen) or chosen[f] != chosen[start]:
                runs.append((clean if chosen[start] else x)[:, start:f])
                start = f
        return torch.cat(runs, dim=1)  # a new tensor, as where's, even for a single run
    mask = mask.to(x.device)
    m = mask.reshape(*mask.shape, *([1] * (x.dim() - 2)))
    return torch.where(m, clean, x)


def denoise(denoiser, x_sigma: torch.Tensor, sigma: torch.Tensor, clean: torch.Tensor, cond: Conditioning,
            sigma_conditioning: float = DEFAULT_SIGMA_CONDITIONING) -> torch.Tensor:
    """One x0 prediction at per-sample level ``sigma`` (B,), with frame replace on the input and on the output."""
    mask = cond.conditioning_mask
    levels = edm.frame_sigma(sigma, mask, sigma_conditioning)  # (B, T)
    return replace_frames(denoiser(replace_frames(x_sigma, clean, mask), levels, cond), clean, mask)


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
    generator: torch.Generator | None = None,
    callback: Callable[[dict], None] | None = None,
    sigma_conditioning: float = DEFAULT_SIGMA_CONDITIONING,
    noise: torch.Tensor | None = None,
) -> torch.Tensor:
    """Sample the non-conditioning frames given the clean conditioning frames of ``clean`` (B, T, C, H, W).

    The only randomness is the initial noise, drawn from ``generator`` (or given as ``noise``, unit variance, the
    shape of ``clean``): same generator state, same output. ``callback`` receives ``{"i", "sigma", "x",
    "denoised"}`` after each step (k-diffusion's convention). Take ``sigma_min`` / ``sigma_max`` from the training
    schedule (:meth:`scvc_lightning.edm.NoiseSchedule.sampling_range`): the levels the denoiser was trained on.
    """
    sigmas = edm.karras_sigmas(num_steps, sigma_min, sigma_max, rho, device=clean.device)
    if noise is None:
        noise = torch.randn(clean.shape, generator=generator,
                            device=clean.device if generator is None else generator.device)
    elif noise.shape != clean.shape:
        raise ValueError(f"noise has shape {tuple(noise.shape)}, the latents {tuple(clean.shape)}")
    x = replace_frames(noise.to(clean.device, clean.dtype) * sigmas[0], clean, cond.conditioning_mask)
    batch = clean.shape[0]
    denoised = x
    for i in range(num_steps):
        s_cur, s_next = sigmas[i], sigmas[i + 1]
        denoised = denoise(denoiser, x, s_cur.expand(batch), clean, cond, sigma_conditioning)
        d_cur = (x - denoised) / s_cur
        x_next = x + (s_next - s_cur) * d_cur
        if heun and s_next > 0:
            denoised_next = denoise(denoiser, x_next, s_next.expand(batch), clean, cond, sigma_conditioning)
            d_next = (x_next - denoised_next) / s_next
            x_next = x + (s_next - s_cur) * 0.5 * (d_cur + d_next)
        x = replace_frames(x_next, clean, cond.conditioning_mask)
        if callback is not None:
            callback({"i": i, "sigma": s_cur, "x": x, "denoised": denoised})
    return x
