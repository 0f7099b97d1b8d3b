"""Proposition 3 (noise pairing), measured: what independent noise draws add to the consistency term.

At a fixed sigma, with D_v(n) the branch-v prediction from x_v + sigma n,

    E_{n,n'} ||D0(n) - Dp(n')||^2 - E_n ||D0(n) - Dp(n)||^2  =  2 tr Cov_n(D0(n), Dp(n)).

Both sides are estimated by Monte Carlo from seeded draws and compared with their standard errors:

- left: per draw i, ``gap_i = ||D0(n_i) - Dp(n'_i)||^2 - ||D0(n_i) - Dp(n_i)||^2`` with n'_i a FRESH draw
  (a second evaluation of the perturbed branch). Re-pairing the same draws across i != j instead would make
  the two sides algebraically equal and the check empty.
- right: 2 x the unbiased sample cross-covariance of D0 and Dp over the draws of n, traced over the elements.

Norms run over the selected frames (e.g. the invariant block, where the consistency term acts) and are averaged
over the pairs of the batch. The standard error of the difference uses the per-draw difference
``gap_i - c_i`` (c_i the draw's covariance contribution), so the shared dependence on n_i is accounted for.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Callable, Sequence

import torch

Denoiser = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (x_sigma (B, ...), sigma (B,)) -> x0_hat (B, ...)
# noise (B, ...) -> (D0(x0 + sigma noise), Dp(xp + sigma noise)), both (B, ...)
Branches = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


@dataclass(frozen=True)
class NoisePairingResult:
    """Both sides of Proposition 3 at one sigma, per pair (averaged over pairs), with Monte Carlo standard errors."""

    sigma: float
    num_draws: int
    shared: float  # E ||D0(n) - Dp(n)||^2
    independent: float  # E ||D0(n) - Dp(n')||^2
    gap: float  # independent - shared
    gap_se: float
    two_trace_cov: float  # 2 tr Cov_n(D0(n), Dp(n))
    two_trace_cov_se: float
    difference_se: float  # standard error of gap - two_trace_cov

    @property
    def z(self) -> float:
        """(gap - 2 tr Cov) in units of its standard error."""
        return (self.gap - self.two_trace_cov) / self.difference_se if self.difference_se > 0 else 0.0

    def agrees(self, num_se: float = 4.0) -> bool:
        return abs(self.gap - self.two_trace_cov) <= num_se * self.difference_se + 1e-12 * abs(self.gap)

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "z": self.z, "agrees": self.agrees()}


def _select(x: torch.Tensor, frame_mask: torch.Tensor | None) -> torch.Tensor:
    # (B, T, ...) -> (B, F) flattened over the selected frames
    if frame_mask is not None:
        x = x[:, frame_mask.to(x.device)]
    return x.flatten(1).double()


def noise_pairing_from_branches(
    branches: Branches,
    noise_shape: tuple[int, ...],
    sigma: float,
    *,
    num_draws: int = 64,
    seed: int = 0,
    frame_mask: torch.Tensor | None = None,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> NoisePairingResult:
    """Estimate both sides of Proposition 3 from a callable that runs both branches under one noise draw.

    ``branches(noise)`` returns (D0, Dp) for the given (B, ...) noise, shared by the two branches. Each draw i
    calls it twice: with n_i (shared) and with a fresh n'_i, whose perturbed output gives Dp(n'_i).
    """
    if num_draws < 3:
        raise ValueError(f"num_draws must be >= 3 for a covariance and its standard error, got {num_draws}")
    g = torch.Generator(device=device).manual_seed(seed)
    d0s, dps, gaps, shared, indep = [], [], [], [], []
    for _ in range(num_draws):
        n = torch.randn(noise_shape, generator=g, device=device, dtype=dtype)
        n_prime = torch.randn(noise_shape, generator=g, device=device, dtype=dtype)
        d0, dp = (_select(t, frame_mask) for t in branches(n))
        _, dp_prime = branches(n_prime)
        dp_prime = _select(dp_prime, frame_mask)
        s = (d0 - dp).pow(2).sum(1).mean()
        i = (d0 - dp_prime).pow(2).sum(1).mean()
        shared.append(s)
        indep.append(i)
        gaps.append(i - s)
        d0s.append(d0)
        dps.append(dp)
    m = num_draws
    gap = torch.stack(gaps)  # (M,)
    d0 = torch.stack(d0s)  # (M, B, F)
    dp = torch.stack(dps)
    # c_i: draw i's share of 2 x the unbiased sample cross-covariance, traced and averaged over pairs
    c = 2.0 * ((d0 - d0.mean(0)) * (dp - dp.mean(0))).sum(-1).mean(-1) * m / (m - 1)  # (M,)
    root_m = math.sqrt(m)
    return NoisePairingResult(
        sigma=float(sigma), num_draws=m,
        shared=float(torch.stack(shared).mean()), independent=float(torch.stack(indep).mean()),
        gap=float(gap.mean()), gap_se=float(gap.std() / root_m),
        two_trace_cov=float(c.mean()), two_trace_cov_se=float(c.std() / root_m),
        difference_se=float((gap - c).std() / root_m),
    )


@torch.no_grad()
def noise_pairing_check(
    denoiser_0: Denoiser,
    denoiser_p: Denoiser,
    target_0: torch.Tensor,
    target_p: torch.Tensor,
    sigma: float,
    *,
    num_draws: int = 64,
    seed: int = 0,
    frame_mask: torch.Tensor | None = None,
) -> NoisePairingResult:
    """Proposition 3 for two denoisers ``(x_sigma, sigma) -> x0_hat`` of the two views and clean targets (B, ...).

    Branch v sees ``target_v + sigma * n``; ``frame_mask`` (T,) bool selects the frames of dim 1 the norms run
    over (all elements when None).
    """
    if target_0.shape != target_p.shape:
        raise ValueError(f"targets differ in shape: {tuple(target_0.shape)} vs {tuple(target_p.shape)}")
    if not (isinstance(sigma, (int, float)) and sigma > 0):
        raise ValueError(f"sigma must be a number > 0, got {sigma!r}")
    sig = torch.full((target_0.shape[0],), float(sigma), dtype=target_0.dtype, device=target_0.device)

    def branches(noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return denoiser_0(target_0 + sigma * noise, sig), denoiser_p(target_p + sigma * noise, sig)

    return noise_pairing_from_branches(branches, tuple(target_0.shape), float(sigma), num_draws=num_draws, seed=seed,
                                       frame_mask=frame_mask, device=target_0.device, dtype=target_0.dtype)


def role_mask(frames: str, block_spec) -> torch.Tensor | None:
    """(T,) mask of ``frames`` in {"invariant", "covariant", "all"} (None: every frame)."""
    from scvc_lightning.blocks import FrameRole

    if frames == "all":
        return None
    if frames not in ("invariant", "covariant"):
        raise ValueError(f"frames must be 'invariant', 'covariant' or 'all', got {frames!r}")
    return block_spec.mask((FrameRole.INVARIANT if frames == "invariant" else FrameRole.COVARIANT,))


@torch.no_grad()
def noise_pairing_for_module(
    module: Any, batch: dict[str, Any], sigmas: Sequence[float], *, num_draws: int = 64, seed: int = 0,
    frames: str = "invariant",
) -> list[NoisePairingResult]:
    """Proposition 3 for a trained ``SCVCModule`` on the pair rows of one collated batch, one result per sigma.

    Uses ``module.denoise_pairs(batch, sigma (B,), noise (B, T, C, H, W))``, which runs both views under the
    given shared noise; rows that are not pairs are left out of the norms.
    """
    from scvc_lightning.data import schema

    is_pair = batch[schema.IS_PAIR].bool()
    if not bool(is_pair.any()):
        raise ValueError("the batch has no pair rows (is_pair all False); Proposition 3 needs two views")
    module.assembler(batch)  # fixes module.frame_shape from the batch's image size
    noise_shape = (is_pair.shape[0], module.block_spec.num_frames, *module.frame_shape)
    mask = role_mask(frames, module.block_spec)
    rows = is_pair.nonzero().flatten().to(module.device)
    results = []
    for sigma in sigmas:
        sig = torch.full((is_pair.shape[0],), float(sigma), device=module.device)

        def branches(noise: torch.Tensor, sig: torch.Tensor = sig) -> tuple[torch.Tensor, torch.Tensor]:
            out = module.denoise_pairs(batch, sig, noise)
            return out["denoised_0"][rows], out["denoised_p"][rows]

        results.append(noise_pairing_from_branches(branches, noise_shape, float(sigma), num_draws=num_draws,
                                                   seed=seed, frame_mask=mask, device=module.device))
    return results


class RandomDenoiser(torch.nn.Module):
    """A small random EDM-preconditioned MLP on flattened latents, for ``--synthetic`` runs and tests.

    ``D(x; sigma) = c_skip x + c_out F(c_in x, c_noise)`` with F a seeded two-layer tanh MLP: it depends on its
    noisy input non-linearly, which is what makes 2 tr Cov non-trivial.
    """

    def __init__(self, num_elements: int, width: int = 64, seed: int = 0, sigma_data: float = 0.5) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.sigma_data = sigma_data
        self.w1 = torch.nn.Parameter(torch.randn(num_elements + 1, width, generator=g) / math.sqrt(num_elements + 1))
        self.w2 = torch.nn.Parameter(torch.randn(width, num_elements, generator=g) / math.sqrt(width))

    def forward(self, x_sigma: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        from scvc_lightning import edm

        s = sigma.reshape(-1, *([1] * (x_sigma.dim() - 1))).to(x_sigma.dtype)
        h = torch.cat([(edm.c_in(s, self.sigma_data) * x_sigma).flatten(1), edm.c_noise(sigma)[:, None].to(x_sigma.dtype)], 1)
        raw = (torch.tanh(h @ self.w1.to(x_sigma.dtype)) @ self.w2.to(x_sigma.dtype)).reshape(x_sigma.shape)
        return edm.c_skip(s, self.sigma_data) * x_sigma + edm.c_out(s, self.sigma_data) * raw
