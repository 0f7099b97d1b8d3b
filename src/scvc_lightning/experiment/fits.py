"""A fit of the experiment, built in one place: :class:`FitRecipe` holds everything that decides it, and makes
the whole ``scvc fit`` overlay (seeds, lambda, steps, batch, validation, the run's directories, logger and
callbacks) from it.

An arm fit (:func:`arm_recipe`) starts from the reference and trains the variant's recipe at the arm's lambda
under the arm's training seed, which seeds everything that is drawn (``seed_everything``, ``model.noise_seed``,
``data.seed``), so two fits of one variant differ in lambda and seed only (paper Sec. V-C;
:func:`check_fits_differ_in_lambda_and_seed`). The reference fit (:func:`reference_recipe`) trains the nominal
view alone (``model.single_view``) without the consistency term, under seed 0.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Mapping

import yaml

from scvc_lightning.experiment.config import ExperimentConfig, ExperimentError, FittedReference
from scvc_lightning.experiment.layout import REFERENCE, Arm, data_job
from scvc_lightning.mappings import deep_merge, flatten
from scvc_lightning.runs import sha256_file

SEED_KEYS = ("seed_everything", "model.noise_seed", "data.seed")  # what a training seed sets
CHECKPOINT_DIRNAME = "checkpoints"
LAST_CHECKPOINT = "last.ckpt"


@dataclass(frozen=True)
class FitRecipe:
    """Everything that decides one fit of the experiment (its job's settings).

    configs: the fit configs LightningCLI merges in order (``arms.base``, then the variant's or the reference's
        overlays), with their sha256 (an edited overlay is a changed setting).
    data_job: the job whose outputs name the training shards; init_job: the job whose checkpoint the weights start
        from (None: fresh weights).
    lambda_cv, seed, single_view: the arm (seed also seeds the data order and every noise draw).
    steps, checkpoints, checkpoint_every: optimizer steps, the steps whose checkpoints must exist, and how often
        one is saved.
    the rest: as :class:`~scvc_lightning.experiment.config.ArmSettings`.
    """

    configs: tuple[str, ...]
    configs_sha256: tuple[str, ...]
    data_job: str
    init_job: str | None
    lambda_cv: float
    seed: int
    single_view: bool
    steps: int
    batch_size: int
    checkpoints: tuple[int, ...]
    checkpoint_every: int
    val_every: int
    limit_val_batches: int | float | None
    guard_max_batches: int | None
    ema_decay: float
    num_workers: int
    threads: int

    def overlay(self, run_dir: str | Path | None = None, *, shards: str | None = None,
                init_weights: str | None = None) -> dict[str, Any]:
        """The overlay merged over :attr:`configs`. With ``run_dir`` (a fit about to run), also where it writes
        (root directory, one CSV logger), the training ``shards`` and the ``init_weights`` checkpoint (None: fresh
        weights, whatever the configs say); without, what every run of the recipe shares."""
        trainer: dict[str, Any] = {"max_steps": self.steps, "val_check_interval": self.val_every,
                                   "check_val_every_n_epoch": None}
        if self.limit_val_batches is not None:
            trainer["limit_val_batches"] = self.limit_val_batches
        model: dict[str, Any] = {"lambda_cv": self.lambda_cv, "noise_seed": self.seed,
                                 "single_view": self.single_view}
        data: dict[str, Any] = {"seed": self.seed, "batch_size": self.batch_size, "num_workers": self.num_workers}
        if run_dir is not None:
            if shards is None:
                raise ExperimentError("a fit about to run needs its training shards")
            trainer["default_root_dir"] = str(run_dir)
            trainer["logger"] = [{"class_path": "lightning.pytorch.loggers.CSVLogger",
                                  "init_args": {"save_dir": str(run_dir), "name": "logs", "version": 0}}]
            model["init_weights"] = init_weights
            data["shards"] = str(shards)
        return {"seed_everything": self.seed, "model": model, "data": data, "trainer": trainer}

    def callback_args(self, run_dir: str | Path) -> dict[str, dict[str, Any]]:
        """``{class_path: init_args}`` merged into the configs' callbacks (:func:`scvc_lightning.fitting.launch_fit`):
        the EMA decay, every checkpoint kept in :meth:`checkpoint_dir`, the guard's held-out batches."""
        return {
            "scvc_lightning.callbacks.WarmupEMA": {"decay": self.ema_decay},
            "lightning.pytorch.callbacks.ModelCheckpoint": {
                "dirpath": str(self.checkpoint_dir(run_dir)), "every_n_train_steps": self.checkpoint_every,
                "save_top_k": -1, "save_last": True},
            "lightning.pytorch.callbacks.LearningRateMonitor": {"logging_interval": "step"},
            "scvc_lightning.callbacks.CovariantGuard": {"max_batches": self.guard_max_batches},
        }

    @staticmethod
    def checkpoint_dir(run_dir: str | Path) -> Path:
        return Path(run_dir) / CHECKPOINT_DIRNAME

    @staticmethod
    def metrics_csv(run_dir: str | Path) -> Path:
        """Where the CSV logger of :meth:`overlay` writes the run's metrics (LightningCLI saves ``config.yaml``
        beside it)."""
        return Path(run_dir) / "logs" / "version_0" / "metrics.csv"

    def merged(self) -> dict[str, Any]:
        """The configs merged in order with :meth:`overlay` (without a run's directories): the fit as LightningCLI
        would see it, before the callbacks' arguments."""
        merged: dict[str, Any] = {}
        for path in self.configs:
            merged = deep_merge(merged, yaml.safe_load(Path(path).read_text()) or {})
        return deep_merge(merged, self.overlay())

    def to_settings(self) -> dict[str, Any]:
        return {**asdict(self), "configs": list(self.configs), "configs_sha256": list(self.configs_sha256),
                "checkpoints": list(self.checkpoints)}

    @classmethod
    def from_settings(cls, data: Mapping[str, Any]) -> "FitRecipe":
        return cls(**{**data, "configs": tuple(data["configs"]), "configs_sha256": tuple(data["configs_sha256"]),
                      "checkpoints": tuple(data["checkpoints"])})


def _recipe(config: ExperimentConfig, configs: list[Path], **fields: Any) -> FitRecipe:
    a = config.arms
    shared = {"val_every": a.val_every, "limit_val_batches": a.limit_val_batches,
              "guard_max_batches": a.guard_max_batches, "ema_decay": a.ema_decay, "num_workers": a.num_workers,
              "threads": a.threads}
    return FitRecipe(configs=tuple(str(c) for c in configs), configs_sha256=tuple(sha256_file(c) for c in configs),
                     **{**shared, **fields})


def arm_recipe(config: ExperimentConfig, arm: Arm) -> FitRecipe:
    """The fit of ``arm``: ``arms.base`` and the variant's overlays at the arm's lambda and seed, from the reference."""
    variant = config.grid.variants[arm.variant]
    a = config.arms
    return _recipe(config, [a.base, *variant.overlays], data_job=data_job(variant.data), init_job=REFERENCE,
                   lambda_cv=arm.lambda_cv, seed=arm.seed, single_view=False, steps=a.steps, batch_size=a.batch_size,
                   checkpoints=a.checkpoints, checkpoint_every=a.checkpoint_every)


def reference_recipe(config: ExperimentConfig) -> FitRecipe:
    """The reference fit of a :class:`~scvc_lightning.experiment.config.FittedReference`: single view, lambda 0,
    seed 0, fresh weights, its own steps and batch."""
    ref = config.reference
    if not isinstance(ref, FittedReference):
        raise ExperimentError("reference: the reference is adopted (reference.init), not fitted")
    return _recipe(config, [config.arms.base, *ref.overlays], data_job=data_job(ref.data), init_job=None,
                   lambda_cv=0.0, seed=0, single_view=True, steps=ref.steps,
                   batch_size=ref.batch_size or config.arms.batch_size, checkpoints=(ref.steps,),
                   checkpoint_every=ref.steps)


def check_fits_differ_in_lambda_and_seed(config: ExperimentConfig, arms: list[Arm]) -> None:
    """The merged configs of the fits of one variant differ in ``model.lambda_cv`` and :data:`SEED_KEYS` only."""
    by_variant: dict[str, list[Arm]] = {}
    for arm in arms:
        by_variant.setdefault(arm.variant, []).append(arm)
    for variant, runs in by_variant.items():
        first = flatten(arm_recipe(config, runs[0]).merged())
        for arm in runs[1:]:
            other = flatten(arm_recipe(config, arm).merged())
            differing = sorted(k for k in set(first) | set(other) if first.get(k) != other.get(k))
            if not set(differing) <= {"model.lambda_cv", *SEED_KEYS}:
                raise ExperimentError(f"variant {variant}: the fits {arm.fit_job} and {runs[0].fit_job} differ in "
                                      f"{differing}, beyond lambda and seed")
