"""A training bar that counts optimizer steps when the run is bounded by steps, not epochs.

The shipped configs bound a run by ``trainer.max_steps`` and leave ``max_epochs`` unset, which Lightning turns into
``-1``. Lightning's bars then count batches per epoch and print the epoch total as ``max_epochs - 1`` (``Epoch
6/-2`` with Rich). :class:`StepProgressBar` shows one bar over the whole run instead, ``global_step`` of
``max_steps`` (it starts where a resumed run starts), with the epoch in the description; an epoch-bounded run keeps
Lightning's per-epoch bar unchanged. ``scvc fit`` adds it when a config names no progress bar of its own.
"""

from __future__ import annotations

from typing import Any

import lightning as L
from lightning.pytorch.callbacks import TQDMProgressBar
from typing_extensions import override


def step_bounded(trainer: L.Trainer) -> bool:
    """True when ``max_steps`` ends the run: it is set, and no epoch bound is."""
    return trainer.max_steps is not None and trainer.max_steps > 0 and trainer.max_epochs in (None, -1)


class StepProgressBar(TQDMProgressBar):
    """Lightning's tqdm bar, counting ``global_step`` of ``max_steps`` for a step-bounded run (module docstring)."""

    @override
    def on_train_epoch_start(self, trainer: L.Trainer, *args: Any) -> None:
        if not step_bounded(trainer):
            super().on_train_epoch_start(trainer, *args)
            return
        bar = self.train_progress_bar
        if bar.total != trainer.max_steps:  # the first epoch of this fit (or of a resumed one)
            bar.reset(total=trainer.max_steps)
            bar.initial = 0
            bar.n = trainer.global_step
        bar.set_description(f"Training (epoch {trainer.current_epoch})")
        bar.refresh()

    @override
    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        if not step_bounded(trainer):
            super().on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)
            return
        step = trainer.global_step
        if self._should_update(step, trainer.max_steps):
            self.train_progress_bar.n = step
            self.train_progress_bar.set_postfix(self.get_metrics(trainer, pl_module), refresh=True)

    @override
    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not step_bounded(trainer):
            super().on_train_epoch_end(trainer, pl_module)
            return
        if not self.train_progress_bar.disable:  # the bar lives on across epochs; closed at the end of training
            self.train_progress_bar.set_postfix(self.get_metrics(trainer, pl_module))
