"""``scvc experiment plan|run``: parse, print, exit code over :mod:`scvc_lightning.experiment`."""

from __future__ import annotations

import argparse
import dataclasses

from scvc_lightning import experiment
from scvc_lightning.commands import fail
from scvc_lightning.errors import SCVCError
from scvc_lightning.executor import ExecutionError
from scvc_lightning.experiment import load_experiment, plan, run_experiment
from scvc_lightning.jobs import describe


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scvc experiment", description=experiment.__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    show = sub.add_parser("plan", help="list the jobs (fits, evaluations, report), their cost and status")
    show.add_argument("config", help="experiment YAML, e.g. configs/experiment/grid_lift.yaml")
    show.add_argument("--out", default=None, help="experiment directory: also say which jobs are done")
    show.add_argument("--all", action="store_true", help="one line per job (default: the counts per kind)")
    run = sub.add_parser("run", help="submit every job that is not done (submitit), then write the report")
    run.add_argument("config", help="experiment YAML, e.g. configs/experiment/grid_smoke.yaml")
    run.add_argument("--out", required=True, help="experiment directory (one folder per job + report.md)")
    run.add_argument("--executor", choices=("local", "slurm"), help="override executor.kind")
    run.add_argument("--max-parallel", type=int, help="override executor.max_parallel")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = load_experiment(args.config)
        if args.command == "plan":
            jobs = plan(config)
            summary = describe(jobs, args.out)
            if args.all:
                print("\n".join(summary.lines))
            for kind, counts in summary.counts.items():
                print(f"{kind:<16} {sum(counts.values()):>5} jobs: " + ", ".join(f"{n} {s}" for s, n in
                                                                                counts.items() if n))
            print(f"{len(jobs)} jobs; `scvc experiment run {args.config} --out DIR` submits those not done")
            return 0
        overrides = {k: v for k, v in (("kind", args.executor), ("max_parallel", args.max_parallel)) if v is not None}
        if overrides:
            config = dataclasses.replace(config, executor=dataclasses.replace(config.executor, **overrides))
        report = run_experiment(config, args.out, log=print)
        print(f"report: {report}")
    except ExecutionError as exc:  # a job failed: its log names why
        return fail("scvc experiment", exc, 1)
    except SCVCError as exc:
        return fail("scvc experiment", exc)
    return 0
