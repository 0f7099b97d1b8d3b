"""What a checkpoint was trained on, inference checkpoints, and the check that a checkpoint fits the tasks it is run on.

Every ``scvc fit`` checkpoint records, in its ``scvc`` entry, what the policy was trained on (:class:`TrainedOn`):
the benchmark family (``robosuite`` scenes or LIBERO scenes), the tasks with their instructions, the image size
and the frame layout. It comes from the training shards' ``manifest.jsonl`` and ``render_config.json`` (written
by ``scvc render``), merged with the ``init_weights`` checkpoint's when a run starts from one.

:func:`export_inference_checkpoint` writes what a user needs to run a policy and nothing else: the EMA weights,
the stored hyper-parameters that rebuild the network, the block spec, the normalisation statistics and sampler
range, :class:`TrainedOn`, and a provenance record (command, commit, shard fingerprint, source checkpoint and
its sha256). No optimizer state, no raw weights, no loop state. ``SCVCModule.load_for_inference``, ``scvc eval``
and ``model.init_weights`` take it as they take a training checkpoint.

:func:`fit_problems` compares a checkpoint's :class:`TrainedOn` with the tasks an evaluation runs and returns the
mismatches, each naming itself and the fix; the evaluators refuse the severe ones (another benchmark, another
image size) unless told to allow them, warn about the rest, and keep :class:`TrainedOn` in their records.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from scvc_lightning.errors import SCVCError

TRAINED_ON_KEY = "trained_on"  # inside the checkpoint's "scvc" entry
INFERENCE_KEY = "scvc_inference"  # top level of an inference checkpoint: {"weights", "provenance"}
ROBOSUITE, LIBERO = "robosuite", "libero"


class CheckpointFitError(SCVCError, ValueError):
    """A checkpoint that does not fit the tasks it is evaluated on; the message names the mismatch and the fix."""


class CheckpointFitWarning(UserWarning):
    """A mismatch between a checkpoint and its evaluation that does not stop the evaluation."""


@dataclass(frozen=True)
class TrainedOn:
    """What a policy was trained on.

    benchmark: ``"robosuite"`` (the package's robosuite tasks: Lift, Stack, PickPlaceCan) or ``"libero"`` (LIBERO
        scenes, the base tasks of the LIBERO-Plus camera track).
    tasks: task name -> the instructions its training rows carried (sorted).
    image_size: (H, W) of the training images.
    layout: the block spec's frame names in order (e.g. blank, proprio, scene, action, ...).
    """

    benchmark: str
    tasks: dict[str, tuple[str, ...]]
    image_size: tuple[int, int]
    layout: tuple[str, ...] = ()

    @property
    def instructions(self) -> set[str]:
        return {text for texts in self.tasks.values() for text in texts}

    def to_dict(self) -> dict[str, Any]:
        return {"benchmark": self.benchmark, "tasks": {k: list(v) for k, v in sorted(self.tasks.items())},
                "image_size": list(self.image_size), "layout": list(self.layout)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "TrainedOn":
        return cls(str(data["benchmark"]), {k: tuple(v) for k, v in data["tasks"].items()},
                   (int(data["image_size"][0]), int(data["image_size"][1])), tuple(data.get("layout") or ()))

    def merged(self, other: "TrainedOn | None") -> "TrainedOn":
        """Both trainings together (a run that starts from another's weights has seen both)."""
        if other is None:
            return self
        if other.benchmark != self.benchmark or other.image_size != self.image_size:
            # the later training decides what the weights now fit; the earlier one stays in the provenance
            return self
        tasks = dict(other.tasks)
        for task, texts in self.tasks.items():
            tasks[task] = tuple(sorted(set(tasks.get(task, ())) | set(texts)))
        return TrainedOn(self.benchmark, tasks, self.image_size, self.layout or other.layout)

    def describe(self) -> str:
        h, w = self.image_size
        names = ", ".join(sorted(self.tasks)[:4]) + (f" and {len(self.tasks) - 4} more" if len(self.tasks) > 4 else "")
        return f"{self.benchmark} {names} ({h}x{w} px, {len(self.layout) or '?'}-frame layout)"


def training_summary(shards: str | Path, layout: Sequence[str] = ()) -> TrainedOn | None:
    """:class:`TrainedOn` of a shard directory from its ``manifest.jsonl`` (training rows) and
    ``render_config.json``; None when the directory has neither (shards not written by ``scvc render``)."""
    shards = Path(shards)
    manifest, render = shards / "manifest.jsonl", shards / "render_config.json"
    if not manifest.is_file() or not render.is_file():
        return None
    settings = json.loads(render.read_text())
    tasks: dict[str, set[str]] = {}
    with open(manifest) as f:
        for line in f:
            if not line.strip():
                continue
            row = json.loads(line)
            if row.get("split", "train") != "train":
                continue
            tasks.setdefault(str(row["task"]), set()).add(str(row.get("language", "")))
    size = int(settings["render"]["image_size"])
    benchmark = LIBERO if settings.get("libero_demos") else ROBOSUITE
    return TrainedOn(benchmark, {k: tuple(sorted(v)) for k, v in tasks.items()}, (size, size), tuple(layout))


def trained_on_of(checkpoint: Mapping[str, Any]) -> TrainedOn | None:
    """The :class:`TrainedOn` a loaded checkpoint dict records; None for checkpoints older than the record."""
    record = (checkpoint.get("scvc") or {}).get(TRAINED_ON_KEY)
    return None if record is None else TrainedOn.from_dict(record)


# ----------------------------------------------------------------------------------------------------------------
# Fitting a checkpoint to the evaluation's tasks


@dataclass(frozen=True)
class FitProblem:
    """One mismatch between a checkpoint and an evaluation; ``severe`` ones are refused unless allowed."""

    what: str
    message: str
    severe: bool


@dataclass(frozen=True)
class EvalTasks:
    """What an evaluation runs: its benchmark family, (task, instruction) pairs, and an image size it insists on."""

    benchmark: str
    tasks: dict[str, str]  # task (base task for LIBERO camera tasks) -> instruction
    image_size: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def fit_problems(trained: TrainedOn | None, evaluated: EvalTasks) -> list[FitProblem]:
    """The mismatches between what a checkpoint was trained on and what an evaluation runs (module docstring)."""
    if trained is None:
        return [FitProblem("unknown", "the checkpoint does not record what it was trained on (its shards have no "
                           "manifest.jsonl and render_config.json from scvc render, or it predates the record); its "
                           "fit to these tasks cannot be checked", False)]
    out: list[FitProblem] = []
    if trained.benchmark != evaluated.benchmark:
        out.append(FitProblem(
            "benchmark", f"it was trained on {trained.describe()}, but the evaluation runs {evaluated.benchmark} "
            f"tasks ({_few(evaluated.tasks)}), whose scenes, robot placement and instructions it never saw. "
            f"Fix: evaluate a checkpoint trained on {evaluated.benchmark} scenes"
            + (" (docs/liberoplus.md, 'Training on LIBERO scenes')" if evaluated.benchmark == LIBERO else "")
            + ", or pass --allow-mismatch to run it anyway (the records keep what it was trained on)", True))
    if evaluated.image_size is not None and int(evaluated.image_size) != int(trained.image_size[0]):
        h, w = trained.image_size
        out.append(FitProblem(
            "image_size", f"the evaluation asks for {evaluated.image_size} px images, but the checkpoint was "
            f"trained on {h}x{w}; Fix: set image_size to {h} (or null, the checkpoint's), or evaluate a checkpoint "
            f"trained at {evaluated.image_size} px", True))
    if any(p.what == "benchmark" for p in out):
        return out
    unseen = sorted(t for t in evaluated.tasks if t not in trained.tasks)
    if unseen:
        out.append(FitProblem(
            "tasks", f"it was never trained on {len(unseen)} of the {len(evaluated.tasks)} evaluated tasks "
            f"({_few(unseen)}; trained: {_few(trained.tasks)}), so their success measures transfer, not the policy "
            "on its own tasks. Fix: evaluate the tasks it was trained on (--tasks), or train on these", False))
    known = trained.instructions
    new = sorted({text for task, text in evaluated.tasks.items() if task not in unseen and text not in known})
    if new:
        out.append(FitProblem(
            "instructions", f"the evaluation gives instructions it was never trained with ({_few(new)}); "
            f"trained with: {_few(sorted(known))}", False))
    return out


def _few(names: Iterable[str], num: int = 3) -> str:
    names = list(names)
    shown = ", ".join(repr(n) for n in names[:num])
    return shown + (f" and {len(names) - num} more" if len(names) > num else "")


def check_fit(trained: TrainedOn | None, evaluated: EvalTasks, *, allow_mismatch: bool,
              where: str) -> list[FitProblem]:
    """Refuse severe :func:`fit_problems` (unless ``allow_mismatch``), warn about the others; returns them all."""
    import warnings

    problems = fit_problems(trained, evaluated)
    severe = [p for p in problems if p.severe]
    if severe and not allow_mismatch:
        raise CheckpointFitError(f"{where}: the checkpoint does not fit this evaluation: "
                                 + "; ".join(p.message for p in severe))
    for problem in problems:
        warnings.warn(f"{where}: {problem.message}", CheckpointFitWarning, stacklevel=2)
    return problems


def read_trained_on(path: str | Path) -> TrainedOn | None:
    """:func:`trained_on_of` a checkpoint file (memory-mapped, ``weights_only``)."""
    import torch

    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except (RuntimeError, OSError, EOFError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointFitError(f"{path} is not a checkpoint torch can read ({first}); pass a .ckpt written by "
                                 "`scvc fit` or `scvc export`") from None
    return trained_on_of(checkpoint)


# ----------------------------------------------------------------------------------------------------------------
# Inference checkpoints


def is_inference_checkpoint(checkpoint: Mapping[str, Any]) -> bool:
    return INFERENCE_KEY in checkpoint


def export_inference_checkpoint(source: str | Path, out: str | Path, *, weights: str = "ema",
                                training: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Write the inference checkpoint of ``source`` (a ``scvc fit`` checkpoint) to ``out``; returns its record.

    weights: ``"ema"`` takes the checkpoint's ``state_dict`` (the EMA average of a run with weight averaging),
        ``"current"`` the raw weights it keeps beside it.
    training: the fit's ``command`` and ``commit`` where the checkpoint does not record them (fits record them
        since they were added; given values win).
    The record (stored in the file under ``scvc_inference``): ``weights``, ``source`` (path, sha256, global step),
    ``training`` (command, commit), :class:`TrainedOn`, and the shard fingerprint (the sha256 of the training
    shards' ``index.json``) when the shards are on disk. It holds no time stamp, so exporting the same source twice
    writes the same bytes.
    """
    import torch

    from scvc_lightning.runs import sha256_file, write_atomic

    source, out = Path(source), Path(out)
    checkpoint = torch.load(source, map_location="cpu", weights_only=True)
    if "scvc" not in checkpoint or "hyper_parameters" not in checkpoint:
        raise CheckpointFitError(f"{source}: not a checkpoint written by `scvc fit` (no 'scvc' or 'hyper_parameters' "
                                 "entry)")
    if weights == "current":
        if "current_model_state" not in checkpoint:
            raise CheckpointFitError(f"{source}: the run did not use weight averaging, so it has no separate raw "
                                     "weights; export with weights='ema' (its single set of weights)")
        state = checkpoint["current_model_state"]
    elif weights == "ema":
        state = checkpoint["state_dict"]
    else:
        raise ValueError(f"weights must be 'ema' or 'current', got {weights!r}")
    state = {k: v for k, v in state.items() if not k.startswith("action_metrics.")}
    hyper = dict(checkpoint["hyper_parameters"])
    hyper["init_weights"] = None  # the weights are in the file; the path they started from may not exist here
    scvc = dict(checkpoint["scvc"])
    data_hyper = checkpoint.get("datamodule_hyper_parameters") or {}
    shards = data_hyper.get("shards")
    record: dict[str, Any] = {"weights": weights,
                              "source": {"path": str(source), "sha256": sha256_file(source),
                                         "global_step": int(checkpoint.get("global_step", -1))}}
    if shards is not None and (Path(shards) / "index.json").is_file():
        record["shards"] = {"path": str(shards), "index_sha256": sha256_file(Path(shards) / "index.json")}
        if scvc.get(TRAINED_ON_KEY) is None:
            layout = [f["name"] for f in scvc["block_spec"]["frames"]]
            summary = training_summary(shards, layout)
            if summary is not None:
                scvc[TRAINED_ON_KEY] = summary.to_dict()
    record["trained_on"] = scvc.get(TRAINED_ON_KEY)
    run = dict(scvc.get("run") or {})
    run.update({k: v for k, v in dict(training or {}).items() if v})
    record["training"] = {"command": run.get("command"), "commit": run.get("commit")}
    exported = {"state_dict": state, "hyper_parameters": hyper, "scvc": scvc, INFERENCE_KEY: record,
                "epoch": int(checkpoint.get("epoch", 0)), "global_step": int(checkpoint.get("global_step", 0))}
    for key in ("pytorch-lightning_version", "hparams_name"):
        if key in checkpoint:
            exported[key] = checkpoint[key]
    buffer = io.BytesIO()
    torch.save(exported, buffer)
    write_atomic(out, buffer.getvalue())
    return record


def evaluation_record(eval_dir: str | Path, ckpt_sha256: str) -> dict[str, Any]:
    """The success of an ``scvc eval`` directory of the checkpoint with this sha256, for its provenance.

    Refuses a directory that evaluated another file (its ``eval_config.json`` names the checkpoint's sha256)."""
    eval_dir = Path(eval_dir)
    config_path, summary_path = eval_dir / "eval_config.json", eval_dir / "summary.json"
    if not config_path.is_file() or not summary_path.is_file():
        raise FileNotFoundError(f"{eval_dir} is not a finished `scvc eval` directory (no eval_config.json or "
                                "summary.json)")
    evaluated = json.loads(config_path.read_text())["ckpt"]["sha256"]
    if evaluated != ckpt_sha256:
        raise CheckpointFitError(f"{eval_dir} evaluated another checkpoint (sha256 {evaluated[:16]}...), not this "
                                 f"one ({ckpt_sha256[:16]}...); evaluate the exported file itself")
    summary = json.loads(summary_path.read_text())
    overall, settings = summary["overall"], summary["settings"]
    keep = ("tasks", "buckets", "trials", "seed", "max_steps", "num_execute_steps", "weights", "batch_size")
    benchmark = ("benchmark", "suites", "base_tasks")  # what a LIBERO-Plus evaluation ran (absent for robosuite)
    return {"dir": str(eval_dir), **{k: overall[k] for k in ("successes", "trials", "rate", "low", "high")},
            "settings": {**{k: settings.get(k) for k in keep}, **{k: settings[k] for k in benchmark if k in settings}},
            "buckets": {name: {k: b[k] for k in ("successes", "trials")} for name, b in summary["buckets"].items()}}
