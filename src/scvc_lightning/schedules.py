"""Learning-rate schedules for the arms: a linear warm-up from zero, then constant or cosine.

The authors' reference implementation of SCVC warms the learning rate up linearly from zero over 1,000 steps
(issue 19); the paper's arms train at a constant 5e-5. :class:`WarmupSchedule` is a ``LambdaLR`` whose factor at
optimizer step ``t`` is

    t / warmup_steps                                               for t < warmup_steps
    1                                                              after, with decay "constant"
    min_factor + (1 - min_factor) (1 + cos(pi u)) / 2,             u = (t - warmup_steps) / (total_steps - warmup_steps)

with decay "cosine" (``u`` clipped to [0, 1]). It is a LightningCLI scheduler (``model.scheduler``, stepped every
optimizer step by :class:`~scvc_lightning.module.SCVCModule`), e.g.

    model:
      scheduler:
        class_path: scvc_lightning.schedules.WarmupSchedule
        init_args: {warmup_steps: 1000, decay: constant}
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch.optim.lr_scheduler import LambdaLR


def warmup_factor(step: int, warmup_steps: int, decay: str = "constant", total_steps: int | None = None,
                  min_factor: float = 0.0) -> float:
    """The learning-rate factor of :class:`WarmupSchedule` at optimizer step ``step`` (module docstring)."""
    if step < warmup_steps:
        return step / warmup_steps
    if decay == "constant":
        return 1.0
    span = max(1, int(total_steps) - warmup_steps)
    u = min(1.0, max(0.0, (step - warmup_steps) / span))
    return min_factor + (1.0 - min_factor) * 0.5 * (1.0 + math.cos(math.pi * u))


class WarmupSchedule(LambdaLR):
    """Linear warm-up from zero over ``warmup_steps``, then ``decay`` (``constant`` or ``cosine`` to
    ``min_factor`` of the base rate at ``total_steps``)."""

    def __init__(self, optimizer: torch.optim.Optimizer, warmup_steps: int = 1000,
                 decay: Literal["constant", "cosine"] = "constant", total_steps: int | None = None,
                 min_factor: float = 0.0) -> None:
        if warmup_steps < 0:
            raise ValueError(f"WarmupSchedule: warmup_steps must be >= 0, got {warmup_steps}")
        if decay not in ("constant", "cosine"):
            raise ValueError(f"WarmupSchedule: decay must be 'constant' or 'cosine', got {decay!r}")
        if decay == "cosine" and (total_steps is None or total_steps <= warmup_steps):
            raise ValueError(f"WarmupSchedule: decay 'cosine' needs total_steps > warmup_steps={warmup_steps}, got "
                             f"{total_steps!r} (set it to trainer.max_steps)")
        if not 0.0 <= min_factor <= 1.0:
            raise ValueError(f"WarmupSchedule: min_factor must lie in [0, 1], got {min_factor}")
        self.warmup_steps, self.decay, self.total_steps, self.min_factor = warmup_steps, decay, total_steps, min_factor
        super().__init__(optimizer, lambda t: warmup_factor(t, warmup_steps, decay, total_steps, min_factor))
