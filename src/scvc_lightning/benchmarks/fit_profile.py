"""Where a two-view fit step's time goes: a real ``scvc fit`` of the method, timed phase by phase.

Usage: ``python -m scvc_lightning.benchmarks.fit_profile [--shards shards] [--steps 100] [--config ...]``; the
``scvc bench`` row "fit step, two-view" runs the same measurement. The fit is the one ``scvc fit`` runs (the
configs in order, Lightning's own loop, loggers, checkpointing, EMA and the covariant guard), with Lightning's
:class:`~lightning.pytorch.profilers.SimpleProfiler` for the phases inside a step and :class:`FitPhaseTimer`
for the wall clock around them:

- compute: Lightning's ``run_training_batch`` (forward of both views, backward, clipping, AdamW);
- data: ``train_dataloader_next`` (the DataModule's batch, including a worker's wait);
- EMA and checkpoints: those callbacks' hooks;
- validation: the whole validation loop (``val/*`` and the guard), reported per validation and amortised over
  the interval the configs set (a validation every ``val_check_interval`` steps);
- the guard: :class:`~scvc_lightning.callbacks.CovariantGuard`'s ``on_validation_epoch_end`` (inside validation);
- loop and logging: the rest of the fit loop's wall time (hooks, ``self.log``, the loggers' writes).

The first steps (``--warmup``) are left out of the per-step figures: they include allocation and the first
batch's shard opening.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

import lightning as L
from lightning.pytorch.callbacks import Callback

TIMER = "scvc_lightning.benchmarks.fit_profile.FitPhaseTimer"
GOAL_OVERHEAD_SHARE = 0.15  # issue 19: no phase beside compute above 15% of a step


class FitPhaseTimer(Callback):
    """Wall clock of a fit, written as JSON to ``out`` at the end: per-step times of steps after ``warmup``, each
    validation's duration, and the SimpleProfiler's durations when the trainer has one."""

    def __init__(self, out: str, warmup: int = 5) -> None:
        self.out, self.warmup = out, warmup
        self.step_starts: list[float] = []
        self.validations: list[float] = []
        self._val_start = 0.0
        self._train_start = self._train_end = 0.0

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._train_start = time.perf_counter()

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any,
                             batch_idx: int) -> None:
        self.step_starts.append(time.perf_counter())

    def on_validation_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._val_start = time.perf_counter()

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.sanity_checking:
            self.validations.append(time.perf_counter() - self._val_start)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._train_end = time.perf_counter()
        profiler = trainer.profiler
        durations = {k: list(v) for k, v in getattr(profiler, "recorded_durations", {}).items()}
        record = {"train_seconds": self._train_end - self._train_start, "step_starts": self.step_starts,
                  "validations": self.validations, "warmup": self.warmup, "durations": durations,
                  "val_check_interval": trainer.val_check_interval, "global_step": trainer.global_step}
        if trainer.is_global_zero:
            Path(self.out).write_text(json.dumps(record))


@dataclass
class FitProfile:
    """Seconds per training step of one fit, by phase (steps after the warm-up), and per validation."""

    steps: int
    step_s: float                 # wall clock per step without validation, mean of the timed steps
    compute_s: float
    data_s: float
    ema_s: float
    checkpoint_s: float
    loop_logging_s: float
    validation_s: float           # one validation loop (val/* metrics and the guard)
    guard_s: float                # the guard's share of one validation
    val_every: int                # the configs' val_check_interval

    @property
    def amortised_step_s(self) -> float:
        """A step with its share of validation: what a long fit of these configs spends per step."""
        return self.step_s + self.validation_s / self.val_every

    def shares(self) -> dict[str, float]:
        """Each phase as a share of :attr:`amortised_step_s` (validation and guard amortised)."""
        total = self.amortised_step_s
        return {"compute": self.compute_s / total, "data": self.data_s / total, "EMA": self.ema_s / total,
                "checkpoints": self.checkpoint_s / total, "loop and logging": self.loop_logging_s / total,
                "validation (incl. guard)": self.validation_s / self.val_every / total,
                "guard": self.guard_s / self.val_every / total}

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "amortised_step_s": self.amortised_step_s, "shares": self.shares()}


def _hook_records(durations: dict[str, list[float]], callback: str) -> list[float]:
    """Seconds of ``callback``'s ``on_train_batch_end`` step by step (one record per step; zeros when absent)."""
    names = [n for n in durations if n.startswith("[Callback]") and callback in n and n.endswith(".on_train_batch_end")]
    length = max((len(durations[n]) for n in names), default=0)
    return [sum(durations[n][i] for n in names if i < len(durations[n])) for i in range(length)]


def summarise(record: dict[str, Any]) -> FitProfile:
    """The phases of a :class:`FitPhaseTimer` record, in mean seconds per step over the steps after the warm-up.

    Step ``k``'s wall clock runs from its batch start to the next one's. It holds step ``k``'s training batch and
    batch-end hooks and the fetch of batch ``k + 1``, so each phase is taken from the same steps as the wall clock
    (gaps that hold a validation are measured as validations instead, :attr:`FitPhaseTimer.validations`), and the
    loop and logging share is what remains of those same steps."""
    starts, warmup, durations = record["step_starts"], record["warmup"], record["durations"]
    if len(starts) <= warmup + 2:
        raise ValueError(f"{len(starts)} steps recorded; profile at least {warmup + 3} (--steps)")
    batch = durations.get("run_training_batch", [])
    data = durations.get("[_TrainingEpochLoop].train_dataloader_next", [])
    if not batch or not data:
        raise ValueError("the trainer recorded no run_training_batch / train_dataloader_next durations: profile "
                         "with trainer.profiler=simple (Lightning >= 2.0)")
    validations = record["validations"]
    val = statistics.median(validations) if validations else 0.0
    ema_records, ckpt_records = _hook_records(durations, "WarmupEMA"), _hook_records(durations, "ModelCheckpoint")

    def at(values: list[float], k: int) -> float:
        return values[k] if k < len(values) else 0.0

    steps = [k for k in range(warmup, len(starts) - 1)
             if k < len(batch) and k + 1 < len(data) and not (val and starts[k + 1] - starts[k] >= 0.5 * val)]
    if not steps:
        raise ValueError("no step after the warm-up ran without a validation: profile more --steps")
    gap = [starts[k + 1] - starts[k] for k in steps]
    compute = [batch[k] for k in steps]
    data_s = [data[k + 1] for k in steps]
    ema = [at(ema_records, k) for k in steps]
    ckpt = [at(ckpt_records, k) for k in steps]
    rest = [g - c - d - e - p for g, c, d, e, p in zip(gap, compute, data_s, ema, ckpt)]
    guard_runs = [v for k, vs in durations.items() if "CovariantGuard" in k and k.endswith(".on_validation_epoch_end")
                  for v in vs]
    mean = statistics.mean
    return FitProfile(steps=len(steps), step_s=mean(gap), compute_s=mean(compute), data_s=mean(data_s),
                      ema_s=mean(ema), checkpoint_s=mean(ckpt), loop_logging_s=mean(rest), validation_s=val,
                      guard_s=statistics.median(guard_runs) if guard_runs else 0.0,
                      val_every=int(record["val_check_interval"]))


def profile_fit(configs: Sequence[str | Path], shards: str | Path, steps: int = 100, val_every: int | None = None,
                overlay: dict[str, Any] | None = None, warmup: int = 5, work_dir: str | Path | None = None
                ) -> FitProfile:
    """Run ``scvc fit --config <configs...>`` on ``shards`` for ``steps`` steps with the SimpleProfiler and a
    :class:`FitPhaseTimer`; validation runs twice (every ``steps // 2`` steps) and is amortised over
    ``val_every`` (default: the configs' own ``val_check_interval``)."""
    from scvc_lightning.mappings import deep_merge
    from scvc_lightning.fitting import callbacks_of, launch_fit

    configs = [str(c) for c in configs]
    with tempfile.TemporaryDirectory(dir=work_dir) as tmp:
        tmp = Path(tmp)
        merged: dict[str, Any] = {}
        import yaml

        for config in configs:
            merged = deep_merge(merged, yaml.safe_load(Path(config).read_text()) or {})
        configured_every = (merged.get("trainer") or {}).get("val_check_interval") or steps
        overlay = deep_merge({}, overlay or {})
        callbacks = (overlay.get("trainer") or {}).pop("callbacks", None) or callbacks_of(configs)
        callbacks = callbacks + [{"class_path": TIMER, "init_args": {
            "out": str(tmp / "timer.json"), "warmup": warmup}}]
        base = {"trainer": {"max_steps": steps, "val_check_interval": max(1, steps // 2),
                            "check_val_every_n_epoch": None, "default_root_dir": str(tmp),
                            "enable_progress_bar": False, "num_sanity_val_steps": 0,
                            "profiler": {"class_path": "lightning.pytorch.profilers.SimpleProfiler",
                                         "init_args": {"dirpath": str(tmp), "filename": "simple"}},
                            "logger": [{"class_path": "lightning.pytorch.loggers.CSVLogger",
                                        "init_args": {"save_dir": str(tmp), "name": "logs"}}],
                            "callbacks": _with_dirpath(callbacks, tmp / "checkpoints")},
                "data": {"shards": str(shards)}}
        launch_fit(configs, overlay=deep_merge(base, overlay), overlay_path=tmp / "overlay.yaml", quiet=True)
        record = json.loads((tmp / "timer.json").read_text())
    record["val_check_interval"] = int(val_every or configured_every)
    return summarise(record)


def _with_dirpath(callbacks: list[Any], dirpath: Path) -> list[Any]:
    for c in callbacks:
        if isinstance(c, dict) and c.get("class_path", "").endswith("ModelCheckpoint"):
            c["init_args"] = {**(c.get("init_args") or {}), "dirpath": str(dirpath)}
    return callbacks


def format_profile(profile: FitProfile) -> str:
    lines = [f"{profile.steps} timed steps; {1e3 * profile.amortised_step_s:.1f} ms a step with validation every "
             f"{profile.val_every} steps ({1e3 * profile.step_s:.1f} ms without)",
             f"one validation (val/* and the guard): {profile.validation_s:.2f} s, of which the guard "
             f"{profile.guard_s:.2f} s"]
    for name, share in profile.shares().items():
        flag = "  ABOVE 15%" if name != "compute" and share > GOAL_OVERHEAD_SHARE else ""
        lines.append(f"  {name:<26} {100 * share:5.1f}%{flag}")
    return "\n".join(lines)


def report(argv: list[str] | None = None) -> str:
    """Parse ``argv`` (``python -m scvc_lightning.benchmarks.fit_profile --help``), measure, and return the report this
    script prints."""
    out: list[str] = []
    parser = argparse.ArgumentParser(prog="python -m scvc_lightning.benchmarks.fit_profile",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", action="append", type=Path, default=None,
                        help="fit configs in order (default: configs/method.yaml)")
    parser.add_argument("--shards", type=Path, default=Path("shards"))
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--val-every", type=int, default=None,
                        help="amortise validation over this many steps (default: the configs' val_check_interval)")
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--init", type=Path, default=None, help="model.init_weights (e.g. a reference checkpoint)")
    parser.add_argument("--guard-max-batches", type=int, default=None)
    parser.add_argument("--limit-val-batches", type=int, default=None)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures to this file")
    args = parser.parse_args(argv)
    configs = args.config or [Path("configs/method.yaml")]
    overlay: dict[str, Any] = {}
    if args.batch_size:
        overlay["data"] = {"batch_size": args.batch_size}
    if args.init:
        overlay["model"] = {"init_weights": str(args.init)}
    if args.limit_val_batches:
        overlay["trainer"] = {"limit_val_batches": args.limit_val_batches}
    if args.guard_max_batches:
        from scvc_lightning.fitting import callbacks_of, with_callback_args

        cbs = with_callback_args(callbacks_of(configs), {"scvc_lightning.callbacks.CovariantGuard": {
            "max_batches": args.guard_max_batches}}, ", ".join(map(str, configs)))
        overlay.setdefault("trainer", {})["callbacks"] = cbs
    profile = profile_fit(configs, args.shards, args.steps, args.val_every, overlay)
    out.append(format_profile(profile))
    if args.json:
        args.json.write_text(json.dumps(profile.to_dict(), indent=1) + "\n")
    return "\n".join(out)


if __name__ == "__main__":
    print(report())


def bench_fit(shards: Path | None, quick: bool, configs: Sequence[str | Path] = ("configs/method.yaml",)) -> list:
    """The ``scvc bench`` row: a real two-view fit of ``configs`` on ``shards``, its step time with validation
    amortised at the configs' interval, and the largest phase beside compute against the 15% goal."""
    from scvc_lightning.benchmarks.common import Row, not_measured

    figure = "fit step, two-view (scvc fit --config " + " --config ".join(map(str, configs)) + ")"
    missing = [str(c) for c in configs if not Path(c).is_file()] + (
        [] if shards is not None and (Path(shards) / "index.json").is_file() else [f"{shards}/index.json"])
    if missing:
        return [not_measured(figure, f"{', '.join(missing)} not found (run from the repository root)")]
    steps = 40 if quick else 100
    profile = profile_fit(configs, shards, steps)
    shares = profile.shares()
    overhead = {k: v for k, v in shares.items() if k not in ("compute", "guard")}
    worst = max(overhead, key=overhead.get)
    verdict = "" if overhead[worst] <= GOAL_OVERHEAD_SHARE else "; GOAL MISSED"
    note = (f"{profile.steps} timed steps of {steps} with Lightning's SimpleProfiler; validation "
            f"{profile.validation_s:.1f} s (guard {profile.guard_s:.1f} s) every {profile.val_every} steps; shares: "
            + ", ".join(f"{k} {100 * v:.1f}%" for k, v in shares.items()) + verdict)
    return [Row(figure, f"{1e3 * profile.amortised_step_s:.0f} ms / step",
                f"{1e3 * profile.compute_s:.0f} ms compute", f"{overhead[worst]:.3f} ({worst})",
                f"<= {GOAL_OVERHEAD_SHARE} each beside compute", note)]
