"""EMA of the weights with a warm-up, and the one place that finds the averaged weights during ``fit``.

Lightning's ``EMAWeightAveraging`` has no bias correction: its average starts at the first step's weights and
forgets them at rate ``decay``, so after 200 steps at decay 0.99 13 % of it is still the near-initial network.
:class:`WarmupEMA` uses the warm-up of Ema-style trainers, ``decay_n = min(decay, (1 + n) / (warmup + n))`` at the
n-th update, so early averages follow the weights closely and the full ``decay`` is reached after about
``warmup / (1 - decay)`` updates. It is a ``WeightAveraging`` callback, so checkpoints hold the average in
``state_dict`` and the raw weights in ``current_model_state`` as with Lightning's own, with one fix: Lightning
copies the average into the module at ``on_train_end`` and runs ``ModelCheckpoint`` after every other callback,
so the ``last.ckpt`` written as a fit ends would keep the average as its "raw" weights and a run resumed or
extended from it would start from the average. :class:`WarmupEMA` keeps the raw weights of that moment and writes
them as ``current_model_state`` (``tests/scale/test_resume.py``, ``tests/test_readme_commands.py``).

:func:`averaged_weights` lends the averaged weights to a callback whatever its position in the callback list:
``WeightAveraging`` swaps the average in at ``on_validation_epoch_start`` and back at ``on_validation_epoch_end``
in list order, so a callback listed after it sees the raw weights again in its own ``on_validation_epoch_end``.
"""

from __future__ import annotations

import contextlib
import itertools
from typing import Any, Iterator

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback, WeightAveraging
from typing_extensions import override


class WarmupEMA(WeightAveraging):
    """Exponential moving average with the warm-up ``min(decay, (1 + n) / (warmup + n))`` (module docstring).

    Args:
        decay: the asymptotic decay per update.
        warmup: the warm-up constant (10: the average is the mean of the first updates, then tends to ``decay``).
        update_every_n_steps: update after every n-th optimizer step.
    """

    def __init__(self, decay: float = 0.999, warmup: float = 10.0, update_every_n_steps: int = 1,
                 use_buffers: bool = True) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"WarmupEMA: decay must lie in (0, 1), got {decay}")
        if warmup < 1.0:
            raise ValueError(f"WarmupEMA: warmup must be >= 1, got {warmup}")
        if update_every_n_steps < 1:
            raise ValueError(f"WarmupEMA: update_every_n_steps must be >= 1, got {update_every_n_steps}")
        self.decay, self.warmup, self.update_every_n_steps = float(decay), float(warmup), update_every_n_steps
        # one foreach update per dtype group instead of one Python call per tensor, bit for bit :meth:`average`'s
        # ``averaged + (current - averaged) * (1 - decay)`` (tests/callbacks/test_ema.py)
        super().__init__(use_buffers=use_buffers, multi_avg_fn=self.average_many)
        self._raw_at_train_end: dict[str, torch.Tensor] | None = None

    @override
    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._raw_at_train_end = None
        super().on_train_start(trainer, pl_module)

    @override
    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Keep the raw weights before Lightning copies the average into the module (module docstring)."""
        self._raw_at_train_end = {k: v.detach().clone() for k, v in pl_module.state_dict().items()}
        super().on_train_end(trainer, pl_module)

    @override
    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]) -> None:
        super().on_save_checkpoint(trainer, pl_module, checkpoint)
        if self._raw_at_train_end is not None and "current_model_state" in checkpoint:
            checkpoint["current_model_state"] = self._raw_at_train_end

    def decay_at(self, num_averaged: int) -> float:
        """The decay of the update after ``num_averaged`` earlier ones."""
        return min(self.decay, (1.0 + num_averaged) / (self.warmup + num_averaged))

    def average(self, averaged: torch.Tensor, current: torch.Tensor, num_averaged: torch.Tensor | int) -> torch.Tensor:
        if not averaged.is_floating_point():  # masks and counters are copied, not averaged
            return current.clone()
        decay = self.decay_at(int(num_averaged))
        return averaged + (current - averaged) * (1.0 - decay)

    def average_many(self, averaged: list[torch.Tensor], current: list[torch.Tensor],
                     num_averaged: torch.Tensor | int) -> None:
        """:meth:`average` of a group of tensors of one dtype, in place (``AveragedModel``'s ``multi_avg_fn``)."""
        if not averaged[0].is_floating_point():
            torch._foreach_copy_(averaged, current)
            return
        step = torch._foreach_sub(current, averaged)
        torch._foreach_mul_(step, 1.0 - self.decay_at(int(num_averaged)))
        torch._foreach_add_(averaged, step)

    def should_update(self, step_idx: int | None = None, epoch_idx: int | None = None) -> bool:
        return step_idx is not None and step_idx % self.update_every_n_steps == 0


def _swap(a: torch.nn.Module, b: torch.nn.Module) -> None:
    for x, y in zip(itertools.chain(a.parameters(), a.buffers()), itertools.chain(b.parameters(), b.buffers())):
        tmp = x.data.clone()
        x.data.copy_(y.data)
        y.data.copy_(tmp)


def weight_averaging(trainer: L.Trainer) -> WeightAveraging | None:
    """The run's ``WeightAveraging`` callback with a live average (only during ``fit``), or None."""
    for callback in trainer.callbacks:
        if isinstance(callback, WeightAveraging) and getattr(callback, "_average_model", None) is not None:
            return callback
    return None


@contextlib.contextmanager
def averaged_weights(trainer: L.Trainer, pl_module: L.LightningModule, caller: Callback,
                     hook: str = "on_validation_epoch_end") -> Iterator[L.LightningModule]:
    """``pl_module`` holding the averaged weights for the duration, whatever the callback order.

    ``caller`` is the callback asking and ``hook`` the validation hook it asks from (``on_validation_epoch_start``
    or ``..._end``): in between those hooks Lightning's callback holds the average in the module, so whether it
    is in at the caller's turn depends on which of the two runs first. Without weight averaging (or outside
    ``fit``, where a loaded checkpoint's ``state_dict`` already is the average) the module is yielded as it is."""
    averaging = weight_averaging(trainer)
    if averaging is None or not (trainer.validating or trainer.sanity_checking or trainer.training):
        yield pl_module
        return
    callbacks = list(trainer.callbacks)
    averaging_first = callbacks.index(averaging) < callbacks.index(caller)
    in_validation = trainer.validating or trainer.sanity_checking
    if hook == "on_validation_epoch_end":
        swapped_in = in_validation and not averaging_first
    elif hook == "on_validation_epoch_start":
        swapped_in = in_validation and averaging_first
    else:
        raise ValueError(f"averaged_weights: hook must be on_validation_epoch_start or _end, got {hook!r}")
    if swapped_in:
        yield pl_module
        return
    average: Any = averaging._average_model.module  # torch's AveragedModel keeps the averaged copy as .module
    _swap(pl_module, average)
    try:
        yield pl_module
    finally:
        _swap(pl_module, average)
