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

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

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
