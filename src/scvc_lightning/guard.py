"""The covariant guard: how much of the true cross-view difference the predicted future scene keeps.

    R = ||Pi_C (D_0 - D_p)||_F / ||Pi_C (x_0 - x_p)||_F        (pooled over pairs: sqrt(sum num^2 / sum den^2))

R near 1: the covariant frame stays view-specific. Consistency on the covariant block drives R toward
1/(1 + 4 lambda) (Proposition 2). Pure functions: the training monitor and the held-out ``CovariantGuard``
metric both reduce these per-pair sums.
"""

from __future__ import annotations

import torch


def guard_sums(
    denoised_0: torch.Tensor, denoised_p: torch.Tensor, target_0: torch.Tensor, target_p: torch.Tensor,
    covariant_mask: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pair squared norms (B,): ||Pi_C(D0 - Dp)||^2 and ||Pi_C(x0 - xp)||^2 over the covariant frames."""
    mask = covariant_mask.to(denoised_0.device)
    num = (denoised_0[:, mask] - denoised_p[:, mask]).pow(2).flatten(1).sum(-1)
    den = (target_0[:, mask] - target_p[:, mask]).pow(2).flatten(1).sum(-1)
    return num, den


def pooled_ratio(num_sq: torch.Tensor, den_sq: torch.Tensor) -> torch.Tensor:
    """sqrt(sum num^2 / sum den^2); NaN when no pair has a true view difference."""
    total = den_sq.sum()
    if float(total) == 0.0:
        return torch.tensor(float("nan"), dtype=num_sq.dtype, device=num_sq.device)
    return (num_sq.sum() / total).sqrt()
