"""The one way the package launches ``scvc fit``: configs in order, an overlay, dotted arguments, callback arguments.

``scvc experiment``, ``scvc report wrong-coordinate`` and ``scvc bench`` all train through :func:`launch_fit`,
which runs :func:`scvc_lightning.cli.lightning_cli` with the same arguments a user would type::

    scvc fit --config A.yaml --config B.yaml [--config OVERLAY.yaml] [--trainer.max_steps 4 ...] [--ckpt_path X]

LightningCLI merges several ``--config`` in order, and a dotted argument overrides a single value, but a list
(``trainer.callbacks``) is replaced as a whole and its entries cannot be reached by a dotted argument. To change
one callback's argument (the covariant guard's ``max_batches``, the checkpoint's ``dirpath``) the caller names the
callback's class in ``callback_args``: the callbacks list of the last config that states one is copied into the
overlay with those arguments merged into that entry's ``init_args``, so everything else stays as configured and
the run's saved ``config.yaml`` shows the result.
"""

from __future__ import annotations

import contextlib
import copy
import io
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import yaml

from scvc_lightning.errors import SCVCError


class FitConfigError(SCVCError, ValueError):
    """A fit that cannot be launched as asked; the message names the config, the callback and the fix."""


@dataclass(frozen=True)
class FitRun:
    """What :func:`launch_fit` ran: the ``scvc fit`` arguments and, in this process, the checkpoint it wrote last.

    argv: the arguments after ``scvc`` (``["fit", "--config", ...]``).
    command: the command line that ran them (``scvc ...`` in this process, the child's ``python -m ...``).
    checkpoint: the ``ModelCheckpoint``'s ``last.ckpt`` (or, without ``save_last``, its latest file); None for a
        child-process fit or a run without a checkpoint callback.
    """

    argv: list[str]
    command: list[str]
    checkpoint: Path | None


def callbacks_of(configs: Sequence[str | Path]) -> list[Any]:
    """``trainer.callbacks`` as LightningCLI resolves it from ``configs``: the list of the last config stating one."""
    callbacks: list[Any] = []
    for config in configs:
        data = yaml.safe_load(Path(config).read_text()) or {}
        if "callbacks" in (data.get("trainer") or {}):
            callbacks = data["trainer"]["callbacks"] or []
    return copy.deepcopy(callbacks)


def with_callback_args(callbacks: list[Any], callback_args: Mapping[str, Mapping[str, Any]],
                       where: str) -> list[Any]:
    """``callbacks`` with ``callback_args[class_path]`` merged into the ``init_args`` of that one entry."""
    out = copy.deepcopy(callbacks)
    for class_path, args in callback_args.items():
        entries = [c for c in out if isinstance(c, Mapping) and c.get("class_path") == class_path]
        if len(entries) != 1:
            raise FitConfigError(f"{where}: expected one {class_path} callback under trainer.callbacks, found "
                                 f"{len(entries)}; add it (see configs/method.yaml)")
        entries[0]["init_args"] = {**(entries[0].get("init_args") or {}), **dict(args)}
    return out


def fit_argv(configs: Sequence[str | Path], *, overlay: Mapping[str, Any] | None = None,
             callback_args: Mapping[str, Mapping[str, Any]] | None = None, overlay_path: str | Path | None = None,
             args: Sequence[str] = (), ckpt_path: str | Path | None = None) -> list[str]:
    """The ``scvc fit`` arguments of one run; writes the overlay (``overlay`` + callback edits) to ``overlay_path``.

    configs: fit configs in the order LightningCLI merges them (later wins).
    overlay: a nested mapping merged last, as one more ``--config``; a list in it replaces the configs' list.
    callback_args: ``{class_path: init_args}`` merged into that callback of the resolved ``trainer.callbacks``
        (``overlay``'s own list when it states one, otherwise the configs').
    args: dotted LightningCLI arguments after the configs (``["--trainer.max_steps", "4"]``).
    """
    overlay = copy.deepcopy(dict(overlay or {}))
    if callback_args:
        trainer = overlay.setdefault("trainer", {})
        base = trainer["callbacks"] if "callbacks" in trainer else callbacks_of(configs)
        where = "the overlay" if "callbacks" in trainer else ", ".join(str(c) for c in configs)
        trainer["callbacks"] = with_callback_args(base, callback_args, where)
    argv = ["fit"]
    for config in configs:
        argv += ["--config", str(config)]
    if overlay:
        if overlay_path is None:
            raise FitConfigError("an overlay or callback_args needs overlay_path, the file the overlay is written to")
        overlay_path = Path(overlay_path)
        overlay_path.parent.mkdir(parents=True, exist_ok=True)
        overlay_path.write_text(yaml.safe_dump(overlay, sort_keys=False))
        argv += ["--config", str(overlay_path)]
    argv += list(args)
    if ckpt_path is not None:
        argv += ["--ckpt_path", str(ckpt_path)]
    return argv


def launch_fit(configs: Sequence[str | Path], *, overlay: Mapping[str, Any] | None = None,
               callback_args: Mapping[str, Mapping[str, Any]] | None = None, overlay_path: str | Path | None = None,
               args: Sequence[str] = (), ckpt_path: str | Path | None = None, quiet: bool = False,
               log: str | Path | None = None, cwd: str | Path | None = None) -> FitRun:
    """Run ``scvc fit`` (arguments as :func:`fit_argv`).

    In this process by default (``quiet`` hides its stdout). With ``log``, in a child process
    ``python -m scvc_lightning.cli`` started in ``cwd`` (relative paths in the configs, such as a logger's
    ``save_dir``, resolve there), its stdout and stderr written to ``log``; raises ``RuntimeError`` naming the log
    when it fails.
    """
    argv = fit_argv(configs, overlay=overlay, callback_args=callback_args, overlay_path=overlay_path, args=args,
                    ckpt_path=ckpt_path)
    if log is not None:
        cmd = [sys.executable, "-m", "scvc_lightning.cli", *argv]
        with open(log, "w") as f:
            rc = subprocess.run(cmd, cwd=cwd, stdout=f, stderr=subprocess.STDOUT,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"}).returncode
        if rc != 0:
            raise RuntimeError(f"scvc fit failed (exit {rc}); see {log}")
        return FitRun(argv, cmd, None)
    if cwd is not None:
        raise FitConfigError("cwd applies to a child-process fit only (pass log as well)")
    from scvc_lightning.lightning_cli import lightning_cli

    with contextlib.redirect_stdout(io.StringIO()) if quiet else contextlib.nullcontext():
        cli = lightning_cli(argv)
    callback = cli.trainer.checkpoint_callback
    path = None if callback is None else (callback.last_model_path or callback.best_model_path or None)
    return FitRun(argv, ["scvc", *argv], None if path is None else Path(path))
