"""``scvc protocol``: official buckets, the leak guard, the official marginal and a camera-sampling report.

    scvc protocol buckets [--tasks PATH] [--carve YAML] [--json] [--csv OUT] [--allow-unknown]
    scvc protocol check MANIFEST_OR_SHARDS [--carve YAML] [--json]
    scvc protocol fit-marginal [--tasks PATH] --out YAML [--carve YAML]
    scvc protocol sample --num N --seed S [--official PATH] [--heldout] [--jitter J] [--carve YAML]
                         [--families NAME ...] [--max-offset FIELD=D ...]

Exit codes: 0 success; 1 the check failed (a leak, or tasks that parse into no bucket without
``--allow-unknown``); 2 unusable input (missing file, invalid carve, malformed manifest).
``--carve`` defaults to the carve packaged with scvc_lightning (identical to ``configs/protocol/carve.yaml``).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from scvc_lightning.commands import EXIT_BAD_INPUT, fail
from scvc_lightning.data.schema import CAMERA_FIELDS
from scvc_lightning.errors import SCVCError
from scvc_lightning.protocol.buckets import assign_buckets
from scvc_lightning.protocol.carve import CarveSpec
from scvc_lightning.protocol.leak import read_rows, scan_rows
from scvc_lightning.protocol.marginal import MarginalError, describe_source, fit_marginal
from scvc_lightning.protocol.sampler import coverage_report, sample_heldout_cameras, sample_training_cameras
from scvc_lightning.protocol.tasks import load_official_tasks, packaged_classification

EXIT_OK, EXIT_FAILED = 0, 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scvc protocol", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    def carve_arg(p: argparse.ArgumentParser) -> None:
        p.add_argument("--carve", type=Path, default=None,
                       help="carve spec YAML (default: the packaged paper carve = configs/protocol/carve.yaml)")

    p = sub.add_parser("buckets", help="bucket the official camera tasks")
    p.add_argument("--tasks", type=Path, default=None,
                   help="LIBERO-Plus task_classification.json, or a text file with one task name per line "
                        "(default: the packaged copy of the benchmark's, protocol/data/README.md)")
    carve_arg(p)
    p.add_argument("--json", action="store_true", help='print {"buckets": {name: count}, "total": n, "unknown": [...]}')
    p.add_argument("--csv", type=Path, default=None, help="write one row per task with its parameters and bucket")
    p.add_argument("--allow-unknown", action="store_true",
                   help="exit 0 even if some names do not parse or fall in no bucket (they are still listed)")

    p = sub.add_parser("check", help="leak guard: no held-out camera value in any training row")
    p.add_argument("source", type=Path, help="pair-manifest .jsonl, or a shards directory with index.json")
    carve_arg(p)
    p.add_argument("--json", action="store_true", help="print the report as JSON")

    p = sub.add_parser("fit-marginal", help="fit the official camera marginal and save it as YAML")
    p.add_argument("--tasks", type=Path, default=None,
                   help="LIBERO-Plus task_classification.json or a name list (default: the packaged copy)")
    p.add_argument("--out", type=Path, required=True, help="output YAML (the shipped one: "
                   "src/scvc_lightning/protocol/official_marginal.yaml)")
    carve_arg(p)

    p = sub.add_parser("sample", help="draw cameras and print their coverage report as JSON")
    p.add_argument("--num", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--official", type=Path, default=None,
                   help="marginal YAML or task list (default: the packaged official marginal)")
    p.add_argument("--jitter", type=float, default=0.5, help="half-width of the dense-axis jitter")
    p.add_argument("--heldout", action="store_true", help="draw official held-out cameras instead of training ones")
    p.add_argument("--families", nargs="+", default=None, metavar="NAME",
                   help="training cameras from these perturbation families only (e.g. azimuth azimuth+elevation); "
                        "the render option cameras.train_families")
    p.add_argument("--max-offset", nargs="+", default=None, metavar="FIELD=D", type=_offset,
                   help="training cameras with |value - nominal| <= D along FIELD (e.g. azimuth=15); the render "
                        "option cameras.train_max_offset")
    carve_arg(p)
    return parser


def _offset(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        if not sep:
            raise ValueError
        return name, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give FIELD=D, e.g. azimuth=15") from None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        carve = CarveSpec.from_yaml(args.carve) if args.carve is not None else CarveSpec.default()
        return {"buckets": _buckets, "check": _check, "fit-marginal": _fit_marginal, "sample": _sample}[
            args.command](args, carve)
    except SCVCError as err:  # an invalid carve, task list, manifest or marginal
        return fail(f"scvc protocol {args.command}", err, EXIT_BAD_INPUT)
    except ValueError as err:  # a bad sampler argument (max_offset, jitter): named by the sampler
        if args.command != "sample":
            raise
        return fail(f"scvc protocol {args.command}", err, EXIT_BAD_INPUT)


def _task_file(args: argparse.Namespace) -> Path:
    return args.tasks if args.tasks is not None else packaged_classification()


def _buckets(args: argparse.Namespace, carve: CarveSpec) -> int:
    official = load_official_tasks(_task_file(args))
    assignment = assign_buckets(carve, official.tasks)
    problems = [(u.name, f"unparseable ({u.source}): {u.reason}") for u in official.unparsed]
    problems += [(u.task.name, u.reason) for u in assignment.unknown]
    if args.json:
        print(json.dumps({"buckets": assignment.counts, "total": assignment.total,
                          "unknown": [{"name": n, "reason": r} for n, r in problems]}, indent=2))
    else:
        width = max(len(n) for n in carve.bucket_names)
        print(f"{'bucket':<{width}}  {'tasks':>6}  {'cameras':>7}")
        for name, tasks in assignment.buckets.items():
            print(f"{name:<{width}}  {len(tasks):>6}  {len({t.camera for t in tasks}):>7}")
        print(f"{'total':<{width}}  {assignment.total:>6}")
    if args.csv is not None:
        _write_csv(args.csv, carve, official, assignment)
    if problems:
        print(f"{len(problems)} task name(s) could not be bucketed:", file=sys.stderr)
        for name, reason in problems:
            print(f"  {name}: {reason}", file=sys.stderr)
        if not args.allow_unknown:
            print("rerun with --allow-unknown to accept this", file=sys.stderr)
            return EXIT_FAILED
    return EXIT_OK


def _write_csv(path: Path, carve: CarveSpec, official, assignment) -> None:
    header = ["suite", "task_id", "name", "base_task", *CAMERA_FIELDS, "family", "bucket", "reason"]
    bucket_of_task = {id(t): name for name, tasks in assignment.buckets.items() for t in tasks}
    reason_of_task = {id(u.task): u.reason for u in assignment.unknown}
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        for t in official.tasks:
            writer.writerow([t.suite or "", "" if t.task_id is None else t.task_id, t.name, t.base_task,
                             *(f"{v:g}" for v in t.camera.as_list()), carve.family(t.camera),
                             bucket_of_task.get(id(t), ""), reason_of_task.get(id(t), "")])
        for u in official.unparsed:
            writer.writerow([u.suite or "", "", u.name, "", *[""] * len(CAMERA_FIELDS), "", "",
                             f"unparseable: {u.reason}"])


def _check(args: argparse.Namespace, carve: CarveSpec) -> int:
    report = scan_rows(carve, read_rows(args.source))
    summary = {
        "source": str(args.source), "ok": report.ok, "num_rows": report.num_rows, "num_train": report.num_train,
        "num_train_rollout": report.num_train_rollout, "num_heldout": report.num_heldout,
        "num_violations": len(report.violations), "offending_rows": report.offending_keys,
        "coverage": report.coverage,
    }
    if args.json:
        print(json.dumps({**summary, "violations": [str(v) for v in report.violations]}, indent=2))
    else:
        print(f"{args.source}: {report.num_rows} rows, {report.num_train} training rows checked "
              f"({report.num_train_rollout} rollout rows without a perturbed camera), "
              f"{report.num_heldout} held-out rows not checked")
        for band in carve.coverage:
            print(f"  coverage {band.name} ({band.axis} in {band.range}): {report.coverage[band.name]} training "
                  "rows with a perturbed camera")
    if report.violations:
        print(f"LEAK: {len(report.violations)} held-out value(s) in {len(report.offending_keys)} training row(s):",
              file=sys.stderr)
        for v in report.violations:
            print(f"  {v}", file=sys.stderr)
        return EXIT_FAILED
    if not args.json:
        print("OK: no held-out camera value in any training row")
    return EXIT_OK


def _fit_marginal(args: argparse.Namespace, carve: CarveSpec) -> int:
    official = load_official_tasks(_task_file(args))
    if official.unparsed:
        for u in official.unparsed:
            print(f"  {u.source}: {u.reason}", file=sys.stderr)
        print(f"{len(official.unparsed)} camera task name(s) do not parse; not fitting", file=sys.stderr)
        return EXIT_FAILED
    marginal = fit_marginal(carve, official.tasks, source=describe_source(_task_file(args)))
    marginal.save(args.out)
    families = ", ".join(f"{f.name} {f.num_tasks}" for f in marginal.families)
    print(f"wrote {args.out}: {marginal.num_tasks} tasks ({families})")
    return EXIT_OK


def _sample(args: argparse.Namespace, carve: CarveSpec) -> int:
    if args.heldout:
        if args.families is not None or args.max_offset is not None:
            raise MarginalError("--families / --max-offset narrow the training cameras; held-out cameras (--heldout) "
                                "are the official ones the carve does not train")
        cameras = sample_heldout_cameras(carve, args.num, args.seed, args.official)
    else:
        cameras = sample_training_cameras(carve, args.num, args.seed, args.official, jitter=args.jitter,
                                          families=args.families,
                                          max_offset=None if args.max_offset is None else dict(args.max_offset))
    print(json.dumps(coverage_report(cameras, carve), indent=2))
    return EXIT_OK

