"""The guard's maths and its held-out metrics: the covariant guard ratio per sigma and the invariant disagreement.

The pure functions :func:`guard_sums` and :func:`pooled_ratio` reduce one batch (the training monitor
``train/covariant_guard`` and the verifiers use them); the torchmetrics classes accumulate them over held-out
batches and ranks.

``CovariantGuardRatio`` (method-notes, "The covariant guard"): on held-out pairs, at each sigma of a fixed grid,

    R(sigma) = sqrt( sum_pairs ||Pi_C(D0 - Dp)||^2 / sum_pairs ||Pi_C(x0 - xp)||^2 ),

and pooled over the whole grid the same ratio of sums. Near 1 the future scene stays view-specific; consistency
on the covariant block drives it toward 1/(1 + 4 lambda) (Proposition 2). Pairs whose true view difference
``||Pi_C(x0 - xp)||^2`` is below a floor are excluded (they carry no signal and make the ratio noisy); the caller
freezes the floor once, e.g. at the 5th percentile of the first evaluation (:func:`freeze_floor`), so that the
guard of later checkpoints is computed over the same pairs.

``InvariantDisagreement``: RMS over pairs and elements of (D0 - Dp) on each invariant frame: how far the two views
still disagree where they should agree.

States are sums with ``dist_reduce_fx="sum"``, so DDP evaluation gives the ratio of global sums. Each class has a
pure-function twin on one batch.

With blocks beyond frames (a :class:`~scvc_lightning.blocks.BlockLayout`, e.g. Cosmos3's video latents and action
tokens) the tensors are packed (B, N) and the masks run over elements: Pi_C is then the covariant video frames'
elements, and the invariant disagreement is reported per invariant entry, frame or block (``action``).
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
from torchmetrics import Metric

from scvc_lightning.blocks import BlockLayout, BlockSpec, FrameRole

DEFAULT_SIGMAS = (0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)


def guard_sums(
    denoised_0: torch.Tensor, denoised_p: torch.Tensor, target_0: torch.Tensor, target_p: torch.Tensor,
    covariant_mask: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pair squared norms (B,): ||Pi_C(D0 - Dp)||^2 and ||Pi_C(x0 - xp)||^2 over the covariant frames (mask
    (T,) on (B, T, C, H, W)) or the covariant elements (mask (N,) on packed (B, N))."""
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



def freeze_floor(den_sq: torch.Tensor, quantile: float = 0.05) -> float:
    """The floor on per-pair ||Pi_C(x0 - xp)||^2: its ``quantile`` over the pairs of a first evaluation."""
    if not 0.0 <= quantile < 1.0:
        raise ValueError(f"quantile must lie in [0, 1), got {quantile!r}")
    den_sq = torch.as_tensor(den_sq).flatten().double()
    if den_sq.numel() == 0:
        raise ValueError("freeze_floor needs the true view differences of at least one pair, got none")
    return float(torch.quantile(den_sq, quantile))


def sigma_bins(sigma: torch.Tensor | float, sigmas: Sequence[float], num_rows: int, rtol: float = 1e-4) -> torch.Tensor:
    """Index (B,) of each row's sigma in the grid; raises for a sigma that is not on the grid."""
    grid = torch.as_tensor(list(sigmas), dtype=torch.float64)
    sigma = torch.as_tensor(sigma, dtype=torch.float64).detach().cpu()
    sigma = sigma.expand(num_rows) if sigma.dim() == 0 else sigma.flatten()
    if sigma.shape[0] != num_rows:
        raise ValueError(f"sigma has {sigma.shape[0]} entries for {num_rows} rows; pass one per row or a scalar")
    rel = (sigma[:, None] - grid[None, :]).abs() / grid[None, :]
    best = rel.argmin(1)
    off = rel.gather(1, best[:, None]).squeeze(1) > rtol
    if bool(off.any()):
        bad = sorted({float(s) for s in sigma[off].tolist()})[:5]
        raise ValueError(f"sigma values {bad} are not on the guard grid {list(sigmas)}; evaluate the guard at the "
                         "grid's sigmas (fixed across checkpoints) or pass them as `sigmas`")
    return best


def guard_pair_sums(
    denoised_0: torch.Tensor, denoised_p: torch.Tensor, target_0: torch.Tensor, target_p: torch.Tensor,
    covariant_mask: torch.Tensor, *, floor: float | None = None, is_pair: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-pair (num^2, den^2, kept) (B,): kept rows are pairs whose den^2 is at least ``floor``."""
    num_sq, den_sq = guard_sums(denoised_0, denoised_p, target_0, target_p, covariant_mask)
    keep = torch.ones_like(den_sq, dtype=torch.bool)
    if is_pair is not None:
        keep &= is_pair.to(keep.device).bool()
    if floor is not None:
        keep &= den_sq >= floor
    return num_sq.double(), den_sq.double(), keep


def _ratios(num: torch.Tensor, den: torch.Tensor, sigmas: Sequence[float]) -> dict[str, torch.Tensor]:
    nan = torch.tensor(float("nan"), dtype=torch.float64, device=num.device)
    out = {"pooled": (num.sum() / den.sum()).sqrt() if float(den.sum()) > 0 else nan}
    for i, s in enumerate(sigmas):
        out[f"sigma_{s:g}"] = (num[i] / den[i]).sqrt() if float(den[i]) > 0 else nan
    return out


def covariant_guard_ratio(
    denoised_0: torch.Tensor, denoised_p: torch.Tensor, target_0: torch.Tensor, target_p: torch.Tensor,
    sigma: torch.Tensor | float, *, covariant_mask: torch.Tensor, sigmas: Sequence[float] = DEFAULT_SIGMAS,
    floor: float | None = None, is_pair: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Pure twin of :class:`CovariantGuardRatio` on one batch: {"pooled", "sigma_<s>" for each grid sigma}."""
    num_sq, den_sq, keep = guard_pair_sums(denoised_0, denoised_p, target_0, target_p, covariant_mask,
                                           floor=floor, is_pair=is_pair)
    bins = sigma_bins(sigma, sigmas, num_sq.shape[0]).to(num_sq.device)
    num = torch.zeros(len(sigmas), dtype=torch.float64, device=num_sq.device).index_add_(0, bins[keep], num_sq[keep])
    den = torch.zeros(len(sigmas), dtype=torch.float64, device=num_sq.device).index_add_(0, bins[keep], den_sq[keep])
    return _ratios(num, den, sigmas)


class CovariantGuardRatio(Metric):
    """Held-out covariant guard per sigma of a fixed grid and pooled (module docstring).

    Args:
        sigmas: the fixed sigma grid; every updated row's sigma must be on it (relative tolerance 1e-4).
        block_spec: which frames are covariant (preset name, dict or BlockSpec).
        floor: exclude pairs with ||Pi_C(x0 - xp)||^2 below it. None: no floor yet; the metric then also keeps
            every pair's den^2 so that :meth:`freeze_floor` can set it from this first evaluation.
        layout: for a spec with blocks, the layout of the packed (B, N) tensors it is updated with.
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(self, sigmas: Sequence[float] = DEFAULT_SIGMAS, block_spec: BlockSpec | str = "cosmos_scene_only",
                 floor: float | None = None, layout: BlockLayout | None = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        sigmas = tuple(float(s) for s in sigmas)
        if not sigmas or any(s <= 0 for s in sigmas) or len(set(sigmas)) != len(sigmas):
            raise ValueError(f"sigmas must be distinct positive values, got {sigmas}")
        if floor is not None and floor < 0:
            raise ValueError(f"floor is a squared norm and must be >= 0 (or None), got {floor!r}")
        self.sigmas = sigmas
        self.block_spec = BlockSpec.coerce(block_spec)
        if not self.block_spec.covariant:
            raise ValueError("the block spec has no covariant frame, so there is no covariant guard to compute")
        self.floor = floor
        self.register_buffer("covariant_mask", role_mask(self.block_spec, layout, FrameRole.COVARIANT),
                             persistent=False)
        num = len(sigmas)
        self.add_state("num_sq", torch.zeros(num, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("den_sq", torch.zeros(num, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("num_pairs", torch.zeros(num, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("num_excluded", torch.zeros(num, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("pair_den_sq", [], dist_reduce_fx="cat")

    def update(self, denoised_0: torch.Tensor, denoised_p: torch.Tensor, target_0: torch.Tensor,
               target_p: torch.Tensor, sigma: torch.Tensor | float, is_pair: torch.Tensor | None = None) -> None:
        """Add a batch of pairs (B, T, C, H, W), or packed (B, N), evaluated at ``sigma`` ((B,) or a scalar on the
        grid)."""
        num_sq, den_sq, pair = guard_pair_sums(denoised_0, denoised_p, target_0, target_p, self.covariant_mask,
                                               is_pair=is_pair)
        bins = sigma_bins(sigma, self.sigmas, num_sq.shape[0]).to(num_sq.device)
        keep = pair if self.floor is None else pair & (den_sq >= self.floor)
        self.num_sq.index_add_(0, bins[keep], num_sq[keep])
        self.den_sq.index_add_(0, bins[keep], den_sq[keep])
        self.num_pairs.index_add_(0, bins[keep], torch.ones_like(bins[keep]))
        dropped = pair & ~keep
        self.num_excluded.index_add_(0, bins[dropped], torch.ones_like(bins[dropped]))
        if self.floor is None:
            self.pair_den_sq.append(den_sq[pair])

    def compute(self) -> dict[str, torch.Tensor]:
        return _ratios(self.num_sq, self.den_sq, self.sigmas)

    def freeze_floor(self, quantile: float = 0.05) -> float:
        """Set ``floor`` to the ``quantile`` of the den^2 seen since the last reset (call after a first evaluation)."""
        with self.sync_context():  # under DDP every rank freezes the same floor, from every rank's pairs
            values = self.pair_den_sq
        if isinstance(values, list):
            if not values:
                raise RuntimeError("freeze_floor needs a first evaluation with floor=None (no pairs were seen)")
            values = torch.cat(values)
        self.floor = freeze_floor(values, quantile)
        return self.floor


def role_mask(block_spec: BlockSpec, layout: BlockLayout | None, role: FrameRole) -> torch.Tensor:
    """The (T,) frame mask of ``role``, or the (N,) element mask of a layout (required for a spec with blocks)."""
    if layout is None:
        if block_spec.blocks:
            raise ValueError(f"the block spec has blocks {[b.name for b in block_spec.blocks]}: the metric needs the "
                             "layout of its packed tensors (layout=BlockLayout...)")
        return block_spec.mask((role,))
    if layout.spec != block_spec:
        raise ValueError("the layout is of another block spec than the metric's")
    return layout.mask((role,))


def invariant_disagreement(
    denoised_0: torch.Tensor, denoised_p: torch.Tensor, invariant_mask: torch.Tensor,
    is_pair: torch.Tensor | None = None, layout: BlockLayout | None = None,
) -> torch.Tensor:
    """Pure twin of :class:`InvariantDisagreement`: RMS of (D0 - Dp) per invariant frame over pairs and elements, (F,);
    with a ``layout`` (packed (B, N) inputs) per invariant entry, frames and blocks, in packing order."""
    sum_sq, count = _disagreement_sums(denoised_0, denoised_p, invariant_mask, is_pair, layout)
    return (sum_sq / count).sqrt()


def _disagreement_sums(denoised_0, denoised_p, invariant_mask, is_pair, layout=None):
    if layout is not None:  # packed (B, N): one sum per invariant entry
        diff = denoised_0 - denoised_p
        if is_pair is not None:
            diff = diff[is_pair.to(diff.device).bool()]
        segments = [seg for seg in layout.segments if seg.role is FrameRole.INVARIANT]
        sum_sq = torch.stack([diff[:, seg.start:seg.stop].double().pow(2).sum() for seg in segments])
        count = torch.tensor([float(diff.shape[0] * seg.size) for seg in segments], dtype=torch.float64,
                             device=sum_sq.device)
        return sum_sq, count
    diff = (denoised_0 - denoised_p)[:, invariant_mask.to(denoised_0.device)]  # (B, F, C, H, W)
    if is_pair is not None:
        diff = diff[is_pair.to(diff.device).bool()]
    sum_sq = diff.double().pow(2).flatten(2).sum(-1).sum(0)  # (F,)
    count = torch.full_like(sum_sq, float(diff.shape[0] * diff[0, 0].numel() if diff.shape[0] else 0))
    return sum_sq, count


class InvariantDisagreement(Metric):
    """RMS cross-view disagreement of each invariant frame (and block, with a ``layout``) over held-out pairs:
    {name: RMS}."""

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(self, block_spec: BlockSpec | str = "cosmos_scene_only", layout: BlockLayout | None = None,
                 **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.block_spec = BlockSpec.coerce(block_spec)
        self.layout = layout
        self.frame_names = [e.name for e in self.block_spec.entries if e.role is FrameRole.INVARIANT]
        self.register_buffer("invariant_mask", role_mask(self.block_spec, layout, FrameRole.INVARIANT),
                             persistent=False)
        num = len(self.frame_names)
        self.add_state("sum_sq", torch.zeros(num, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("num_elements", torch.zeros(num, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, denoised_0: torch.Tensor, denoised_p: torch.Tensor, is_pair: torch.Tensor | None = None) -> None:
        sum_sq, count = _disagreement_sums(denoised_0, denoised_p, self.invariant_mask, is_pair, self.layout)
        self.sum_sq += sum_sq
        self.num_elements += count

    def compute(self) -> dict[str, torch.Tensor]:
        rms = (self.sum_sq / self.num_elements).sqrt()
        return {name: rms[i] for i, name in enumerate(self.frame_names)}
