"""Where a two-view fit step's time goes: a real ``scvc fit`` of the method, timed phase by phase.

Usage: ``python -m scvc_lightning.benchmarks.fit_profile [--shards shards] [--steps 100] [--config ...]``; the
``scvc bench`` row "fit step, two-view" runs the same measurement. The fit is the one ``scvc fit`` runs (the
configs in order, Lightning's own loop, loggers, checkpointing, EMA and the covariant guard), with Lightning's
:class:`~lightning.pytorch.profilers.SimpleProfiler` for the phases inside a step and :class:`FitPhaseTimer`
for the wall clock around them:

- compute: Lightning's ``run_training_batch``, split into the forward (``training_step``: latent assembly, noise,
  the denoiser over both views, the objective), the backward and the optimizer (clipping and AdamW: what remains of
  ``optimizer_step`` around the two);
- data: ``train_dataloader_next`` (the DataModule's batch, including a worker's wait);
- EMA and checkpoints: those callbacks' hooks;
- validation: the whole validation loop (``val/*`` and the guard), reported per validation and amortised over
  the interval the configs set (a validation every ``val_check_interval`` steps);
- the guard: :class:`~scvc_lightning.callbacks.CovariantGuard`'s ``on_validation_epoch_end`` (inside validation);
- loop and logging: the rest of the fit loop's wall time (hooks, ``self.log``, the loggers' writes).

Per module of the denoiser (:class:`ModuleTimer`): forward and backward wall clock of each of its parts (the
children of its network, a transformer's layers one by one), from forward hooks and full backward hooks; what the
denoiser does between its parts (token assembly, vector frames, reshapes) is its "other".

The first steps (``--warmup``) are left out of the per-step figures: they include allocation and the first
batch's shard opening.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback

TIMER = "scvc_lightning.benchmarks.fit_profile.FitPhaseTimer"
MODULE_TIMER = "scvc_lightning.benchmarks.fit_profile.ModuleTimer"
GOAL_OVERHEAD_SHARE = 0.15  # issue 19: no phase beside compute above 15% of a step
COMPUTE_PARTS = ("compute", "forward", "backward", "optimizer")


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


def denoiser_parts(denoiser: torch.nn.Module) -> dict[str, torch.nn.Module]:
    """The parts a step's denoiser time is split into: the children of its main network (the child with the most
    parameters when the denoiser wraps one), a container's members one by one."""
    children = dict(denoiser.named_children())
    if len(children) == 1:  # a wrapper (ReferenceDenoiser.network, a diffusers transformer inside its wrapper)
        (name, inner), = children.items()
        children = {f"{name}.{n}": m for n, m in inner.named_children()}
    parts: dict[str, torch.nn.Module] = {}
    for name, module in children.items():
        layers = getattr(module, "layers", None)
        if isinstance(module, (torch.nn.ModuleList, torch.nn.Sequential)):
            layers = module
        if isinstance(layers, (torch.nn.ModuleList, torch.nn.Sequential)):
            parts.update({f"{name}.{i}": layer for i, layer in enumerate(layers)})
        elif any(True for _ in module.parameters()):
            parts[name] = module
    return parts


class ModuleTimer(Callback):
    """Forward and backward seconds of each :func:`denoiser_parts` part and of the whole denoiser, per training step
    after ``warmup``, written as JSON to ``out`` at the end (main-thread wall clock between hooks)."""

    def __init__(self, out: str, warmup: int = 5) -> None:
        self.out, self.warmup = out, warmup
        self.forward: dict[str, float] = {}
        self.backward: dict[str, float] = {}
        self.steps = 0
        self._open: dict[tuple[str, str], float] = {}
        self._handles: list[Any] = []
        self._active = False

    def _hooks(self, name: str, module: torch.nn.Module) -> None:
        def start(kind: str):
            def hook(*_: Any) -> None:
                if self._active:
                    self._open[(name, kind)] = time.perf_counter()
            return hook

        def stop(kind: str, totals: dict[str, float]):
            def hook(*_: Any) -> None:
                begun = self._open.pop((name, kind), None)
                if self._active and begun is not None:
                    totals[name] = totals.get(name, 0.0) + time.perf_counter() - begun
            return hook

        self._handles += [module.register_forward_pre_hook(start("f")),
                          module.register_forward_hook(stop("f", self.forward)),
                          module.register_full_backward_pre_hook(start("b")),
                          module.register_full_backward_hook(stop("b", self.backward))]

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        denoiser = pl_module.denoiser
        self._hooks("denoiser", denoiser)
        for name, part in denoiser_parts(denoiser).items():
            self._hooks(name, part)

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any,
                             batch_idx: int) -> None:
        self._active = trainer.global_step >= self.warmup  # a training step's forward and backward only
        self.steps += int(self._active)

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        self._active = False

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        for handle in self._handles:
            handle.remove()
        if trainer.is_global_zero:
            Path(self.out).write_text(json.dumps({"steps": self.steps, "forward": self.forward,
                                                  "backward": self.backward}))


@dataclass
class ModuleProfile:
    """Mean seconds per step of the denoiser and of each of its parts, forward and backward."""

    forward: dict[str, float]
    backward: dict[str, float]

    @classmethod
    def from_record(cls, record: dict[str, Any]) -> "ModuleProfile":
        steps = max(1, int(record["steps"]))
        return cls({k: v / steps for k, v in record["forward"].items()},
                   {k: v / steps for k, v in record["backward"].items()})

    def rows(self) -> list[tuple[str, float, float | None]]:
        """(part, forward s, backward s), the parts by total time, then the denoiser's forward between its parts
        (its backward there has no hook of its own: the fit's backward minus the parts' is the rest)."""
        parts = sorted((k for k in self.forward if k != "denoiser"),
                       key=lambda k: -(self.forward[k] + self.backward.get(k, 0.0)))
        rows: list[tuple[str, float, float | None]] = [(k, self.forward[k], self.backward.get(k, 0.0)) for k in parts]
        return rows + [("between the parts (token assembly, vector frames)",
                        self.forward.get("denoiser", 0.0) - sum(r[1] for r in rows), None)]


@dataclass
class FitProfile:
    """Seconds per training step of one fit, by phase (steps after the warm-up), and per validation."""

    steps: int
    step_s: float                 # wall clock per step without validation, mean of the timed steps
    compute_s: float
    forward_s: float              # training_step (inside compute)
    backward_s: float             # the backward pass (inside compute)
    optimizer_s: float            # clipping and the optimizer's step (inside compute)
    data_s: float
    ema_s: float
    checkpoint_s: float
    loop_logging_s: float
    validation_s: float           # one validation loop (val/* metrics and the guard)
    guard_s: float                # the guard's share of one validation
    val_every: int                # the configs' val_check_interval
    modules: ModuleProfile | None = None  # the denoiser's parts (ModuleTimer), when recorded

    @property
    def amortised_step_s(self) -> float:
        """A step with its share of validation: what a long fit of these configs spends per step."""
        return self.step_s + self.validation_s / self.val_every

    def shares(self) -> dict[str, float]:
        """Each phase as a share of :attr:`amortised_step_s` (validation and guard amortised); forward, backward
        and optimizer are the parts of compute."""
        total = self.amortised_step_s
        return {"compute": self.compute_s / total, "forward": self.forward_s / total,
                "backward": self.backward_s / total, "optimizer": self.optimizer_s / total,
                "data": self.data_s / total, "EMA": self.ema_s / total,
                "checkpoints": self.checkpoint_s / total, "loop and logging": self.loop_logging_s / total,
                "validation (incl. guard)": self.validation_s / self.val_every / total,
                "guard": self.guard_s / self.val_every / total}

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "amortised_step_s": self.amortised_step_s, "shares": self.shares()}


def _strategy_records(durations: dict[str, list[float]], hook: str) -> list[float]:
    """Per-step seconds of a strategy or LightningModule hook the SimpleProfiler timed (e.g. ``.backward``)."""
    names = [n for n in durations if n.endswith(hook) and (n.startswith("[Strategy]") or
                                                           n.startswith("[LightningModule]"))]
    return durations[names[0]] if names else []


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

    forward = _strategy_records(durations, ".training_step")
    backward = _strategy_records(durations, ".backward")
    optimizer = _strategy_records(durations, ".optimizer_step")  # holds the closure: forward and backward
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
    fwd, bwd = [at(forward, k) for k in steps], [at(backward, k) for k in steps]
    opt = [max(0.0, at(optimizer, k) - f - b) for k, f, b in zip(steps, fwd, bwd)]
    return FitProfile(steps=len(steps), step_s=mean(gap), compute_s=mean(compute), forward_s=mean(fwd),
                      backward_s=mean(bwd), optimizer_s=mean(opt), data_s=mean(data_s),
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
        callbacks = callbacks + [{"class_path": TIMER, "init_args": {"out": str(tmp / "timer.json"),
                                                                    "warmup": warmup}},
                                 {"class_path": MODULE_TIMER, "init_args": {"out": str(tmp / "modules.json"),
                                                                           "warmup": warmup}}]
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
        modules = ModuleProfile.from_record(json.loads((tmp / "modules.json").read_text()))
    record["val_check_interval"] = int(val_every or configured_every)
    return dataclasses.replace(summarise(record), modules=modules)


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
        flag = "  ABOVE 15%" if name not in COMPUTE_PARTS and share > GOAL_OVERHEAD_SHARE else ""
        indent = "    " if name in ("forward", "backward", "optimizer") else "  "
        lines.append(f"{indent}{name:<26} {100 * share:5.1f}%{flag}")
    if profile.modules is not None:
        rows = profile.modules.rows()
        lines.append(f"the denoiser, per part (ms a step, forward / backward); its whole forward "
                     f"{1e3 * profile.modules.forward.get('denoiser', 0.0):.1f} of the step's "
                     f"{1e3 * profile.forward_s:.1f}")
        for name, fwd, bwd in rows:
            lines.append(f"  {name:<50} {1e3 * fwd:7.2f} / " + ("      -" if bwd is None else f"{1e3 * bwd:7.2f}"))
        rest = profile.backward_s - sum(b for _, _, b in rows if b is not None)
        lines.append(f"  the backward outside the parts (objective, assembly, between the parts): {1e3 * rest:.1f}")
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
    parser.add_argument("--num-workers", type=int, default=None, help="data.num_workers (default: the configs')")
    parser.add_argument("--init", type=Path, default=None, help="model.init_weights (e.g. a reference checkpoint)")
    parser.add_argument("--guard-max-batches", type=int, default=None)
    parser.add_argument("--limit-val-batches", type=int, default=None)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures to this file")
    args = parser.parse_args(argv)
    configs = args.config or [Path("configs/method.yaml")]
    overlay: dict[str, Any] = {}
    if args.batch_size:
        overlay["data"] = {"batch_size": args.batch_size}
    if args.num_workers is not None:
        overlay.setdefault("data", {})["num_workers"] = args.num_workers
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


# the two steps every experiment pays for: the arms' two-view step and the single-view reference's
PROFILED_FITS = {"two-view": ("configs/method.yaml",),
                 "single-view reference": ("configs/method.yaml", "configs/lift/reference.yaml")}


def bench_fit(shards: Path | None, quick: bool, fits: dict[str, Sequence[str]] | None = None) -> list:
    """The ``scvc bench`` rows: a real fit of each of ``fits`` (default :data:`PROFILED_FITS`) on ``shards``, its
    step time with validation amortised at the configs' interval, the split of compute into forward, backward and
    optimizer, the denoiser's largest part, and the largest phase beside compute against the 15% goal."""
    from scvc_lightning.benchmarks.common import Row, not_measured

    rows = []
    for label, configs in (fits or PROFILED_FITS).items():
        figure = f"fit step, {label} (scvc fit --config " + " --config ".join(map(str, configs)) + ")"
        missing = [str(c) for c in configs if not Path(c).is_file()] + (
            [] if shards is not None and (Path(shards) / "index.json").is_file() else [f"{shards}/index.json"])
        if missing:
            rows.append(not_measured(figure, f"{', '.join(missing)} not found (run from the repository root)"))
            continue
        steps = 40 if quick else 100
        profile = profile_fit(configs, shards, steps)
        shares = profile.shares()
        overhead = {k: v for k, v in shares.items() if k not in (*COMPUTE_PARTS, "guard")}
        worst = max(overhead, key=overhead.get)
        verdict = "" if overhead[worst] <= GOAL_OVERHEAD_SHARE else "; GOAL MISSED"
        parts = profile.modules.rows() if profile.modules is not None else []
        largest = (f"; largest denoiser part {parts[0][0]} {1e3 * (parts[0][1] + (parts[0][2] or 0.0)):.1f} ms"
                   if parts else "")
        note = (f"{profile.steps} timed steps of {steps} with Lightning's SimpleProfiler; validation "
                f"{profile.validation_s:.1f} s (guard {profile.guard_s:.1f} s) every {profile.val_every} steps; "
                "shares: " + ", ".join(f"{k} {100 * v:.1f}%" for k, v in shares.items()) + largest + verdict
                + "; per part: python -m scvc_lightning.benchmarks.fit_profile")
        rows.append(Row(figure, f"{1e3 * profile.amortised_step_s:.0f} ms / step",
                        f"{1e3 * profile.compute_s:.0f} ms compute", f"{overhead[worst]:.3f} ({worst})",
                        f"<= {GOAL_OVERHEAD_SHARE} each beside compute", note))
    return rows
