"""The selective cross-view consistency objective, Eq. (1) of the paper, as a pure function and an ``nn.Module``.

Per pair, with one noise draw (sigma, n) shared by both branches,

    L = 1/2 sum_v w(sigma) ||D_v - x^v||^2  +  lambda(t) w(sigma) ||Pi_I (D_0 - D_p)||^2 .

Normalisation (method-notes, "The objective"): both sums are divided by the SAME element count, the number of
supervised (non-conditioning) elements of one branch, so that per element the objective is exactly
``1/2 |D0 - u0|^2 + 1/2 |Dp - up|^2 + lambda |D0 - Dp|^2`` and Lemma 1 / Proposition 2 hold for the lambda the
user sets. Averaging the consistency sum over the invariant elements alone would multiply lambda by
(supervised elements / invariant elements).

Rollout-mode rows (``is_pair`` False) pass single-view: supervised once with the weight of a pair's view average,
masked out of the consistency term. ``unsupervised`` (B, T) removes further frames of single rows from the
supervised sum (a rollout row's action chunk, which enters as conditioning); the element count that normalises
every row stays that of a full row, so a supervised element weighs the same in every row.

Blocks beyond frames (:class:`~scvc_lightning.blocks.BlockLayout`): a spec with named blocks of their own shapes
(Cosmos3's action tokens (K, A) beside its video latents) hands the objective packed tensors (B, N) and per-element
masks (N,). The function is the same: its dim 1 then runs over elements, each "frame" of one element, so both sums
are still divided by the one count of supervised elements, whatever the sizes of the blocks they come from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Sequence

import torch
from torch import nn

from scvc_lightning import edm
from scvc_lightning.blocks import BlockLayout, BlockSpec, FrameRole
from scvc_lightning.errors import SCVCError
from scvc_lightning.preconditioning import EDMPreconditioning, Preconditioning

FRAMES_OPTIONS = ("invariant", "invariant_and_covariant")
NOISE_OPTIONS = ("shared", "independent")
PAIRING_OPTIONS = ("matched", "derangement")


class InvariantTargetMismatch(SCVCError, RuntimeError):
    """The two branches of a pair carry different targets on an invariant frame: the pair is not same-state."""


@dataclass
class ConsistencyTerms:
    """Per-sample terms; the caller decides how to reduce. Shapes (B,)."""

    supervised: torch.Tensor
    consistency: torch.Tensor
    lambda_cv: float

    @property
    def loss(self) -> torch.Tensor:
        return self.supervised + self.consistency


@dataclass(frozen=True)
class RoleMasks:
    """The objective's masks over dim 1 of its tensors: (T,) over frames, or (N,) over the elements of a packed
    :class:`~scvc_lightning.blocks.BlockLayout`."""

    supervised: torch.Tensor
    consistency: torch.Tensor
    invariant: torch.Tensor
    covariant: torch.Tensor
    conditioning: torch.Tensor


@dataclass
class NoiseDraw:
    """Noise levels (B,) and realisations (B, T, C, H, W), or packed (B, N), for the nominal (0) and perturbed (p)
    branches."""

    sigma_0: torch.Tensor
    noise_0: torch.Tensor
    sigma_p: torch.Tensor
    noise_p: torch.Tensor


def lambda_at(step: int, total_steps: int | None, lambda_cv: float, ramp_fraction: float) -> float:
    """Linear ramp of lambda from 0 to ``lambda_cv`` over the first ``ramp_fraction`` of ``total_steps``.

    At optimizer step ``step`` (0-based) the value is ``lambda_cv * min(1, step / ramp_steps)`` with
    ``ramp_steps = ramp_fraction * total_steps``; no ramp when either is zero or ``total_steps`` is unknown.
    """
    if lambda_cv == 0.0:
        return 0.0
    if ramp_fraction <= 0 or not total_steps or not math.isfinite(total_steps):
        return float(lambda_cv)
    ramp_steps = ramp_fraction * float(total_steps)
    return float(lambda_cv) * min(1.0, max(0.0, step / ramp_steps))


def _frame_mask(mask: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    # (T,) -> (1, T, 1, 1, 1) for broadcasting against (B, T, C, H, W)
    return mask.to(like.device).reshape(1, -1, *([1] * (like.dim() - 2))).to(like.dtype)


def _frame_selection(mask: torch.Tensor) -> slice | torch.Tensor:
    """The frames ``mask`` (T,) selects: a slice when they are contiguous, else their indices."""
    index = mask.nonzero().flatten().tolist()
    if index == list(range(index[0], index[-1] + 1)):
        return slice(index[0], index[-1] + 1)
    return mask.nonzero().flatten()


def _select(x: torch.Tensor, frames: slice | torch.Tensor) -> torch.Tensor:
    return x[:, frames] if isinstance(frames, slice) else x.index_select(1, frames.to(x.device))


def selective_consistency_loss(
    denoised_0: torch.Tensor,
    target_0: torch.Tensor,
    denoised_p: torch.Tensor,
    target_p: torch.Tensor,
    sigma_0: torch.Tensor,
    *,
    supervised_mask: torch.Tensor,
    consistency_mask: torch.Tensor,
    lambda_cv: float,
    sigma_data: float,
    sigma_p: torch.Tensor | None = None,
    is_pair: torch.Tensor | None = None,
    unsupervised: torch.Tensor | None = None,
    preconditioning: Preconditioning | None = None,
) -> ConsistencyTerms:
    """Eq. (1) per sample.

    Args:
        denoised_0, target_0: nominal-branch x0 prediction and target, (B, T, C, H, W); or packed (B, N) with
            the masks over elements (:class:`~scvc_lightning.blocks.BlockLayout`).
        denoised_p, target_p: perturbed-branch prediction and target, row-aligned with branch 0; rows where
            ``is_pair`` is False are ignored.
        sigma_0: (B,) noise level of branch 0; ``sigma_p`` the perturbed branch's (defaults to ``sigma_0``:
            shared noise). The consistency term uses w(sigma_0).
        supervised_mask: (T,) bool, frames with a supervised term (all but conditioning).
        consistency_mask: (T,) bool, frames under the consistency term (the invariant block by default).
        lambda_cv: the consistency weight at this step.
        is_pair: (B,) bool, False for single-view (rollout) rows. Default: all pairs.
        unsupervised: (B, T) bool, frames of single-view rows left out of the supervised term (e.g. a rollout
            row's action frame, fed as a clean input). Pair rows must have none.
        preconditioning: the parameterisation whose loss weight w(sigma) multiplies both sums (default: EDM at
            ``sigma_data``); either way one pair's supervised and consistency sums share one weight.
    """
    if denoised_0.shape != target_0.shape or denoised_p.shape != target_p.shape or denoised_0.shape != target_p.shape:
        raise ValueError(
            f"shapes differ: D0 {tuple(denoised_0.shape)}, x0 {tuple(target_0.shape)}, "
            f"Dp {tuple(denoised_p.shape)}, xp {tuple(target_p.shape)}"
        )
    if denoised_0.dim() < 2:
        raise ValueError(f"latents are (B, T, ...) with T frames (or packed (B, N)), got shape "
                         f"{tuple(denoised_0.shape)}")
    num_frames = denoised_0.shape[1]
    for name, mask in (("supervised_mask", supervised_mask), ("consistency_mask", consistency_mask)):
        if mask.shape != (num_frames,) or mask.dtype != torch.bool:
            raise ValueError(f"{name} must be a bool tensor of shape ({num_frames},), got {mask.dtype} {tuple(mask.shape)}")
    if bool((consistency_mask & ~supervised_mask).any()):
        raise ValueError("consistency_mask selects a frame without a supervised term (a conditioning frame)")
    batch = denoised_0.shape[0]
    if is_pair is None:
        is_pair = torch.ones(batch, dtype=torch.bool, device=denoised_0.device)
    sigma_p = sigma_0 if sigma_p is None else sigma_p

    elements_per_frame = math.prod(denoised_0.shape[2:])
    num_supervised = int(supervised_mask.sum()) * elements_per_frame
    if num_supervised == 0:
        raise ValueError("no supervised frame: every frame is conditioning")
    keep = None
    if unsupervised is not None:
        if unsupervised.shape != (batch, num_frames) or unsupervised.dtype != torch.bool:
            raise ValueError(f"unsupervised must be a bool tensor of shape ({batch}, {num_frames}), got "
                             f"{unsupervised.dtype} {tuple(unsupervised.shape)}")
        if bool((unsupervised.any(1) & is_pair.to(unsupervised.device)).any()):
            raise ValueError("unsupervised removes frames of a pair row; it applies to single-view rows only")
        keep = (~unsupervised).to(denoised_0.dtype).reshape(batch, num_frames, *([1] * (denoised_0.dim() - 2)))

    # Every sum runs over the supervised frames only (a view when they are contiguous, as in every Cosmos layout):
    # the conditioning frames add exact zeros, so leaving them out changes a sum by float rounding only, and the
    # perturbed branch's terms are computed on the pair rows only (elsewhere they are multiplied by zero).
    frames = _frame_selection(supervised_mask)
    reduce_dims = tuple(range(1, denoised_0.dim()))
    weight = preconditioning.loss_weight if preconditioning is not None else (
        lambda sigma: edm.loss_weight(sigma, sigma_data))
    w_0 = weight(sigma_0)
    squared_0 = (_select(denoised_0, frames) - _select(target_0, frames)) ** 2
    if keep is not None:
        squared_0 = squared_0 * _select(keep, frames)
    err_0 = w_0 * squared_0.sum(reduce_dims) / num_supervised
    pair = is_pair.to(err_0.dtype)
    rows = is_pair.to(denoised_0.device).nonzero().flatten()
    err_p = torch.zeros_like(err_0)
    disagreement = torch.zeros_like(err_0)
    if rows.numel():
        w_p = weight(sigma_p)[rows]
        d_0, d_p = _select(denoised_0[rows], frames), _select(denoised_p[rows], frames)
        err_p = err_p.index_put((rows,), w_p * ((d_p - _select(target_p[rows], frames)) ** 2).sum(reduce_dims)
                                / num_supervised)
        cons = _frame_mask(consistency_mask[supervised_mask], d_0)  # (1, S, 1, 1, 1) over the supervised frames
        disagreement = disagreement.index_put((rows,), ((d_0 - d_p) ** 2 * cons).sum(reduce_dims) / num_supervised)
    supervised = pair * 0.5 * (err_0 + err_p) + (1 - pair) * err_0
    consistency = pair * float(lambda_cv) * w_0 * disagreement
    return ConsistencyTerms(supervised=supervised, consistency=consistency, lambda_cv=float(lambda_cv))


def random_derangement(num: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """A uniformly random permutation of range(num) with no fixed point (rejection sampling, ~e tries)."""
    if num < 2:
        raise ValueError(f"a derangement needs at least 2 elements, got {num}")
    while True:
        perm = torch.randperm(num, generator=generator)
        if not bool((perm == torch.arange(num)).any()):
            return perm


def check_invariant_targets(
    target_0: torch.Tensor, target_p: torch.Tensor, invariant_mask: torch.Tensor, is_pair: torch.Tensor,
    keys: Sequence[str] | None = None, frame_names: Sequence[str] | None = None,
) -> None:
    """Raise :class:`InvariantTargetMismatch` unless every pair row has bitwise-identical invariant targets."""
    inv = invariant_mask.to(target_0.device)
    a, b = target_0[:, inv], target_p[:, inv]  # (B, I, C, H, W)
    differs = (a != b).flatten(2).any(-1) & is_pair.to(a.device)[:, None]  # (B, I)
    if bool(differs.any()):
        rows = differs.any(-1).nonzero().flatten().tolist()
        inv_idx = inv.nonzero().flatten().tolist()
        names = frame_names or [str(i) for i in range(target_0.shape[1])]
        details = []
        for r in rows[:8]:
            bad = [names[inv_idx[j]] for j in differs[r].nonzero().flatten().tolist()]
            details.append(f"{keys[r] if keys is not None else f'row {r}'} (frames {bad})")
        raise InvariantTargetMismatch(
            f"{len(rows)} pair(s) carry different invariant targets on the two branches after latent injection: "
            f"{', '.join(details)}. A same-state pair must share action chunk, future proprio and value; check the "
            "pair rendering, or mark the rows as rollout (single-view)."
        )


class SelectiveConsistency(nn.Module):
    """Drop-in SCVC objective for an existing training loop (paper Eq. (1)).

    Every option is one config line:
        lambda_cv: consistency weight after the ramp (paper: 2.0). 0 gives the camera-augmented control.
        ramp_fraction: fraction of optimizer steps over which lambda ramps linearly from 0 (paper: 0.02).
        frames: "invariant" (default, selective) or "invariant_and_covariant" (the wrong-coordinate ablation,
            which ghosts the covariant block by Proposition 2).
        noise: "shared" (one (sigma, n) per pair for both branches, Proposition 3) or "independent".
        pairing: "matched" (same-state pairs) or "derangement" (the shuffled-state control).
        sigma_data: EDM's data standard deviation (the loss weight w(sigma)); None: 0.5, or the given
            ``preconditioning``'s own (a different value is refused).
        noise_schedule: draws the per-pair training sigma (default: the parameterisation's own, for EDM its
            log-normal :class:`~scvc_lightning.edm.LogNormalSchedule`; Cosmos Policy's is
            :class:`~scvc_lightning.edm.HybridSchedule`).
        preconditioning: the denoiser's parameterisation, whose loss weight the objective uses
            (:mod:`scvc_lightning.preconditioning`; default EDM at ``sigma_data``).

    With a spec that has blocks beyond frames, the tensors are packed (B, N) and ``forward`` takes their
    ``layout`` (:meth:`BlockLayout.pack` builds them); every option works on them unchanged.
    """

    def __init__(
        self,
        block_spec: BlockSpec | str = "cosmos_scene_only",
        lambda_cv: float = 2.0,
        ramp_fraction: float = 0.02,
        frames: Literal["invariant", "invariant_and_covariant"] = "invariant",
        noise: Literal["shared", "independent"] = "shared",
        pairing: Literal["matched", "derangement"] = "matched",
        sigma_data: float | None = None,
        noise_schedule: edm.NoiseSchedule | None = None,
        preconditioning: Preconditioning | None = None,
    ) -> None:
        super().__init__()
        if not (isinstance(lambda_cv, (int, float)) and math.isfinite(lambda_cv) and lambda_cv >= 0):
            raise ValueError(f"lambda_cv must be a finite number >= 0, got {lambda_cv!r}")
        if not 0 <= ramp_fraction <= 1:
            raise ValueError(f"ramp_fraction must lie in [0, 1], got {ramp_fraction!r}")
        for name, value, allowed in (("frames", frames, FRAMES_OPTIONS), ("noise", noise, NOISE_OPTIONS),
                                     ("pairing", pairing, PAIRING_OPTIONS)):
            if value not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
        if preconditioning is None:
            preconditioning = EDMPreconditioning(0.5 if sigma_data is None else sigma_data)
        elif not isinstance(preconditioning, Preconditioning):
            raise TypeError(f"preconditioning must be a scvc_lightning.preconditioning.Preconditioning, got "
                            f"{type(preconditioning).__name__}")
        elif sigma_data is not None and float(sigma_data) != preconditioning.sigma_data:
            raise ValueError(f"sigma_data={sigma_data} but {preconditioning!r} has sigma_data "
                             f"{preconditioning.sigma_data}; leave sigma_data unset (null) or make them equal")
        sigma_data = preconditioning.sigma_data
        self.block_spec = BlockSpec.coerce(block_spec)
        self.lambda_cv = float(lambda_cv)
        self.ramp_fraction = float(ramp_fraction)
        self.frames = frames
        self.noise = noise
        self.pairing = pairing
        self.sigma_data = float(sigma_data)
        self.preconditioning = preconditioning
        self.noise_schedule = noise_schedule if noise_schedule is not None else preconditioning.default_schedule()
        if not isinstance(self.noise_schedule, edm.NoiseSchedule):
            raise TypeError(f"noise_schedule must implement scvc_lightning.edm.NoiseSchedule (sample, cdf, "
                            f"sampling_range), got {type(self.noise_schedule).__name__}")
        roles = (FrameRole.INVARIANT, FrameRole.COVARIANT) if frames == "invariant_and_covariant" else (FrameRole.INVARIANT,)
        self.register_buffer("supervised_mask", self.block_spec.mask((FrameRole.INVARIANT, FrameRole.COVARIANT)), persistent=False)
        self.register_buffer("consistency_mask", self.block_spec.mask(roles), persistent=False)
        self.register_buffer("invariant_mask", self.block_spec.mask((FrameRole.INVARIANT,)), persistent=False)
        self.register_buffer("covariant_mask", self.block_spec.mask((FrameRole.COVARIANT,)), persistent=False)
        self.register_buffer("conditioning_mask", self.block_spec.mask((FrameRole.CONDITIONING,)), persistent=False)
        self._element_masks: dict[BlockLayout, RoleMasks] = {}

    def masks(self, layout: BlockLayout | None = None) -> RoleMasks:
        """The masks over frames (T,) (``layout`` None, a frame spec) or over the packed elements (N,) of
        ``layout``; a spec with blocks needs its layout."""
        if layout is None:
            if self.block_spec.blocks:
                raise ValueError(f"the block spec has blocks {[b.name for b in self.block_spec.blocks]} beside its "
                                 "frames: pass their layout (scvc_lightning.blocks.BlockLayout) and packed (B, N) "
                                 "tensors (BlockLayout.pack)")
            return RoleMasks(self.supervised_mask, self.consistency_mask, self.invariant_mask, self.covariant_mask,
                             self.conditioning_mask)
        if layout.spec != self.block_spec:
            raise ValueError(f"the layout is of spec {layout.spec.to_dict()}, the objective's is "
                             f"{self.block_spec.to_dict()}")
        device = self.supervised_mask.device
        cached = self._element_masks.get(layout)
        if cached is None or cached.supervised.device != device:
            roles = ((FrameRole.INVARIANT, FrameRole.COVARIANT) if self.frames == "invariant_and_covariant"
                     else (FrameRole.INVARIANT,))
            cached = RoleMasks(layout.mask((FrameRole.INVARIANT, FrameRole.COVARIANT), device),
                               layout.mask(roles, device), layout.mask((FrameRole.INVARIANT,), device),
                               layout.mask((FrameRole.COVARIANT,), device),
                               layout.mask((FrameRole.CONDITIONING,), device))
            self._element_masks[layout] = cached
        return cached

    def lambda_at(self, step: int, total_steps: int | None) -> float:
        return lambda_at(step, total_steps, self.lambda_cv, self.ramp_fraction)

    def draw_noise(self, target_0: torch.Tensor, generator: torch.Generator | None = None) -> NoiseDraw:
        """One (sigma, n) per pair; with ``noise="independent"`` a second, independent draw for the perturbed branch.

        The schedule's frame count (Cosmos Policy's sqrt(T) scaling) is the number of latent frames: dim 1 of a
        frame sequence, the spec's frames for a packed (B, N) target."""
        batch, device = target_0.shape[0], target_0.device
        num_frames = self.block_spec.num_frames if self.block_spec.blocks else target_0.shape[1]

        def one():
            sigma = self.noise_schedule.sample(batch, num_frames=num_frames, generator=generator, device=device)
            noise = torch.randn(target_0.shape, generator=generator, device=device, dtype=target_0.dtype)
            return sigma.to(target_0.dtype), noise

        sigma_0, noise_0 = one()
        if self.noise == "shared":
            return NoiseDraw(sigma_0, noise_0, sigma_0, noise_0)
        sigma_p, noise_p = one()
        return NoiseDraw(sigma_0, noise_0, sigma_p, noise_p)

    def pair_permutation(self, is_pair: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Index (B,) telling which row's perturbed branch each row uses: identity for "matched"; for
        "derangement" a derangement among the valid pair rows (rollout rows stay fixed and single-view)."""
        batch = is_pair.shape[0]
        perm = torch.arange(batch, device=is_pair.device)
        if self.pairing == "matched":
            return perm
        rows = is_pair.nonzero().flatten()
        if rows.numel() < 2:
            raise ValueError(
                f"pairing='derangement' needs at least 2 pair rows per batch, got {rows.numel()}; "
                "raise the batch size or lower the fraction of rollout rows"
            )
        shuffled = random_derangement(rows.numel(), generator=generator).to(rows.device)
        perm[rows] = rows[shuffled]
        return perm

    def forward(
        self,
        denoised_0: torch.Tensor,
        target_0: torch.Tensor,
        denoised_p: torch.Tensor,
        target_p: torch.Tensor,
        sigma_0: torch.Tensor,
        sigma_p: torch.Tensor | None = None,
        is_pair: torch.Tensor | None = None,
        *,
        step: int = 0,
        total_steps: int | None = None,
        unsupervised: torch.Tensor | None = None,
        layout: BlockLayout | None = None,
    ) -> ConsistencyTerms:
        """Eq. (1) per sample. Tensors (B, T, C, H, W), or packed (B, N) with their ``layout`` (then
        ``unsupervised`` is per element, (B, N))."""
        masks = self.masks(layout)
        if layout is not None and denoised_0.shape[1:] != (layout.num_elements,):
            raise ValueError(f"with a layout the tensors are packed (B, {layout.num_elements}), got "
                             f"{tuple(denoised_0.shape)}; pack them with BlockLayout.pack")
        return selective_consistency_loss(
            denoised_0, target_0, denoised_p, target_p, sigma_0,
            supervised_mask=masks.supervised, consistency_mask=masks.consistency,
            lambda_cv=self.lambda_at(step, total_steps), sigma_data=self.sigma_data,
            sigma_p=sigma_p, is_pair=is_pair, unsupervised=unsupervised, preconditioning=self.preconditioning,
        )

    def extra_repr(self) -> str:
        return (f"lambda_cv={self.lambda_cv}, ramp_fraction={self.ramp_fraction}, frames={self.frames!r}, "
                f"noise={self.noise!r}, pairing={self.pairing!r}, preconditioning={self.preconditioning!r}, "
                f"noise_schedule={self.noise_schedule!r}")
