"""``scvc experiment plan|run|power``: parse, print, exit code over :mod:`scvc_lightning.experiment`."""

from __future__ import annotations

import argparse
import dataclasses

from scvc_lightning import experiment
from scvc_lightning.commands import fail
from scvc_lightning.errors import SCVCError
from scvc_lightning.executor import ExecutionError
from scvc_lightning.experiment import Layout, load_experiment, plan, run_experiment
from scvc_lightning.jobs import describe
from scvc_lightning.report.power import PilotError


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
    power = sub.add_parser("power", help="choose a design from a pilot's spread: simulate the paired hierarchical "
                                         "interval of candidate designs (docs/experiment.md, 'Power before running')")
    power.add_argument("config", help="the pilot's experiment YAML")
    power.add_argument("--out", required=True, help="the pilot's experiment directory (its evaluations done)")
    power.add_argument("--bucket", help="the endpoint (default: c2_azimuth/extrap if primary, else the first primary)")
    power.add_argument("--lambda", dest="lambda_cv", type=float, help="the method arm (default: the variant's "
                                                                     "largest lambda)")
    power.add_argument("--variant", help="the recipe variant (default: the pilot's first)")
    power.add_argument("--seeds", default="3,4,5,6,8", help="candidate seeds per arm, comma-separated")
    power.add_argument("--cells", default="2,4,8", help="candidate camera cells (official tuples) per bucket")
    power.add_argument("--trials", default="5,10,20", help="candidate initial states per cell")
    power.add_argument("--checkpoints", default="1,2", help="candidate numbers of evaluated checkpoints")
    power.add_argument("--target", type=float, default=8.0, help="half-width to reach, points (default 8)")
    power.add_argument("--budget-hours", type=float, default=3.0, help="wall hours the design may cost (default 3)")
    power.add_argument("--arms", type=int, help="arms the experiment trains (default: the variant's lambdas)")
    power.add_argument("--parallel", type=int, help="jobs at a time (default: the pilot's executor.max_parallel)")
    power.add_argument("--arm-steps", type=int, help="steps each arm of the design trains (default: the pilot's); "
                                                      "a fit then costs the pilot's in proportion")
    power.add_argument("--components", choices=("pooled", "endpoint"), default="pooled",
                       help="the spread to plan with: the mean of every carve bucket's estimates (default; steadier "
                            "with few seeds) or the endpoint bucket's own")
    power.add_argument("--simulations", type=int, default=200, help="simulated experiments per design (200)")
    power.add_argument("--resamples", type=int, default=1000, help="bootstrap resamples per simulation (1000)")
    power.add_argument("--report-dir", help="where power.md/json/png go (default: OUT/power)")
    return parser


def _ints(text: str, flag: str) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        values = []
    if not values:
        raise PilotError(f"{flag} {text!r}: give comma-separated whole numbers, e.g. {flag} 3,4,5")
    return values


def power(config, args) -> int:
    from scvc_lightning.report.power import (candidate_designs, choose_design, estimate_components, pilot_costs,
                                             pilot_differences, pool_components, write_power)

    layout = Layout.of(config)
    variant = args.variant or next(iter(config.grid.variants))
    lambdas = config.grid.variants[variant].lambdas if variant in config.grid.variants else ()
    lambda_cv = args.lambda_cv if args.lambda_cv is not None else max(lambdas, default=0.0)
    bucket = args.bucket or ("c2_azimuth/extrap" if "c2_azimuth/extrap" in config.endpoints.primary
                             else config.endpoints.primary[0])
    jobs = {job.name: job for job in plan(config)}
    d, source = pilot_differences(config, layout, jobs, args.out, bucket=bucket, lambda_cv=lambda_cv,
                                  variant=variant)
    components = own = estimate_components(d)
    if args.components == "pooled":
        buckets = [b for b in source["buckets"] if b != bucket]
        parts = [own] + [estimate_components(pilot_differences(config, layout, jobs, args.out, bucket=b,
                                                               lambda_cv=lambda_cv, variant=variant)[0])
                         for b in buckets]
        components = pool_components(parts, own)
        source["pooled_buckets"] = [bucket, *buckets]
    costs = pilot_costs(layout, args.out, buckets=source["num_buckets"],
                        parallel=args.parallel or config.executor.max_parallel, arms=args.arms or len(lambdas),
                        nominal_trials=config.eval.nominal_trials if "nominal" in config.eval.suites else 0)
    if args.arm_steps is not None:
        if args.arm_steps < 1:
            raise PilotError(f"--arm-steps {args.arm_steps}: give the steps each arm trains, e.g. 10000")
        costs = dataclasses.replace(costs, fit_seconds=costs.fit_seconds * args.arm_steps / config.arms.steps)
    source["arm_steps"] = args.arm_steps or config.arms.steps
    designs = candidate_designs(_ints(args.seeds, "--seeds"), _ints(args.cells, "--cells"),
                                _ints(args.trials, "--trials"), _ints(args.checkpoints, "--checkpoints"))
    choice = choose_design(components, costs, designs, target=args.target, budget_hours=args.budget_hours,
                           simulations=args.simulations, resamples=args.resamples, confidence=config.stats.confidence,
                           seed=config.stats.seed, progress=True)
    summary = {"source": source, "components": components.to_dict(), "endpoint_components": own.to_dict(),
               "costs": dataclasses.asdict(costs), "choice": choice}
    paths = write_power(summary, args.report_dir or f"{args.out}/power")
    chosen = choice["chosen"]
    print(f"pilot {source['bucket']}, lambda {lambda_cv} ({args.components} components): seed sd "
          f"{components.seed ** 0.5:.1f}, cell sd {components.cell ** 0.5:.1f}, seed x cell sd "
          f"{components.seed_cell ** 0.5:.1f}, episode sd {components.episode ** 0.5:.1f} points")
    print(f"chosen: {chosen['seeds']} seeds x {chosen['cells']} cells x {chosen['trials']} trials x "
          f"{chosen['checkpoints']} checkpoints: half-width {chosen['simulated']['mean_half_width']:.1f} points "
          f"(coverage {chosen['simulated']['coverage']:.2f}), {chosen['wall_hours']:.2f} h"
          + ("" if choice["target_reached"] else f"; the target {args.target} is NOT reached within the budget"))
    print(f"in the experiment config: grid.seeds: {list(range(chosen['seeds']))}, eval.settings.tuples_per_bucket: "
          f"{chosen['cells']}, eval.settings.trials: {chosen['trials']}, arms.checkpoints: {chosen['checkpoints']} "
          "steps")
    print(f"report: {paths['markdown']}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = load_experiment(args.config)
        if args.command == "power":
            return power(config, args)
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
