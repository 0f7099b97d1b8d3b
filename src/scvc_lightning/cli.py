"""The ``scvc`` command.

``scvc fit|validate|test|predict`` is Lightning's own ``LightningCLI`` over :class:`SCVCModule` and
:class:`PairDataModule` in ``omegaconf+`` parser mode (:mod:`scvc_lightning.lightning_cli`): configs can
interpolate, and the interpolations resolve after every ``--config`` and dotted argument is merged, so the run name
that ``configs/method.yaml`` builds from ``${model.lambda_cv}`` follows an arm overlay such as
``configs/arms/control.yaml``. Every other subcommand is a
module of :mod:`scvc_lightning.commands` with ``build_parser()`` and ``main(argv: list[str] | None) -> int``, over
the library module that owns its concept; this file only dispatches, and imports each lazily so that
``scvc protocol buckets`` never imports robosuite or Lightning.

An error of the package (:class:`~scvc_lightning.errors.SCVCError`) that reaches this file from any subcommand,
LightningCLI's included, ends the command with one line ``scvc <verb>: <message>`` on stderr and exit code 2; the
traceback is printed above it only with ``SCVC_DEBUG=1`` or ``scvc --debug <verb> ...``
(:func:`scvc_lightning.commands.fail`).
"""

from __future__ import annotations

import importlib
import os
import sys

from scvc_lightning.commands import DEBUG_ENV, fail
from scvc_lightning.errors import SCVCError

LIGHTNING_SUBCOMMANDS = ("fit", "validate", "test", "predict")

# subcommand -> (module, one-line help)
TOOL_SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "render": ("scvc_lightning.commands.render", "render episodes and same-state pair shards from robosuite"),
    "protocol": ("scvc_lightning.commands.protocol", "carve spec, official buckets, leak guard"),
    "eval": ("scvc_lightning.commands.eval", "closed-loop bucketed evaluation of a checkpoint"),
    "compare": ("scvc_lightning.commands.compare", "paired task bootstrap of two evaluation runs"),
    "export": ("scvc_lightning.commands.export", "a training checkpoint as an inference checkpoint + provenance"),
    "report": ("scvc_lightning.commands.report", "guard dashboard, ghosting figure, on-model wrong-coordinate check"),
    "verify": ("scvc_lightning.commands.verify", "runnable checks of the paper's claims"),
    "liberoplus": ("scvc_lightning.commands.liberoplus", "set up the LIBERO-Plus extra (config, assets link)"),
    "demos": ("scvc_lightning.commands.demos", "scripted LIBERO demonstrations in LIBERO's HDF5 format"),
    "bench": ("scvc_lightning.commands.bench", "performance benchmarks"),
    "experiment": ("scvc_lightning.commands.experiment", "the held-out viewpoint experiment end to end"),
    "convert": ("scvc_lightning.commands.convert", "the released Cosmos Policy checkpoint as a diffusers directory"),
    "embed": ("scvc_lightning.commands.embed", "instruction text embeddings (T5 or the release's) into a cache"),
}


def _usage() -> str:
    lines = ["usage: scvc [--debug] <subcommand> [options]", "", "training (LightningCLI):"]
    lines += [f"  {name:<11}Lightning's {name} on SCVCModule + PairDataModule" for name in LIGHTNING_SUBCOMMANDS]
    lines += ["", "tools:"]
    lines += [f"  {name:<11}{help_}" for name, (_, help_) in TOOL_SUBCOMMANDS.items()]
    lines += ["", "Run `scvc <subcommand> --help` for its options. --debug (or SCVC_DEBUG=1) shows the traceback of an",
              "error the package reports in one line."]
    return "\n".join(lines)


def lightning_cli(args: list[str] | None = None, run: bool = True):
    """Build the LightningCLI (:mod:`scvc_lightning.lightning_cli`); ``args`` as LightningCLI takes them
    (subcommand first when ``run``), None for ``sys.argv``."""
    from scvc_lightning.lightning_cli import lightning_cli as build

    return build(args, run=run)


def _close_process_group() -> None:
    """Destroy the DDP process group a strategy left open. Lightning keeps it for reuse after ``fit``; left to the
    interpreter's exit, gloo's worker threads are torn down unjoined and one exit in six aborted here with
    "terminate called without an active exception" (SIGABRT) after a successful fit (2 CPU ranks,
    tests/scale/test_strategies.py)."""
    torch = sys.modules.get("torch")
    if torch is not None and torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


def main(argv: list[str] | None = None) -> int:
    from_command_line = argv is None
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--debug"]:  # before the subcommand, so that it can clash with no subcommand's options
        os.environ[DEBUG_ENV] = "1"
        argv, from_command_line = argv[1:], False
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name = argv[0]
    if name not in LIGHTNING_SUBCOMMANDS and name not in TOOL_SUBCOMMANDS:
        print(f"scvc: unknown subcommand {name!r}.\n\n{_usage()}", file=sys.stderr)
        return 2
    try:
        if name in LIGHTNING_SUBCOMMANDS:
            try:
                cli = lightning_cli(None if from_command_line else argv)
            finally:
                _close_process_group()
            for line in cli.summary:
                print(line)
            return 0
        module = importlib.import_module(TOOL_SUBCOMMANDS[name][0])
        return int(module.main(argv[1:]) or 0)
    except SCVCError as err:
        return fail(f"scvc {name}", err)


if __name__ == "__main__":
    sys.exit(main())
