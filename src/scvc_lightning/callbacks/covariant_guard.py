"""CovariantGuard: the held-out shrinkage guard of the covariant future-scene frame, logged during ``fit``.

On the held-out pairs (split by episode), at every sigma of a fixed grid and with one fixed, seeded noise draw per
pair shared by both views and by every checkpoint, it measures

    guard/covariant_ratio              sqrt(sum ||Pi_C(D0 - Dp)||^2 / sum ||Pi_C(x0 - xp)||^2), pooled over the grid
    guard/covariant_ratio/sigma_<s>    the same ratio at one sigma
    guard/invariant_disagreement/<f>   RMS cross-view disagreement of each invariant frame
    guard/reference                    1 / (1 + 4 lambda), the level wrong-coordinate consistency drives it toward

The grid, by default, follows the model's training noise schedule: ``num_sigmas`` levels at evenly spaced quantiles
of the schedule over the sampler's range (:meth:`~scvc_lightning.edm.NoiseSchedule.quantile_grid`; about 1.8 to
220 under Cosmos Policy's hybrid schedule with the sqrt(T) scaling), so the guard looks where sampling works. A
fixed ``sigmas`` list replaces it. The grid is frozen at the first evaluation (kept in the callback state) and
written to ``guard_grid.json`` in the run directory, which ``scvc report guard`` names in its figure.

Pairs whose true view difference is below a floor are excluded; the floor is frozen at the ``floor_quantile`` of
the first evaluation and stored in the callback state, so every later evaluation (and a resumed run) uses the
same pairs. Near 1 the future scene stays view-specific; the selective method and the control should stay there,
the wrong-coordinate ablation should fall (method-notes, "The covariant guard").

With blocks beyond frames (a spec like ``cosmos3_policy``: video latents and action tokens, packed by the module's
:class:`~scvc_lightning.blocks.BlockLayout`) the ratio is the same sums over the covariant video frames' elements,
and the invariant disagreement is reported per invariant block (``guard/invariant_disagreement/action``).

It runs at the end of a validation loop and measures the averaged (EMA) weights when the run averages them,
whatever the order of the callbacks (:func:`~scvc_lightning.callbacks.ema.averaged_weights`): the weights that are
validated, checkpointed and evaluated.
"""

from __future__ import annotations

from typing import Any, Sequence

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback
from typing_extensions import override

from scvc_lightning.callbacks.ema import averaged_weights
from scvc_lightning.metrics import DEFAULT_SIGMAS, CovariantGuardRatio, InvariantDisagreement
from scvc_lightning.metric_keys import GUARD_KEY, INVARIANT_PREFIX, REFERENCE_KEY
from scvc_lightning.seeding import derive_seed


class CovariantGuard(Callback):
    """Held-out covariant guard (module docstring).

    Args:
        sigmas: a fixed sigma grid; None (default) takes ``num_sigmas`` quantiles of the model's training schedule
            over its sampler range (module docstring).
        num_sigmas: levels of the schedule-following grid.
        every_n_validations: evaluate at every n-th validation loop end (1: each time ``val_check_interval`` fires).
        max_batches: cap on held-out batches per evaluation (None: all held-out pairs).
        floor_quantile: the floor on per-pair true view difference, as a quantile of the first evaluation.
        seed: seeds the guard's noise; the same seed gives the same noise for the same held-out pair order.
        run_on_sanity_check: also evaluate during Lightning's sanity check (the untrained model; freezes the floor).
    """

    def __init__(self, sigmas: Sequence[float] | None = None, every_n_validations: int = 1,
                 max_batches: int | None = None, floor_quantile: float = 0.05, seed: int = 1234,
                 run_on_sanity_check: bool = False, num_sigmas: int = 8) -> None:
        super().__init__()
        if num_sigmas < 2:
            raise ValueError(f"num_sigmas must be >= 2, got {num_sigmas}")
        if every_n_validations < 1:
            raise ValueError(f"every_n_validations must be >= 1, got {every_n_validations}")
        if max_batches is not None and max_batches < 1:
            raise ValueError(f"max_batches must be >= 1 or None, got {max_batches}")
        self.sigmas: tuple[float, ...] | None = None if sigmas is None else tuple(float(s) for s in sigmas)
        self.grid_source = "fixed (CovariantGuard.sigmas)" if sigmas is not None else None
        self.num_sigmas = num_sigmas
        self.every_n_validations = every_n_validations
        self.max_batches = max_batches
        self.floor_quantile = floor_quantile
        self.seed = seed
        self.run_on_sanity_check = run_on_sanity_check
        self.floor: float | None = None
        self.num_validations = 0
        self.last: dict[str, float] = {}

    # ---- checkpoint state ---------------------------------------------------------------------------------------
    @override
    def state_dict(self) -> dict[str, Any]:
        return {"floor": self.floor, "num_validations": self.num_validations,
                "sigmas": None if self.sigmas is None else list(self.sigmas), "grid_source": self.grid_source}

    @override
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.floor = state_dict.get("floor")
        self.num_validations = int(state_dict.get("num_validations", 0))
        if state_dict.get("sigmas") is not None:
            self.sigmas = tuple(float(s) for s in state_dict["sigmas"])
            self.grid_source = state_dict.get("grid_source")

    def grid(self, pl_module: L.LightningModule) -> tuple[float, ...]:
        """The sigma grid: the configured one, or the schedule's quantiles (frozen at first use)."""
        if self.sigmas is None:
            schedule = getattr(pl_module, "noise_schedule", None)
            spec = getattr(pl_module, "block_spec", None)
            if schedule is None or spec is None:
                self.sigmas, self.grid_source = tuple(DEFAULT_SIGMAS), "fixed default (the module has no schedule)"
            else:
                self.sigmas = schedule.quantile_grid(self.num_sigmas, num_frames=spec.num_frames)
                low, high = schedule.sampler_quantiles
                self.grid_source = (f"quantiles {low:g} to {high:g} of the training schedule "
                                    f"({type(schedule).__name__}), the sampler's range")
        return self.sigmas

    def _write_grid(self, trainer: L.Trainer) -> None:
        import json
        from pathlib import Path

        log_dir = trainer.log_dir
        if trainer.is_global_zero and log_dir is not None:
            path = Path(log_dir) / "guard_grid.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({"sigmas": list(self.sigmas), "source": self.grid_source}, indent=1) + "\n")

    # ---- hooks ----------------------------------------------------------------------------------------------------
    @override
    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        for logger in trainer.loggers:
            if type(logger).__name__ == "WandbLogger" and trainer.is_global_zero:
                run = logger.experiment
                run.define_metric("trainer/global_step")
                run.define_metric("guard/*", step_metric="trainer/global_step", summary="last")
                run.config.update({"guard_reference": self.reference_level(pl_module)}, allow_val_change=True)

    @override
    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking and not self.run_on_sanity_check:
            return
        if not trainer.sanity_checking:
            self.num_validations += 1
            if (self.num_validations - 1) % self.every_n_validations:
                return
        datamodule = trainer.datamodule
        if datamodule is None or not hasattr(datamodule, "val_dataloader"):
            raise RuntimeError("CovariantGuard needs a datamodule with held-out pairs (PairDataModule)")
        loader = datamodule.val_dataloader()
        if isinstance(loader, list) and not loader:
            raise RuntimeError("CovariantGuard: the data has no held-out shards; render held-out episodes "
                               "(configs/render.yaml, episodes.num_heldout) or remove the callback")
        fresh = self.sigmas is None
        self.grid(pl_module)
        if fresh or self.num_validations <= 1:
            self._write_grid(trainer)
        with averaged_weights(trainer, pl_module, self):
            values = self.evaluate(pl_module, loader)
        values[REFERENCE_KEY] = self.reference_level(pl_module)
        self.last = {k: float(v) for k, v in values.items()}
        pl_module.log_dict({k: torch.as_tensor(v, dtype=torch.float32) for k, v in values.items()},
                           on_step=False, on_epoch=True, sync_dist=False)

    # ---- the measurement --------------------------------------------------------------------------------------
    @staticmethod
    def reference_level(pl_module: L.LightningModule) -> float:
        lam = float(getattr(getattr(pl_module, "objective", None), "lambda_cv", 0.0))
        return 1.0 / (1.0 + 4.0 * lam)

    @torch.no_grad()
    def evaluate(self, pl_module: L.LightningModule, loader) -> dict[str, float]:
        """One pass over the held-out pairs at every grid sigma; returns the logged values.

        The first call also freezes the floor before it measures, so that the first value already uses the same
        pair set as every later one. The floor depends on the data alone (the true view differences), so it comes
        from a pass over the clean targets, without the denoiser: the same values, in the same order, as a
        measuring pass would see (each pair once per grid sigma)."""
        was_training = pl_module.training
        pl_module.eval()
        try:
            if self.floor is None:
                self.floor = self._data_floor(pl_module, loader)
            guard, disagreement = self._measure(pl_module, loader)
        finally:
            pl_module.train(was_training)
        ratios = guard.compute()
        values = {GUARD_KEY: float(ratios["pooled"])}
        values.update({f"{GUARD_KEY}/{k}": float(v) for k, v in ratios.items() if k != "pooled"})
        values.update({f"{INVARIANT_PREFIX}{k}": float(v) for k, v in disagreement.compute().items()})
        return values

    @staticmethod
    def _layout(pl_module: L.LightningModule, batch) -> Any:
        """The module's block layout for a spec with blocks (packed tensors), else None."""
        layout_of = getattr(pl_module, "block_layout", None)
        return None if layout_of is None else layout_of(batch)

    def _data_floor(self, pl_module: L.LightningModule, loader) -> float:
        sigmas = self.grid(pl_module)
        guard = None
        for batch_idx, batch in enumerate(loader):
            if self.max_batches is not None and batch_idx >= self.max_batches:
                break
            batch = pl_module.transfer_batch_to_device(batch, pl_module.device, 0)
            if guard is None:
                guard = CovariantGuardRatio(sigmas, pl_module.block_spec, floor=None,
                                            layout=self._layout(pl_module, batch)).to(pl_module.device)
            target_0, target_p, is_pair = pl_module.pair_targets(batch)
            for sigma in sigmas:
                sig = torch.full((is_pair.shape[0],), sigma, device=pl_module.device)
                guard.update(target_0, target_p, target_0, target_p, sig, is_pair=is_pair)
        if guard is None:
            raise RuntimeError("CovariantGuard: the held-out loader gave no batch")
        return guard.freeze_floor(self.floor_quantile)

    def _measure(self, pl_module: L.LightningModule, loader) -> tuple[CovariantGuardRatio, InvariantDisagreement]:
        spec = pl_module.block_spec
        sigmas = self.grid(pl_module)
        guard = disagreement = None
        gen = torch.Generator(device=pl_module.device)
        for batch_idx, batch in enumerate(loader):
            if self.max_batches is not None and batch_idx >= self.max_batches:
                break
            batch = pl_module.transfer_batch_to_device(batch, pl_module.device, 0)
            num_rows = batch["is_pair"].shape[0]
            frame_shape = pl_module.assembler(batch).frame_shape
            layout = self._layout(pl_module, batch)
            if guard is None:
                guard = CovariantGuardRatio(sigmas, spec, floor=self.floor, layout=layout).to(pl_module.device)
                disagreement = InvariantDisagreement(spec, layout=layout).to(pl_module.device)
            shape = (num_rows, spec.num_frames, *frame_shape) if layout is None else layout.shape(num_rows)
            for sigma_idx, sigma in enumerate(sigmas):
                # the same noise for the same held-out pair, sigma and seed: shared by both views, every checkpoint
                gen.manual_seed(derive_seed(self.seed, batch_idx, sigma_idx))
                noise = torch.randn(shape, generator=gen, device=pl_module.device)
                sig = torch.full((num_rows,), sigma, device=pl_module.device)
                out = pl_module.denoise_pairs(batch, sig, noise)
                guard.update(out["denoised_0"], out["denoised_p"], out["target_0"], out["target_p"], sig,
                             is_pair=out["is_pair"])
                disagreement.update(out["denoised_0"], out["denoised_p"], out["is_pair"])
        if guard is None:
            raise RuntimeError("CovariantGuard: the held-out loader gave no batch")
        return guard, disagreement
