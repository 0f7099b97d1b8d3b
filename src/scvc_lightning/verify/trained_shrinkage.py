"""Tier 2 of the shrinkage verification: a shared-trunk denoiser trained to convergence (paper Sec. IV,
"Controlled verification").

Synthetic two-view latent sequences in the 7-frame scene-only layout (frame dim E):

    proprio        s                          (shared state, conditioning)
    scene_v        M_s s + M_b b_v            (view v's current image, conditioning; reveals b_v given s)
    action         tanh(A s)                  invariant
    future_proprio s + 1/2 tanh(P s)          invariant
    future_scene_v tanh(G s) + b_v            covariant: exactly the view-specific content b_v on top of g(s)
    value          tanh(c . s) (broadcast)    invariant

with s, b_0 ~ N(0, scale^2 I) and b_p = rho b_0 + sqrt(1 - rho^2) z. Each branch of the shared network sees ONLY
its own view's sequence; both branches share one noise draw (sigma, n). Training minimises
:func:`~scvc_lightning.consistency.selective_consistency_loss` with the consistency term on the invariant AND
covariant frames (the wrong-coordinate ablation), normalised as the package normalises it. The best an own-view
network can do is shrink the covariant view difference by 1 / (1 + 2 lambda (1 - rho)) (docs/shrinkage.md).

The network predicts x0 directly from (clean conditioning, c_in-scaled noisy supervised frames, c_noise). The
EDM c_skip path is left out on purpose: the target is a deterministic function of the conditioning, and with
c_skip the network output would have to cancel the noisy input to within the tolerance at small sigma, which a
few minutes of CPU training does not reach; the objective and its minimiser are unchanged.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import torch
from torch import nn

from scvc_lightning import edm
from scvc_lightning.edm import LogNormalSchedule
from scvc_lightning.blocks import BlockSpec, FrameRole
from scvc_lightning.consistency import SelectiveConsistency, selective_consistency_loss
from scvc_lightning.metrics import guard_sums, pooled_ratio
from scvc_lightning.verify.laws import ShrinkageCell, own_view_shrinkage
from scvc_lightning.verify import single_thread

TIER2_LAMBDAS = (0.1, 0.5, 2.0)
TIER2_RHOS = (0.0, -1.0)
TIER2_TOLERANCE = 0.05
# --quick trains for about a second per cell. 10 % still separates the own-view law from Proposition 2 at every
# lambda of the grid (14 % apart at lambda = 0.1); measured quick errors are below 1 % (docs/shrinkage.md).
QUICK_TOLERANCE = 0.10


@dataclass(frozen=True)
class Tier2Config:
    """Sizes and schedule of one tier-2 run.

    frame_dim: elements per latent frame (E). scale: std of s and b (about sigma_data).
    width, depth: hidden width and number of hidden layers of the MLP trunk.
    num_steps, batch_size, lr: Adam with cosine decay to lr * final_lr_fraction, fresh pairs every step.
    p_mean, p_std: log-normal training sigma. Narrower than the EDM default (-1.2, 1.2) so that w(sigma) spans
        ~1 decade instead of ~4, which keeps the gradient noise low enough to converge to 5 %; the minimiser
        does not depend on the sigma distribution because the target is a function of the conditioning.
    num_heldout: held-out pairs (their own seed) on which R is measured.
    """

    frame_dim: int = 4
    scale: float = 0.5
    width: int = 128
    depth: int = 2
    num_steps: int = 3000
    batch_size: int = 512
    lr: float = 3e-3
    final_lr_fraction: float = 1e-3
    p_mean: float = 0.0
    p_std: float = 0.5
    sigma_data: float = 0.5
    num_heldout: int = 8192
    seed: int = 0

    @classmethod
    def quick(cls) -> "Tier2Config":
        return cls(num_steps=400, batch_size=256, width=64, num_heldout=2048)


@dataclass(frozen=True)
class TwoViewTask:
    """The fixed maps of the synthetic task (drawn once from ``seed``), and a sampler of pairs."""

    frame_dim: int
    scale: float
    maps: dict[str, torch.Tensor] = field(repr=False)
    block_spec: BlockSpec = field(default_factory=BlockSpec.cosmos_scene_only)

    @classmethod
    def build(cls, frame_dim: int, scale: float, seed: int) -> "TwoViewTask":
        g = torch.Generator().manual_seed(10_000 + seed)
        e = frame_dim

        def mat() -> torch.Tensor:
            return torch.randn(e, e, generator=g) / math.sqrt(e)

        maps = {"M_s": mat(), "M_b": torch.linalg.qr(torch.randn(e, e, generator=g))[0],  # invertible mixing
                "A": 2 * mat(), "P": 2 * mat(), "G": 2 * mat(), "c": torch.randn(e, generator=g) / math.sqrt(e)}
        return cls(frame_dim, scale, maps)

    def sample(self, num_pairs: int, rho: float, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Targets (B, T, E, 1, 1) of the nominal and perturbed view."""
        e, m = self.frame_dim, self.maps
        s = self.scale * torch.randn(num_pairs, e, generator=generator)
        b_0 = self.scale * torch.randn(num_pairs, e, generator=generator)
        z = self.scale * torch.randn(num_pairs, e, generator=generator)
        b_p = rho * b_0 + math.sqrt(max(0.0, 1.0 - rho * rho)) * z

        def view(b: torch.Tensor) -> torch.Tensor:
            frames = [
                torch.zeros_like(s),                                   # 0 blank
                s,                                                     # 1 proprio
                s @ m["M_s"].T + b @ m["M_b"].T,                       # 2 current scene of this view
                torch.tanh(s @ m["A"].T),                              # 3 action chunk
                s + 0.5 * torch.tanh(s @ m["P"].T),                    # 4 future proprio
                torch.tanh(s @ m["G"].T) + b,                          # 5 future scene of this view
                torch.tanh(s @ m["c"])[:, None].expand(-1, e),         # 6 value
            ]
            return torch.stack(frames, 1)[..., None, None]  # (B, T, E, 1, 1)

        return view(b_0), view(b_p)


class OwnViewDenoiser(nn.Module):
    """Shared trunk for both branches: one view's latent sequence (B, T, E, 1, 1) and sigma (B,) -> x0 (B, T, E, 1, 1).

    Input: clean conditioning frames, c_in-scaled noisy supervised frames, c_noise. Output: x0 of every frame,
    conditioning frames replaced by their clean values (frame replace). A linear skip next to the MLP lets the
    linear part of the map (the view content b_v) be learnt quickly and exactly.
    """

    def __init__(self, num_frames: int, frame_dim: int, conditioning_mask: torch.Tensor, sigma_data: float,
                 width: int = 128, depth: int = 2) -> None:
        super().__init__()
        self.sigma_data = sigma_data
        self.register_buffer("conditioning_mask", conditioning_mask.clone(), persistent=False)
        num_in, num_out = num_frames * frame_dim + 1, num_frames * frame_dim
        layers: list[nn.Module] = []
        dims = [num_in] + [width] * depth
        for a, b in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(a, b), nn.SiLU()]
        layers.append(nn.Linear(dims[-1], num_out))
        self.mlp = nn.Sequential(*layers)
        self.skip = nn.Linear(num_in, num_out)

    def forward(self, x_sigma: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        cond = self.conditioning_mask.reshape(1, -1, 1, 1, 1)
        c_in = edm.expand_like(edm.c_in(sigma, self.sigma_data), x_sigma)
        x_in = torch.where(cond, x_sigma, c_in * x_sigma).flatten(1)
        h = torch.cat([x_in, edm.c_noise(sigma)[:, None]], 1)
        x0 = (self.mlp(h) + self.skip(h)).reshape(x_sigma.shape)
        return torch.where(cond, x_sigma, x0)


@dataclass
class Tier2Run:
    """One trained network's held-out measurement."""

    rho: float
    lambda_cv: float
    ratio: float  # R(lambda) on held-out pairs, pooled
    final_loss: float
    seconds: float


def _noisy(target: torch.Tensor, sigma: torch.Tensor, noise: torch.Tensor, conditioning: torch.Tensor) -> torch.Tensor:
    # conditioning frames stay clean in the network input (frame replace)
    x = target + edm.expand_like(sigma, target) * noise
    return torch.where(conditioning.reshape(1, -1, 1, 1, 1), target, x)


def train_one(
    task: TwoViewTask, rho: float, lambda_cv: float, config: Tier2Config,
    progress: Callable[[int], None] | None = None,
) -> Tier2Run:
    """Train a fresh own-view network on the wrong-coordinate objective and measure R on held-out pairs."""
    start = time.perf_counter()
    torch.manual_seed(config.seed)
    spec = task.block_spec
    objective = SelectiveConsistency(spec, lambda_cv=lambda_cv, ramp_fraction=0.02, frames="invariant_and_covariant",
                                     sigma_data=config.sigma_data,
                                     noise_schedule=LogNormalSchedule(config.p_mean, config.p_std))
    cond = objective.conditioning_mask
    net = OwnViewDenoiser(spec.num_frames, task.frame_dim, cond, config.sigma_data, config.width, config.depth)
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, config.num_steps, eta_min=config.lr * config.final_lr_fraction)
    g = torch.Generator().manual_seed(config.seed + 1)
    loss_value = float("nan")
    for step in range(config.num_steps):
        target_0, target_p = task.sample(config.batch_size, rho, g)
        draw = objective.draw_noise(target_0, generator=g)  # one (sigma, n) shared by both branches
        both = net(torch.cat([_noisy(target_0, draw.sigma_0, draw.noise_0, cond),
                              _noisy(target_p, draw.sigma_p, draw.noise_p, cond)]),
                   torch.cat([draw.sigma_0, draw.sigma_p]))
        denoised_0, denoised_p = both.chunk(2)
        terms = selective_consistency_loss(
            denoised_0, target_0, denoised_p, target_p, draw.sigma_0, sigma_p=draw.sigma_p,
            supervised_mask=objective.supervised_mask, consistency_mask=objective.consistency_mask,
            lambda_cv=objective.lambda_at(step, config.num_steps), sigma_data=config.sigma_data,
        )
        loss = terms.loss.mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        loss_value = float(loss.detach())
        if progress is not None:
            progress(1)
    ratio = heldout_ratio(net, task, rho, objective, config)
    return Tier2Run(rho, lambda_cv, ratio, loss_value, time.perf_counter() - start)


@torch.no_grad()
def heldout_ratio(net: nn.Module, task: TwoViewTask, rho: float, objective: SelectiveConsistency,
                  config: Tier2Config) -> float:
    """Pooled ||Pi_C(D0 - Dp)|| / ||Pi_C(x0 - xp)|| on held-out pairs (own seed) with shared seeded noise."""
    g = torch.Generator().manual_seed(1_000_003 + config.seed)
    target_0, target_p = task.sample(config.num_heldout, rho, g)
    draw = objective.draw_noise(target_0, generator=g)
    cond = objective.conditioning_mask
    denoised_0 = net(_noisy(target_0, draw.sigma_0, draw.noise_0, cond), draw.sigma_0)
    denoised_p = net(_noisy(target_p, draw.sigma_0, draw.noise_0, cond), draw.sigma_0)
    cov = task.block_spec.mask((FrameRole.COVARIANT,))
    return float(pooled_ratio(*guard_sums(denoised_0, denoised_p, target_0, target_p, cov)))


def run_tier2(
    lambdas: Sequence[float] = TIER2_LAMBDAS,
    rhos: Sequence[float] = TIER2_RHOS,
    config: Tier2Config | None = None,
    tolerance: float | None = None,
    show_progress: bool = True,
) -> tuple[list[ShrinkageCell], list[Tier2Run]]:
    """Train one network per (rho, lambda) plus lambda = 0 per rho; cells compare R(lambda)/R(0) with the
    own-view law 1 / (1 + 2 lambda (1 - rho))."""
    from tqdm.auto import tqdm

    config = config or Tier2Config()
    tolerance = TIER2_TOLERANCE if tolerance is None else tolerance
    task = TwoViewTask.build(config.frame_dim, config.scale, config.seed)
    grid = [(rho, lam) for rho in rhos for lam in (0.0, *[l for l in lambdas if l != 0.0])]
    runs: list[Tier2Run] = []
    with single_thread(), tqdm(total=len(grid) * config.num_steps, desc="tier 2 training", unit="step",
                               disable=not show_progress) as bar:
        for rho, lam in grid:
            bar.set_postfix(rho=rho, lam=lam)
            runs.append(train_one(task, rho, lam, config, progress=bar.update))
    base = {r.rho: r.ratio for r in runs if r.lambda_cv == 0.0}
    cells = [ShrinkageCell(2, r.rho, r.lambda_cv, r.ratio / base[r.rho], own_view_shrinkage(r.lambda_cv, r.rho),
                           tolerance, "own_view_mlp") for r in runs if r.lambda_cv != 0.0]
    return cells, runs
