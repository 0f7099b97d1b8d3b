"""``scvc experiment``: parse, print, exit code over :mod:`scvc_lightning.experiment`."""

from __future__ import annotations

import argparse
import shlex
import sys

from scvc_lightning import experiment
from scvc_lightning.experiment import ExperimentError, load_experiment, run_experiment


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scvc experiment", description=experiment.__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="render, train reference + both arms, evaluate, compare, report")
    run.add_argument("config", help="experiment YAML, e.g. configs/experiment/heldout.yaml")
    run.add_argument("--out", required=True, help="experiment directory (one folder per stage + report.md)")
    run.add_argument("--official-tasks", default=None,
                     help="LIBERO-Plus task_classification.json (overrides the YAML's official_tasks)")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    from scvc_lightning.evaluation.bucketed import EvalConfigError
    from scvc_lightning.sim.render import RenderConfigError

    try:
        config = load_experiment(args.config, args.official_tasks)
        run_experiment(config, args.out, command="scvc experiment " + shlex.join(argv))
    except (ExperimentError, EvalConfigError, RenderConfigError) as exc:
        print(f"scvc experiment: {exc}", file=sys.stderr)
        return 2
    return 0
