"""Tier 1 of the shrinkage verification: exact pointwise minimisers of the package objective (Proposition 2).

The objective is :func:`scvc_lightning.consistency.selective_consistency_loss` itself, with the consistency term
covering the covariant block (the wrong-coordinate ablation), so the check exercises the package's normalisation:
if the consistency sum were divided by a different element count than the supervised sum, the measured ratio
would follow 1 / (1 + 4 c lambda) for some c != 1 and miss the law by far more than the 1e-9 tolerance.

The objective is quadratic in the free predictions (the supervised frames of D0 and Dp; conditioning frames are
frame-replaced by their targets), so one Newton step with the exact Hessian (autograd, float64) lands on the
minimiser; a second step confirms it. Tier 2 (a trained own-view network) lives in
:mod:`scvc_lightning.verify.trained_shrinkage`.

The check runs under either parameterisation (:mod:`scvc_lightning.preconditioning`): the loss weight w(sigma) of
EDM or of Predict2's rectified flow multiplies a pair's supervised and consistency sums alike, so the minimiser
and the law are the same; a weight applied to one sum only would move the ratio off the law.

It also runs on a spec with blocks beyond frames (``block_spec="cosmos3_policy"``: the video frames and an action
block of another size, packed (B, N) by :class:`~scvc_lightning.blocks.BlockLayout`): a covariant frame of 8
elements and an invariant action block of 12, so any normalisation other than one count of supervised elements
for both sums (one per block, or the consistency elements' own) moves the ratio off 1 / (1 + 4 lambda).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import torch

from scvc_lightning.blocks import BlockLayout, BlockSpec, FrameRole
from scvc_lightning.consistency import SelectiveConsistency, selective_consistency_loss
from scvc_lightning.metrics import guard_sums, pooled_ratio
from scvc_lightning.preconditioning import Preconditioning, by_name
from scvc_lightning.verify.laws import ShrinkageCell, pointwise_shrinkage
from scvc_lightning.verify import single_thread

TIER1_LAMBDAS = (0.0, 0.1, 0.5, 2.0)
TIER1_RHOS = (0.0, -1.0)
TIER1_TOLERANCE = 1e-9
# "invariant_and_covariant": SelectiveConsistency(frames=...) as a user configures the ablation.
# "covariant": the consistency term on the covariant frame alone, where it covers 1 of 4 supervised frames, so a
# normalisation by the consistency element count would show up as an effective 4x lambda.
CONSISTENCY_SETTINGS = ("invariant_and_covariant", "covariant")
TIER1_FRAME_SHAPE = (2, 2, 2)
TIER1_BLOCK_SHAPE = (4, 3)  # a block of a spec with blocks: 12 elements against a frame's 8


@dataclass(frozen=True)
class Minimiser:
    """Exact minimiser of the objective over the supervised frames, (B, T, C, H, W) each."""

    denoised_0: torch.Tensor
    denoised_p: torch.Tensor
    grad_norm: float  # max |gradient| at the returned point: ~1e-15 for an exact minimiser


def tier1_layout(block_spec: BlockSpec, block_shapes: Mapping[str, Sequence[int]] | None = None,
                 frame_shape: Sequence[int] = TIER1_FRAME_SHAPE) -> BlockLayout | None:
    """The packed layout tier 1 uses for a spec with blocks (each block :data:`TIER1_BLOCK_SHAPE` unless
    ``block_shapes`` names it); None for a frame spec, whose targets stay (B, T, C, H, W)."""
    if not block_spec.blocks:
        return None
    shapes = {b.name: tuple((block_shapes or {}).get(b.name, b.shape or TIER1_BLOCK_SHAPE)) for b in block_spec.blocks}
    return BlockLayout.of(block_spec, frame_shape, shapes)


def consistency_mask_for(setting: str, block_spec: BlockSpec, layout: BlockLayout | None = None) -> torch.Tensor:
    """The consistency mask of a tier-1 setting (see :data:`CONSISTENCY_SETTINGS`): (T,), or (N,) over the
    elements of ``layout``."""
    if setting == "invariant_and_covariant":
        return SelectiveConsistency(block_spec, frames="invariant_and_covariant").masks(layout).consistency
    if setting == "covariant":
        return block_spec.mask((FrameRole.COVARIANT,)) if layout is None else layout.mask((FrameRole.COVARIANT,))
    raise ValueError(f"setting must be one of {CONSISTENCY_SETTINGS}, got {setting!r}")


def two_view_targets(
    num_pairs: int, rho: float, block_spec: BlockSpec, frame_shape: Sequence[int] = TIER1_FRAME_SHAPE, seed: int = 0,
    layout: BlockLayout | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Float64 targets (B, T, C, H, W) for the two views, or packed (B, N) with ``layout``, and per-pair sigma (B,).

    Invariant entries carry the same target in both views, covariant ones differ: independent draws for
    ``rho == 0``, ``up = -u0`` for ``rho == -1`` (the pointwise law does not depend on rho; both are built to
    show it). Conditioning entries differ across views, as the current scene image does.
    """
    if rho not in (0.0, -1.0):
        raise ValueError(f"tier 1 builds rho = 0 or rho = -1 covariant content, got rho={rho!r}")
    if layout is None and block_spec.blocks:
        raise ValueError("a spec with blocks needs its packed layout (tier1_layout(spec))")
    g = torch.Generator().manual_seed(seed)
    shape = (num_pairs, block_spec.num_frames, *frame_shape) if layout is None else layout.shape(num_pairs)
    target_0 = torch.randn(shape, generator=g, dtype=torch.float64)
    target_p = torch.randn(shape, generator=g, dtype=torch.float64)
    masks = block_spec if layout is None else layout
    inv = masks.mask((FrameRole.INVARIANT,))
    cov = masks.mask((FrameRole.COVARIANT,))
    target_p[:, inv] = target_0[:, inv]
    if rho == -1.0:
        target_p[:, cov] = -target_0[:, cov]
    sigma = (0.5 * torch.randn(num_pairs, generator=g, dtype=torch.float64)).exp()
    return target_0, target_p, sigma


def exact_minimiser(
    target_0: torch.Tensor,
    target_p: torch.Tensor,
    sigma: torch.Tensor,
    *,
    supervised_mask: torch.Tensor,
    consistency_mask: torch.Tensor,
    lambda_cv: float,
    sigma_data: float = 0.5,
    num_newton_steps: int = 2,
    preconditioning: Preconditioning | None = None,
) -> Minimiser:
    """Minimise ``selective_consistency_loss(...).loss.sum()`` over the supervised frames (or, packed (B, N) with
    element masks, the supervised elements) of D0 and Dp exactly.

    Newton's method with the exact Hessian: the objective is quadratic, so the first step is exact up to
    rounding and later steps only polish it. Use float64 inputs; sizes up to a few thousand free values.
    """
    if target_0.dtype != torch.float64:
        raise ValueError(f"exact minimisation needs float64 targets, got {target_0.dtype}")
    sup = supervised_mask
    free_shape = (2, target_0.shape[0], int(sup.sum()), *target_0.shape[2:])

    def objective(x_flat: torch.Tensor) -> torch.Tensor:
        x = x_flat.reshape(free_shape)
        d0, dp = target_0.clone(), target_p.clone()  # conditioning frames: frame-replaced by their targets
        d0[:, sup] = x[0]
        dp[:, sup] = x[1]
        terms = selective_consistency_loss(
            d0, target_0, dp, target_p, sigma, supervised_mask=sup, consistency_mask=consistency_mask,
            lambda_cv=lambda_cv, sigma_data=sigma_data, preconditioning=preconditioning,
        )
        return terms.loss.sum()

    def gradient(x_flat: torch.Tensor) -> torch.Tensor:
        x_flat = x_flat.detach().requires_grad_(True)
        (grad,) = torch.autograd.grad(objective(x_flat), x_flat)
        return grad

    x = torch.zeros(torch.Size(free_shape).numel(), dtype=torch.float64)
    hessian = torch.autograd.functional.hessian(objective, x, vectorize=True)
    for _ in range(num_newton_steps):
        x = x - torch.linalg.solve(hessian, gradient(x))
    grad_norm = float(gradient(x).abs().max())
    x = x.reshape(free_shape)
    d0, dp = target_0.clone(), target_p.clone()
    d0[:, sup] = x[0]
    dp[:, sup] = x[1]
    return Minimiser(d0, dp, grad_norm)


def run_tier1(
    lambdas: Sequence[float] = TIER1_LAMBDAS,
    rhos: Sequence[float] = TIER1_RHOS,
    settings: Sequence[str] = CONSISTENCY_SETTINGS,
    num_pairs: int = 8,
    seed: int = 0,
    block_spec: BlockSpec | str = "cosmos_scene_only",
    preconditioning: Preconditioning | str = "edm",
    block_shapes: Mapping[str, Sequence[int]] | None = None,
) -> list[ShrinkageCell]:
    """R(lambda)/R(0) of the exact minimisers on the covariant block against 1 / (1 + 4 lambda), with the loss
    weight of ``preconditioning`` (an instance or a name of :data:`~scvc_lightning.preconditioning.PARAMETERISATIONS`).
    A spec with blocks runs on packed targets (:func:`tier1_layout`, ``block_shapes`` per block name)."""
    spec = BlockSpec.coerce(block_spec)
    pre = by_name(preconditioning) if isinstance(preconditioning, str) else preconditioning
    lambdas = tuple(lambdas) if 0.0 in lambdas else (0.0, *lambdas)
    layout = tier1_layout(spec, block_shapes)
    with single_thread():
        return [cell for setting in settings for rho in rhos
                for cell in _tier1_cells(spec, setting, rho, lambdas, num_pairs, seed, pre, layout)]


def _tier1_cells(spec: BlockSpec, setting: str, rho: float, lambdas: Sequence[float], num_pairs: int,
                 seed: int, preconditioning: Preconditioning, layout: BlockLayout | None = None) -> list[ShrinkageCell]:
    masks = spec if layout is None else layout
    supervised = masks.mask((FrameRole.INVARIANT, FrameRole.COVARIANT))
    covariant = masks.mask((FrameRole.COVARIANT,))
    consistency = consistency_mask_for(setting, spec, layout)
    target_0, target_p, sigma = two_view_targets(num_pairs, rho, spec, seed=seed, layout=layout)
    ratios = {}
    for lam in lambdas:
        m = exact_minimiser(target_0, target_p, sigma, supervised_mask=supervised, consistency_mask=consistency,
                            lambda_cv=lam, sigma_data=preconditioning.sigma_data, preconditioning=preconditioning)
        ratios[lam] = float(pooled_ratio(*guard_sums(m.denoised_0, m.denoised_p, target_0, target_p, covariant)))
    return [ShrinkageCell(1, rho, lam, ratios[lam] / ratios[0.0], pointwise_shrinkage(lam), TIER1_TOLERANCE, setting)
            for lam in lambdas if lam != 0.0]
