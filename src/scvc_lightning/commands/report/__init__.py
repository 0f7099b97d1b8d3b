"""``scvc report guard|ghosting|wrong-coordinate|curve``: the shrinkage-guard figures (paper Sec. IV-C, Fig. 4).

    guard             held-out covariant guard against step for several runs, with 1/(1+4 lambda) (docs/guard.md)
    ghosting          decoded future-scene predictions of two checkpoints under both views (Fig. 4)
    wrong-coordinate  train method / control / wrong-coordinate briefly and plot their guard
    curve             closed-loop success against training step from several `scvc eval` runs

Exit status: 0 on success, 1 when a check does not come out as predicted (wrong-coordinate), 2 for bad arguments
or missing inputs. Each subcommand is a module of this package over its library module in
:mod:`scvc_lightning.report`; this file only dispatches.
"""

from __future__ import annotations

import importlib
import sys
from typing import Sequence

from scvc_lightning.commands import fail
from scvc_lightning.errors import SCVCError

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "guard": ("scvc_lightning.commands.report.guard", "guard ratio against step for several runs (PNG or HTML)"),
    "ghosting": ("scvc_lightning.commands.report.ghosting", "decoded future scenes of two checkpoints, both views"),
    "wrong-coordinate": ("scvc_lightning.commands.report.wrong_coordinate",
                         "train the three arms briefly and plot their held-out guard"),
    "curve": ("scvc_lightning.commands.report.curve", "closed-loop success against training step (Wilson intervals)"),
}


def _usage() -> str:
    lines = ["usage: scvc report <subcommand> [options]", ""]
    lines += [f"  {name:<18}{help_}" for name, (_, help_) in SUBCOMMANDS.items()]
    lines += ["", "Run `scvc report <subcommand> --help` for its options."]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] not in SUBCOMMANDS:
        print(f"scvc report: unknown subcommand {argv[0]!r}.\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[argv[0]][0])
    try:
        return int(module.main(argv[1:]) or 0)
    except SCVCError as err:  # one the report's own command leaves to its dispatcher
        return fail(f"scvc report {argv[0]}", err)

