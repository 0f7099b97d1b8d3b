"""``scvc report wrong-coordinate``: parse, print, exit code over :mod:`scvc_lightning.report.wrong_coordinate`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

from scvc_lightning.commands import fail
from scvc_lightning.errors import SCVCError
from scvc_lightning.report import wrong_coordinate
from scvc_lightning.report.wrong_coordinate import ARMS, arm_configs, run_arm, verdict


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scvc report wrong-coordinate", description=wrong_coordinate.__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", default="configs", help="directory holding method.yaml, arms/control.yaml, "
                   "arms/wrong_coordinate.yaml (default: ./configs)")
    p.add_argument("--shards", default="shards", help="shard directory (index.json, with held-out shards)")
    p.add_argument("--out-root", default="runs/wrong_coordinate_check",
                   help="where the arms' runs/, logs, guard-cap overlays and summary.json go")
    p.add_argument("--figure", default=None, help="guard figure (.png or .html); default OUT_ROOT/guard.png")
    p.add_argument("--max-steps", type=int, default=250)
    p.add_argument("--val-check-interval", type=int, default=50)
    p.add_argument("--guard-max-batches", type=int, default=None,
                   help="cap on the guard's held-out batches per evaluation (default: the config's, i.e. all)")
    p.add_argument("--arms", nargs="+", choices=sorted(ARMS), default=list(ARMS))
    p.add_argument("--plot-only", action="store_true",
                   help="skip training; plot the arms recorded in OUT_ROOT/summary.json")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    out_root = Path(args.out_root).resolve()
    summary_path = out_root / "summary.json"
    if args.max_steps < 1 or args.val_check_interval < 1 or args.val_check_interval > args.max_steps:
        print("scvc report wrong-coordinate: need 1 <= --val-check-interval <= --max-steps", file=sys.stderr)
        return 2
    if args.plot_only:
        if not summary_path.exists():
            print(f"scvc report wrong-coordinate: --plot-only needs {summary_path} from an earlier run",
                  file=sys.stderr)
            return 2
        entries = json.loads(summary_path.read_text())["arms"]
    else:
        configs, shards = Path(args.configs).resolve(), Path(args.shards).resolve()
        missing = sorted({str(c) for a in args.arms for c in arm_configs(configs, a) if not c.exists()})
        if missing or not (shards / "index.json").exists():
            print(f"scvc report wrong-coordinate: missing {missing or [str(shards / 'index.json')]}; pass --configs "
                  "and --shards (run from the repository root for the defaults)", file=sys.stderr)
            return 2
        out_root.mkdir(parents=True, exist_ok=True)
        entries = []
        for arm in args.arms:
            print(f"training {arm} ({args.max_steps} steps, guard every {args.val_check_interval}) ...", flush=True)
            try:
                entries.append(run_arm(arm, arm_configs(configs, arm), shards, out_root, args.max_steps,
                                       args.val_check_interval, args.guard_max_batches))
            except (SCVCError, RuntimeError, ValueError) as exc:  # RuntimeError: a failed fit, naming its log
                return fail("scvc report wrong-coordinate", exc)
            summary_path.write_text(json.dumps({"arms": entries}, indent=2))
    from scvc_lightning.report.guard_dashboard import load_guard_runs, plot_guard

    figure = Path(args.figure) if args.figure else out_root / "guard.png"
    labelled = []
    first: dict[str, float] = {}
    last: dict[str, float] = {}
    try:
        for entry in entries:
            runs = load_guard_runs([Path(p) for p in entry["log_dirs"]])
            run = runs[0]
            run.label = entry["arm"]
            labelled.append(run)
            first[entry["arm"]], last[entry["arm"]] = float(run.values[0]), float(run.values[-1])
            entry.update(first_guard=first[entry["arm"]], last_guard=last[entry["arm"]],
                         last_step=int(run.steps[-1]), reference=run.reference)
    except SCVCError as exc:  # a guard log that cannot be read (GuardLogError)
        return fail("scvc report wrong-coordinate", exc)
    plot_guard(labelled, figure, per_sigma=True, title="held-out guard: method, control, wrong coordinate")
    summary_path.write_text(json.dumps({"arms": entries}, indent=2))
    print(f"{'arm':<18}{'steps':>7}{'wall s':>9}{'first':>9}{'last':>9}{'1/(1+4l)':>10}")
    for e in entries:
        print(f"{e['arm']:<18}{e['last_step']:>7}{e.get('wall_s', float('nan')):>9.1f}{e['first_guard']:>9.3f}"
              f"{e['last_guard']:>9.3f}{e['reference']:>10.3f}")
    print(f"figure: {figure}\nsummary: {summary_path}")
    if "wrong_coordinate" not in last or len(last) < 2:
        return 0
    ok, text = verdict(last, first)
    print(("AS PREDICTED: " if ok else "NOT AS PREDICTED: ") + text)
    return 0 if ok else 1
