"""``scvc report wrong-coordinate``: the on-model check of Proposition 2 (paper Sec. IV-C, "qualitative on-model check").

It trains three arms briefly on the same shards, each with its shipped config and the ``CovariantGuard``
callback, and plots their held-out covariant guard with :mod:`scvc_lightning.report.guard`:

    method            configs/method.yaml            consistency on the invariant block only (Eq. (1))
    control           configs/control.yaml           lambda 0: both branches supervised, no consistency
    wrong_coordinate  configs/wrong_coordinate.yaml  consistency also on the covariant future scene

Prediction (Proposition 2, method-notes "The covariant guard"): the wrong-coordinate arm's guard falls toward
1/(1 + 4 lambda) (paper: 0.18 after 2k steps at lambda 2 on the 2B model), while the method and the control stay
near 1. Each arm is ``scvc fit --config ARM.yaml`` in a child process, with only the training length, the
validation interval and (optionally) the guard's held-out batch cap changed, so the lambda ramp and everything
else keep their config defaults. The arms' logs land in ``OUT_ROOT/runs/<run name>/version_N`` (the configs'
relative logger ``save_dir`` resolves against ``OUT_ROOT``), and ``OUT_ROOT/summary.json`` records, per arm, the
command, wall time, steps and last guard value.

Exit status: 0 when the wrong-coordinate arm ends below both other arms and below its own first value, 1 when it
does not (the figures are written either way), 2 for bad arguments or a failed fit.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Sequence

ARMS: dict[str, str] = {"method": "method.yaml", "control": "control.yaml", "wrong_coordinate": "wrong_coordinate.yaml"}
GUARD_CLASS = "scvc_lightning.callbacks.CovariantGuard"


def derived_config(config: Path, out: Path, guard_max_batches: int | None) -> Path:
    """The arm's config, unchanged except for the CovariantGuard's ``max_batches`` (written to ``out``).

    Lightning's CLI replaces a list as a whole, so a callback's argument cannot be overridden on the command line;
    a copy of the config with that one value changed is the transparent way (the run saves it as config.yaml)."""
    import yaml

    if guard_max_batches is None:
        return config
    data = yaml.safe_load(config.read_text())
    callbacks = data.get("trainer", {}).get("callbacks") or []
    guards = [c for c in callbacks if isinstance(c, dict) and c.get("class_path") == GUARD_CLASS]
    if len(guards) != 1:
        raise ValueError(f"{config}: expected one {GUARD_CLASS} callback under trainer.callbacks, found {len(guards)}; "
                         "add it (see configs/method.yaml)")
    guards[0].setdefault("init_args", {})["max_batches"] = int(guard_max_batches)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(f"# {config.name} with CovariantGuard.max_batches = {guard_max_batches} "
                   "(scvc report wrong-coordinate)\n" + yaml.safe_dump(data, sort_keys=False))
    return out


def fit_command(config: Path, shards: Path, max_steps: int, val_check_interval: int) -> list[str]:
    """The ``scvc fit`` command line of one arm."""
    return [sys.executable, "-m", "scvc_lightning.cli", "fit", "--config", str(config), "--data.shards", str(shards),
            "--trainer.max_steps", str(max_steps), "--trainer.val_check_interval", str(val_check_interval),
            "--trainer.enable_progress_bar", "false"]


def _new_log_dirs(runs: Path, before: set[Path]) -> list[Path]:
    return sorted(p for p in runs.glob("*/version_*") if p.is_dir() and p not in before)


def run_arm(name: str, config: Path, shards: Path, out_root: Path, max_steps: int, val_check_interval: int,
            guard_max_batches: int | None) -> dict[str, Any]:
    """Train one arm in a child process (cwd ``out_root``); returns its summary entry."""
    config = derived_config(config, out_root / "configs" / f"{name}.yaml", guard_max_batches)
    runs = out_root / "runs"
    before = set(runs.glob("*/version_*"))
    cmd = fit_command(config, shards, max_steps, val_check_interval)
    log_path = out_root / f"{name}.log"
    start = time.perf_counter()
    with open(log_path, "w") as log:
        rc = subprocess.run(cmd, cwd=out_root, stdout=log, stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"}).returncode
    wall = time.perf_counter() - start
    if rc != 0:
        raise RuntimeError(f"arm {name!r} failed (exit {rc}); see {log_path}")
    log_dirs = _new_log_dirs(runs, before)
    if not log_dirs:
        raise RuntimeError(f"arm {name!r} wrote no logger directory under {runs}; see {log_path}")
    return {"arm": name, "config": str(config), "command": " ".join(cmd), "cwd": str(out_root),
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
    p.add_argument("--configs", default="configs", help="directory holding method.yaml, control.yaml, "
                   "wrong_coordinate.yaml (default: ./configs)")
    p.add_argument("--shards", default="shards", help="shard directory (index.json, with held-out shards)")
    p.add_argument("--out-root", default="runs/wrong_coordinate_check",
                   help="where the arms' runs/, logs, derived configs and summary.json go")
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
        missing = [str(configs / ARMS[a]) for a in args.arms if not (configs / ARMS[a]).exists()]
        if missing or not (shards / "index.json").exists():
            print(f"scvc report wrong-coordinate: missing {missing or [str(shards / 'index.json')]}; pass --configs "
                  "and --shards (run from the repository root for the defaults)", file=sys.stderr)
            return 2
        out_root.mkdir(parents=True, exist_ok=True)
        entries = []
        for arm in args.arms:
            print(f"training {arm} ({args.max_steps} steps, guard every {args.val_check_interval}) ...", flush=True)
            try:
                entries.append(run_arm(arm, configs / ARMS[arm], shards, out_root, args.max_steps,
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
