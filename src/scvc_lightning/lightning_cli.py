"""``scvc fit|validate|test|predict``: Lightning's ``LightningCLI`` over :class:`SCVCModule` and :class:`PairDataModule`.

Four things a plain ``LightningCLI`` gets wrong for this package's configs, and what :class:`SCVCLightningCLI`
does about them:

- **The run name.** ``configs/method.yaml`` names its loggers ``${model.frames}-...-lambda${model.lambda_cv}``, so the
  name follows an arm overlay. In ``omegaconf+`` mode interpolations resolve on the whole parsed namespace, where a
  subcommand nests the config under ``fit.``; an absolute ``${model.frames}`` then finds nothing. The parser runs
  with jsonargparse's ``omegaconf_absolute_to_relative_paths`` setting, which rewrites each absolute interpolation
  of a config file relative to that file's root as it loads, so the same YAML resolves with a subcommand
  (``scvc fit``) and without one (``lightning_cli(..., run=False)``).
- **One run, one folder.** A CSV and a TensorBoard logger each pick their next free ``version_N`` on their own, so
  the second lands one version after the first. Loggers of both kinds left at ``version: null`` get one shared
  version: the first that is free under every one of them.
- **Unpickling.** ``Trainer.fit``/``validate``/``test``/``predict`` read ``--ckpt_path`` with ``weights_only=None``,
  which torch before 2.6 takes as ``False``: a checkpoint could run the code it carries. The CLI sets
  ``weights_only`` to ``True`` unless ``--weights_only false`` says otherwise, so under every torch the package
  accepts such a checkpoint is refused.
- **Where it went.** After ``fit`` the run directory and the last checkpoint are named in
  :attr:`SCVCLightningCLI.summary` (``validate`` and ``test``: their run directory), the lines ``scvc`` prints last.

It also adds :class:`~scvc_lightning.callbacks.progress.StepProgressBar` when no config names a progress bar, and
silences, with the reasons below, the third-party messages that a plain run prints and a user can do nothing about.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import re
import warnings
from pathlib import Path
from typing import Any, Iterator

from lightning.pytorch.callbacks import Callback, ProgressBar
from lightning.pytorch.cli import LightningCLI
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from lightning.pytorch.utilities.rank_zero import rank_zero_only

_VERSIONED_LOGGERS = (CSVLogger, TensorBoardLogger)  # both write SAVE_DIR/NAME/version_N

# (message regex, category, why it is silenced): each one is printed by a plain `scvc fit` and is not actionable.
KNOWN_WARNINGS: tuple[tuple[str, type[Warning], str], ...] = (
    (r"Your `IterableDataset` has `__len__` defined", UserWarning,
     "PairDataModule's streams split shards by node and by worker and every rank yields exactly __len__ batches "
     "(tests/data/test_datamodule.py), which is the configuration the warning asks for; Lightning warns whenever "
     "an IterableDataset has a length"),
    (r"`isinstance\(treespec, LeafSpec\)` is deprecated", Warning,
     "Lightning 2.6's own pytree helper (lightning/pytorch/utilities/_pytree.py) calls an API torch 2.13 "
     "deprecates; nothing in this package or its configs uses it"),
    (r"It is recommended to use `self.log\('(val/action_mae|guard/)", UserWarning,
     "under DDP, the validation action metric and the guard are torchmetrics states reduced over every rank "
     "(dist_reduce_fx='sum') before they are logged, so each rank logs the global value; a second sync_dist "
     "reduction would add nothing"),
)
_TIP_PREFIX = "💡 Tip:"  # Lightning's advertisement of a cloud logger at every Trainer start; no network here


class _DropTips(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.getMessage()).startswith(_TIP_PREFIX)


@contextlib.contextmanager
def quiet_known_messages() -> Iterator[None]:
    """Silence :data:`KNOWN_WARNINGS` and Lightning's logger tip inside the block (and only there)."""
    tip_filter = _DropTips()
    lightning_log = logging.getLogger("lightning.pytorch.utilities.rank_zero")
    lightning_log.addFilter(tip_filter)
    try:
        with warnings.catch_warnings():
            for message, category, _reason in KNOWN_WARNINGS:
                warnings.filterwarnings("ignore", message=message, category=category)
            yield
    finally:
        lightning_log.removeFilter(tip_filter)


def _logger_class(class_path: str) -> type | None:
    module, _, name = class_path.rpartition(".")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):
        return None  # jsonargparse reports the bad class path itself


def _next_version(root: Path) -> int:
    found = [int(m.group(1)) for p in root.glob("version_*") if p.is_dir()
             and (m := re.fullmatch(r"version_(\d+)", p.name))]
    return max(found) + 1 if found else 0


def shared_version(loggers: list[Any]) -> int | None:
    """The version every CSV / TensorBoard logger entry of ``loggers`` gets, or None to leave them alone.

    ``loggers``: the parsed ``trainer.logger`` entries (``class_path`` / ``init_args``). None when fewer than two
    such loggers are configured or one of them states its own version.
    """
    roots = []
    for entry in loggers:
        class_path = getattr(entry, "class_path", None)
        cls = _logger_class(class_path) if isinstance(class_path, str) else None
        if cls is None or not issubclass(cls, _VERSIONED_LOGGERS):
            continue
        args = entry.init_args
        if args.get("version") is not None:
            return None
        name = args.get("name", "lightning_logs")
        roots.append(Path(args.get("save_dir", ".")) / (name or ""))
    if len(roots) < 2:
        return None
    return max(_next_version(root) for root in roots)


class SCVCLightningCLI(LightningCLI):
    """LightningCLI with one version folder per run, a step bar, and closing lines naming the outputs.

    ``summary``: the lines naming the run directory and the last checkpoint, filled on global rank 0 after ``fit``,
    ``validate`` or ``test`` (empty on other ranks); ``scvc`` prints them.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.summary: list[str] = []
        super().__init__(*args, **kwargs)

    def before_instantiate_classes(self) -> None:
        config = self.config[self.subcommand] if self.subcommand else self.config
        if self.subcommand and "weights_only" in config and config["weights_only"] is None:
            config["weights_only"] = True
        loggers = config.get("trainer", {}).get("logger")
        # ranks other than 0 write no logs; their version would only be a guess at rank 0's
        if isinstance(loggers, list) and rank_zero_only.rank == 0:
            version = shared_version(loggers)
            if version is not None:
                for entry in loggers:
                    cls = _logger_class(entry.class_path)
                    if cls is not None and issubclass(cls, _VERSIONED_LOGGERS):
                        entry.init_args["version"] = version

    def _instantiate_trainer(self, config: dict[str, Any], callbacks: list[Callback]) -> Any:
        listed = list(config.get("callbacks") or []) + list(callbacks)
        if config.get("enable_progress_bar", True) is not False and not any(
                isinstance(c, ProgressBar) for c in listed):
            from scvc_lightning.callbacks.progress import StepProgressBar

            callbacks = [*callbacks, StepProgressBar()]
        return super()._instantiate_trainer(config, callbacks)

    def _say_where(self, what: str) -> None:
        log_dir = self.trainer.log_dir  # a collective under DDP: every rank asks, rank 0 records
        if self.trainer.is_global_zero and log_dir is not None:
            self.summary.append(f"{what} run directory: {log_dir}")

    def after_fit(self) -> None:
        self._say_where("fit")
        callback = self.trainer.checkpoint_callback
        if self.trainer.is_global_zero and callback is not None:
            last = callback.last_model_path or callback.best_model_path
            self.summary.append(f"last checkpoint: {last}" if last
                                else "no checkpoint was written (ModelCheckpoint saved none)")

    def after_validate(self) -> None:
        self._say_where("validate")

    def after_test(self) -> None:
        self._say_where("test")


@contextlib.contextmanager
def relative_interpolation() -> Iterator[None]:
    """omegaconf interpolations in configs resolve relative to the key they are in (``${model.lambda_cv}`` from a
    logger's init_args), as `scvc fit` parses them."""
    from jsonargparse import set_parsing_settings

    try:  # the setting's getter is not public API; the setting itself is (jsonargparse >= 4.42)
        from jsonargparse._common import get_parsing_setting

        before = bool(get_parsing_setting("omegaconf_absolute_to_relative_paths"))
    except (ImportError, KeyError):
        before = False
    set_parsing_settings(omegaconf_absolute_to_relative_paths=True)
    try:
        yield
    finally:
        set_parsing_settings(omegaconf_absolute_to_relative_paths=before)


def lightning_cli(args: list[str] | None = None, run: bool = True) -> SCVCLightningCLI:
    """Build (and with ``run``, run) the CLI; ``args`` as LightningCLI takes them, None for ``sys.argv``."""
    from scvc_lightning.data.datamodule import PairDataModule
    from scvc_lightning.module import SCVCModule

    with quiet_known_messages(), relative_interpolation(), warnings.catch_warnings():
        # A caller in Python (scvc experiment, the tests) passes `args` on purpose while sys.argv holds its own
        # command line; LightningCLI warns about having both, which is what launch_fit means to do.
        warnings.filterwarnings("ignore", message=r"LightningCLI's args parameter is intended", category=UserWarning)
        return SCVCLightningCLI(
            SCVCModule,
            PairDataModule,
            args=args,
            run=run,
            parser_kwargs={"parser_mode": "omegaconf+"},
            save_config_kwargs={"overwrite": True},
            seed_everything_default=0,
        )
