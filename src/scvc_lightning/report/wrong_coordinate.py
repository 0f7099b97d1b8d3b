"""``scvc report wrong-coordinate``: the on-model check of Proposition 2 (paper Sec. IV-C, "qualitative on-model check").

It trains three arms briefly on the same shards, each with its shipped config (``configs/method.yaml`` and the
arm's overlay) and the ``CovariantGuard`` callback, and plots their held-out covariant guard with
:mod:`scvc_lightning.report.guard`:

    method            method.yaml                              consistency on the invariant block only (Eq. (1))
    control           method.yaml + arms/control.yaml          lambda 0: both branches supervised, no consistency
    wrong_coordinate  method.yaml + arms/wrong_coordinate.yaml consistency also on the covariant future scene

Prediction (Proposition 2, method-notes "The covariant guard"): the wrong-coordinate arm's guard falls toward
1/(1 + 4 lambda) (paper: 0.18 after 2k steps at lambda 2 on the 2B model), while the method and the control stay
near 1. Each arm is ``scvc fit --config method.yaml [--config arms/ARM.yaml]`` in a child process
(:func:`scvc_lightning.fitting.launch_fit`), with only the training length, the validation interval and
(optionally) the guard's held-out batch cap changed, so the lambda ramp and everything
else keep their config defaults. The arms' logs land in ``OUT_ROOT/runs/<run name>/version_N`` (the configs'
relative logger ``save_dir`` resolves against ``OUT_ROOT``), and ``OUT_ROOT/summary.json`` records, per arm, the
command, wall time, steps and last guard value.

Exit status: 0 when the wrong-coordinate arm ends below both other arms and below its own first value, 1 when it
does not (the figures are written either way), 2 for bad arguments or a failed fit.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from scvc_lightning.fitting import launch_fit

BASE = "method.yaml"
# arm -> its overlays on BASE, relative to the configs directory
ARMS: dict[str, list[str]] = {"method": [], "control": ["arms/control.yaml"],
                              "wrong_coordinate": ["arms/wrong_coordinate.yaml"]}
GUARD_CLASS = "scvc_lightning.callbacks.CovariantGuard"


def arm_configs(configs: Path, arm: str) -> list[Path]:
    """The ``--config`` files of ``arm``, in order: the method config, then the arm's overlays."""
    return [configs / BASE, *(configs / overlay for overlay in ARMS[arm])]


def fit_args(shards: Path, max_steps: int, val_check_interval: int) -> list[str]:
    """The dotted ``scvc fit`` arguments every arm gets after its configs."""
    return ["--data.shards", str(shards), "--trainer.max_steps", str(max_steps),
            "--trainer.val_check_interval", str(val_check_interval), "--trainer.enable_progress_bar", "false"]


def _new_log_dirs(runs: Path, before: set[Path]) -> list[Path]:
    return sorted(p for p in runs.glob("*/version_*") if p.is_dir() and p not in before)


def run_arm(name: str, configs: list[Path], shards: Path, out_root: Path, max_steps: int, val_check_interval: int,
            guard_max_batches: int | None) -> dict[str, Any]:
    """Train one arm in a child process (cwd ``out_root``); returns its summary entry.

    With ``guard_max_batches`` the configs' callbacks list, with only the guard's ``max_batches`` changed, goes
    into ``OUT_ROOT/configs/<arm>.yaml`` as one more ``--config`` (the run saves the result as config.yaml)."""
    runs = out_root / "runs"
    before = set(runs.glob("*/version_*"))
    callback_args = None if guard_max_batches is None else {GUARD_CLASS: {"max_batches": int(guard_max_batches)}}
    log_path = out_root / f"{name}.log"
    start = time.perf_counter()
    try:
        run = launch_fit(configs, callback_args=callback_args, overlay_path=out_root / "configs" / f"{name}.yaml",
                         args=fit_args(shards, max_steps, val_check_interval), log=log_path, cwd=out_root)
    except RuntimeError as exc:
        raise RuntimeError(f"arm {name!r}: {exc}") from exc
    wall = time.perf_counter() - start
    log_dirs = _new_log_dirs(runs, before)
    if not log_dirs:
        raise RuntimeError(f"arm {name!r} wrote no logger directory under {runs}; see {log_path}")
    return {"arm": name, "configs": [str(c) for c in configs], "command": " ".join(run.command), "cwd": str(out_root),
            "wall_s": round(wall, 1), "max_steps": max_steps, "val_check_interval": val_check_interval,
            "log_dirs": [str(p) for p in log_dirs]}


def verdict(last: dict[str, float], first: dict[str, float]) -> tuple[bool, str]:
    """Did the wrong-coordinate arm fall below both others and below where it started?"""
    wc = last["wrong_coordinate"]
    others = {k: v for k, v in last.items() if k != "wrong_coordinate"}
    below_others = all(wc < v for v in others.values())
    fell = wc < first["wrong_coordinate"]
    ok = below_others and fell
    text = (f"wrong_coordinate ends at {wc:.3f} (first {first['wrong_coordinate']:.3f}); "
            + ", ".join(f"{k} at {v:.3f}" for k, v in others.items())
            + (": it falls below both" if ok else ": it does NOT fall below both other arms and its start"))
    return ok, text


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scvc report wrong-coordinate", description=__doc__,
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
    args = _parser().parse_args(list(sys.argv[1:] if argv is None else argv))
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
            except (RuntimeError, ValueError) as exc:
                print(f"scvc report wrong-coordinate: {exc}", file=sys.stderr)
                return 2
            summary_path.write_text(json.dumps({"arms": entries}, indent=2))
    from scvc_lightning.report.guard import GuardLogError, load_guard_runs, plot_guard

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
    except GuardLogError as exc:
        print(f"scvc report wrong-coordinate: {exc}", file=sys.stderr)
        return 2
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
