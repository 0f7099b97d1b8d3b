"""``scvc report wrong-coordinate``: the on-model check of Proposition 2 (paper Sec. IV-C, "qualitative on-model check").

It trains three arms briefly on the same shards, each with its shipped config (``configs/method.yaml`` and the
arm's overlay) and the ``CovariantGuard`` callback, and plots their held-out covariant guard with
:mod:`scvc_lightning.report.guard_dashboard`:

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

import time
from pathlib import Path
from typing import Any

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
