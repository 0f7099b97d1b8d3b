"""Closed-loop bucketed evaluation of one checkpoint (paper Sec. V-C, Sec. VI); ``scvc eval`` is its command.

    scvc eval --config configs/eval.yaml --ckpt runs/.../last.ckpt --out evals/method [--workers 2]
              [--official-tasks PATH] [--videos N] [--mask scene|wrist --fill black|gray|noise]

:func:`evaluate` runs ``trials`` episodes for every (task, camera) cell: the nominal camera (bucket ``nominal``) and
``tuples_per_bucket`` official LIBERO-Plus camera tuples of each listed bucket (see
:mod:`scvc_lightning.evaluation.rollout` for the cells, seeds and the episode contract). Each finished episode is
appended to ``OUT/episodes.jsonl`` at once (fsynced), so an interrupted run loses only the episodes in flight;
running the same command again skips the finished cells and runs the rest, which repeats and loses nothing.
``OUT/eval_config.json`` fingerprints the settings that decide the results (config, checkpoint hash, mask), and a
rerun with different ones is refused instead of mixing two evaluations in one file. At the end the per-bucket,
per-task-and-bucket and per-cell success rates with Wilson 95% intervals are printed and written to
``OUT/summary.md`` and ``OUT/summary.json``; ``scvc compare`` pairs two such directories.

``--workers W`` spawns W processes, each with its own policy copy and env; results do not depend on W, because
every episode is a function of its cell and seed alone. ``--batch-size B`` runs up to B cells of one task per worker
in lock-step, each in its own env, with one batched sampler call per replanning step
(:func:`~scvc_lightning.evaluation.rollout.run_episodes`); results do not depend on B either (the sampler's float
rounding aside). Records are appended as episodes finish; with several workers a batch's records arrive when the
whole batch is done, so a killed run loses at most the batches in flight.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import yaml

from scvc_lightning.evaluation.compare import RESULTS_FILENAME
from scvc_lightning.evaluation.masking import FILLS, MASK_TARGETS, MaskSpec
from scvc_lightning.evaluation.records import RunSummary, SuccessRate, append_record, read_records, summarise
from scvc_lightning.evaluation.rollout import (ENV_STEPS, NOMINAL_BUCKET, EvalCell, Evaluator, WorkerSettings,
                                               batch_cells, bucket_cameras, init_worker, plan_cells,
                                               run_batch_in_worker, run_in_worker, video_cells)
from scvc_lightning.runs import changed_keys, check_settings, sha256_file, write_atomic

FINGERPRINT_FILENAME = "eval_config.json"
SUMMARY_MD = "summary.md"
SUMMARY_JSON = "summary.json"
LOCK_FILENAME = ".scvc_eval.lock"
VIDEO_DIRNAME = "videos"


class EvalConfigError(ValueError):
    """A config value that cannot run; the message names the key, the value and the fix."""


def config_from_dict(cls: type, data: dict[str, Any], source: str, keys_name: str) -> Any:
    """``cls(**data)`` for a config dataclass, refusing keys it does not have (named with ``keys_name``)."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise EvalConfigError(f"{source}: unknown key(s) {unknown}; {keys_name} are {sorted(known)}")
    return cls(**data)


def check_policy_settings(config: Any, need: Callable[[bool, str, str], None]) -> None:
    """The checks :class:`EvalConfig` and the LIBERO-Plus config share: how the policy runs (chunk, sampler,
    weights, masking audit, env step) and how the work is spread (workers, threads, batch size, videos);
    ``need(ok, key, fix)`` raises."""
    need(config.chunk_size is None or config.chunk_size >= 1, "chunk_size", "use >= 1 or null (the checkpoint's K)")
    need(config.num_execute_steps is None or (config.num_execute_steps >= 1 and (
        config.chunk_size is None or config.num_execute_steps <= config.chunk_size)), "num_execute_steps",
         f"use 1..chunk_size ({config.chunk_size or 'the checkpoint K'}) or null")
    need(config.num_sample_steps is None or config.num_sample_steps >= 1, "num_sample_steps", "use >= 1 or null")
    need(config.weights in ("ema", "current"), "weights", "use 'ema' or 'current'")
    need(config.mask is None or config.mask in MASK_TARGETS, "mask", f"use one of {MASK_TARGETS} or null")
    need(config.fill in FILLS, "fill", f"use one of {FILLS}")
    need(config.workers >= 1, "workers", "use >= 1")
    need(config.threads_per_worker >= 1, "threads_per_worker", "use >= 1")
    need(config.env_step in ENV_STEPS, "env_step", f"use one of {ENV_STEPS} (the same results; lean is faster)")
    need(isinstance(config.batch_size, int) and config.batch_size >= 1, "batch_size", "use >= 1 (1: one at a time)")
    need(config.videos >= 0, "videos", "use >= 0")
    need(config.image_size is None or (isinstance(config.image_size, int) and config.image_size >= 8), "image_size",
         "use null (the checkpoint's) or its training image size in px")


def checked_checkpoint(ckpt: Path, evaluated: Any, allow_mismatch: bool) -> dict[str, Any]:
    """Check that ``ckpt`` fits the evaluation (:func:`scvc_lightning.checkpoints.check_fit`); returns what the
    records keep: ``trained_on`` (what it was trained on, or None) and ``fit_problems`` (the mismatch messages)."""
    from scvc_lightning.checkpoints import CheckpointFitError, check_fit, read_trained_on

    trained = read_trained_on(ckpt)
    try:
        problems = check_fit(trained, evaluated, allow_mismatch=allow_mismatch, where=f"--ckpt {ckpt}")
    except CheckpointFitError as exc:
        raise EvalConfigError(str(exc)) from None
    return {"trained_on": None if trained is None else trained.to_dict(),
            "fit_problems": [f"{p.what}: {p.message}" for p in problems]}


@dataclass
class EvalConfig:
    """``configs/eval.yaml``. Defaults follow the paper's pre-registered primary comparison (Sec. V-C).

    tasks: robosuite tasks (``scvc_lightning.sim.env.TASKS``).
    buckets: ``nominal`` and/or bucket names of the carve spec; the paper's primary endpoints are
        ``c2_azimuth/interp`` and ``c2_azimuth/extrap``.
    tuples_per_bucket: official camera tuples per bucket, spread over its range; null = every official tuple.
    official_tasks: LIBERO-Plus's ``task_classification.json`` (or a text list of camera task names) that the
        buckets draw their camera tuples from; null = the packaged copy of the benchmark's file.
    carve: carve spec YAML; null = the packaged default (``configs/protocol/carve.yaml``).
    trials: episodes per (task, camera) cell; 10 as in the paper's bucketed comparisons (LIBERO-Plus itself
        asks for 1 per variant: say which protocol produced a number).
    seed: base seed of the initial states (paired across cameras and checkpoints).
    init_states: ``shared`` (default: trial k of a task starts from the same state under every camera) or
        ``per_cell`` (each (task, camera) cell draws its own initial states, the same in both arms and for every
        checkpoint; :mod:`scvc_lightning.evaluation.rollout`). Shared states make the cells of a bucket
        correlated, which the hierarchical intervals of ``scvc experiment`` take into account either way.
    max_steps: per-task step limit (20 Hz control steps); the scripted experts need ~34 (Lift) to ~150 steps.
    num_execute_steps: actions of each chunk executed open loop before replanning; null = the whole chunk (16).
    num_sample_steps: sampler steps per chunk; null = the checkpoint's ``num_sample_steps``.
    chunk_size: K of the action chunk; null (default) reads it from the checkpoint, and a value that disagrees
        with the checkpoint's K is refused (it would execute rows past the trained chunk, or repeat them).
    weights: ``ema`` (the checkpoint's state_dict; the EMA average when the run used EMAWeightAveraging) or
        ``current`` (the raw weights).
    mask / fill: the masking audit (Sec. VI-B): blank ``scene`` or ``wrist`` with ``black``, ``gray``, ``noise``.
    msaa / reflections: render settings; keep the training renders' (both off by default, ``scvc render``).
    workers: evaluation processes; threads_per_worker: torch threads in each.
    batch_size: episodes each worker runs in lock-step, one env each, with one batched sampler call per replanning
        step; 1 runs them one at a time. The results are those of one at a time up to the batched sampler's float
        rounding, which closed loop changed 1 episode of 100 of the competent Lift policy (docs/results.md).
        Default 8: on 2 CPU cores the sampler's cost per chunk and row stops falling from about 4 rows on
        (``python -m scvc_lightning.benchmarks.eval_profile``), and 8 leaves room for episodes that end early.
        A lane's env has no render context of its own (about 90 MiB on CPU); a GPU can take larger batches.
    videos: how many episodes get a GIF + PNG strip under ``OUT/videos`` (trial 0 of each camera first).
    env_step: ``lean`` (default): envs step with ``SimEnv.lean_step``, robosuite's OSC_POSE step without its
        per-substep bookkeeping, the same MuJoCo state bit for bit in about a third of the time
        (``scvc_lightning.sim.lean_step``); ``robosuite``: robosuite's own ``env.step``, for an env the lean step
        refuses. The results are the same either way.
    image_size: null (default) renders at the checkpoint's training image size; a stated size must be that size
        (another is refused, naming both).
    allow_mismatch: run a checkpoint whose training does not fit the evaluation (another benchmark's scenes,
        another image size) instead of refusing it; the mismatch is still warned about and recorded.
    """

    tasks: list[str] = field(default_factory=lambda: ["Lift"])
    buckets: list[str] = field(default_factory=lambda: [NOMINAL_BUCKET, "c2_azimuth/interp", "c2_azimuth/extrap"])
    tuples_per_bucket: int | None = 5
    official_tasks: str | None = None
    carve: str | None = None
    trials: int = 10
    seed: int = 0
    max_steps: dict[str, int] = field(default_factory=lambda: {"Lift": 150, "Stack": 300, "PickPlaceCan": 300})
    num_execute_steps: int | None = None
    num_sample_steps: int | None = None
    chunk_size: int | None = None
    weights: str = "ema"
    mask: str | None = None
    fill: str = "black"
    msaa: bool = False
    reflections: bool = False
    workers: int = 1
    threads_per_worker: int = 1
    batch_size: int = 8
    videos: int = 0
    env_step: str = "lean"
    image_size: int | None = None
    allow_mismatch: bool = False
    init_states: str = "shared"

    # settings that do not change any episode's result: excluded from the resume fingerprint (image_size must equal
    # the checkpoint's, so it changes nothing either)
    NON_RESULT_KEYS = ("workers", "threads_per_worker", "batch_size", "videos", "env_step", "image_size",
                       "allow_mismatch")

    def __post_init__(self) -> None:
        def need(ok: bool, key: str, what: str) -> None:
            if not ok:
                raise EvalConfigError(f"eval config: {key}={getattr(self, key)!r} is invalid; {what}")

        need(isinstance(self.tasks, list) and bool(self.tasks), "tasks", "list at least one task, e.g. [Lift]")
        need(isinstance(self.buckets, list) and bool(self.buckets), "buckets", "list e.g. [nominal, c2_azimuth/extrap]")
        need(self.tuples_per_bucket is None or self.tuples_per_bucket >= 1, "tuples_per_bucket", "use >= 1 or null")
        need(self.trials >= 1, "trials", "use >= 1")
        need(isinstance(self.max_steps, dict) and all(isinstance(v, int) and v >= 1 for v in self.max_steps.values()),
             "max_steps", "map each task to a positive step limit, e.g. {Lift: 150}")
        missing = [t for t in self.tasks if t not in self.max_steps]
        need(not missing, "max_steps", f"add a step limit for {missing}")
        from scvc_lightning.evaluation.rollout import INIT_STATES

        need(self.init_states in INIT_STATES, "init_states", f"use one of {INIT_STATES}")
        check_policy_settings(self, need)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "<dict>") -> "EvalConfig":
        return config_from_dict(cls, data, source, "the eval config keys")

    @classmethod
    def from_yaml(cls, path: str | Path) -> "EvalConfig":
        path = Path(path)
        if not path.is_file():
            raise EvalConfigError(f"eval config {str(path)!r} does not exist (the shipped one is configs/eval.yaml)")
        data = yaml.safe_load(path.read_text()) or {}
        if not isinstance(data, dict):
            raise EvalConfigError(f"{path}: expected a mapping of eval settings, got {type(data).__name__}")
        return cls.from_dict(data, str(path))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def mask_spec(self) -> MaskSpec:
        return MaskSpec(self.mask, self.fill)


def fingerprint(config: EvalConfig, ckpt: Path) -> dict[str, Any]:
    """What decides the results of a run directory: the config's result keys, the checkpoint and task-file hashes."""
    settings = {k: v for k, v in config.to_dict().items() if k not in EvalConfig.NON_RESULT_KEYS}
    for key in ("official_tasks", "carve"):
        if settings[key] is not None and Path(settings[key]).is_file():
            settings[key] = {"path": str(settings[key]), "sha256": sha256_file(Path(settings[key]))}
    return {"config": settings, "ckpt": {"path": str(ckpt), "sha256": sha256_file(ckpt)}}


# result keys added after run directories were written, with the value those runs had: a directory without the key
# is the same evaluation as one with its default
ADDED_RESULT_KEYS = {"init_states": "shared", "tuples_per": "suite"}  # (the LIBERO-Plus config's tuples_per)


def _same_evaluation(stored: dict[str, Any], current: dict[str, Any]) -> bool:
    """The checkpoint's hash and the result keys decide; a moved checkpoint file is the same evaluation."""
    config = {**{k: v for k, v in ADDED_RESULT_KEYS.items() if k in current["config"]}, **stored["config"]}
    return stored["ckpt"]["sha256"] == current["ckpt"]["sha256"] and config == current["config"]


def _check_fingerprint(out: Path, current: dict[str, Any]) -> None:
    def refuse(stored: dict[str, Any]) -> EvalConfigError:
        diff = changed_keys(stored["config"], current["config"])
        if stored["ckpt"]["sha256"] != current["ckpt"]["sha256"]:
            diff.append("ckpt")
        return EvalConfigError(f"{out} holds an evaluation with different settings ({', '.join(diff)}); resuming "
                               "would mix two evaluations in one file. Use another --out, or delete it")

    check_settings(out / FINGERPRINT_FILENAME, current, refuse, same=_same_evaluation)


@contextlib.contextmanager
def _exclusive(out: Path) -> Iterator[None]:
    """One writer per run directory: records are appended by a single process."""
    with open(out / LOCK_FILENAME, "a+") as lock:
        try:
            fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise EvalConfigError(f"another `scvc eval` is writing to {out}; wait for it or use another --out") \
                from None
        try:
            yield
        finally:
            fcntl.flock(lock.fileno(), fcntl.LOCK_UN)


@contextlib.contextmanager
def _torch_threads(num: int) -> Iterator[None]:
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(num)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _rate_dict(rate: SuccessRate) -> dict[str, float | int]:
    return {"successes": rate.successes, "trials": rate.trials, "rate": rate.rate, "low": rate.low, "high": rate.high}


def _pct(rate: SuccessRate) -> str:
    return f"{100 * rate.rate:5.1f}% [{100 * rate.low:5.1f}, {100 * rate.high:5.1f}]  ({rate.successes}/{rate.trials})"


def summary_dict(summary: RunSummary, settings: dict[str, Any]) -> dict[str, Any]:
    by_task_bucket: dict[str, dict[str, list[int]]] = {}
    for t in summary.tasks.values():
        counts = by_task_bucket.setdefault(t.env_task, {}).setdefault(t.bucket, [0, 0])
        counts[0] += t.success.successes
        counts[1] += t.success.trials
    total = [sum(b.success.successes for b in summary.buckets.values()),
             sum(b.success.trials for b in summary.buckets.values())]
    return {
        "settings": settings,
        "num_episodes": total[1],
        "overall": _rate_dict(SuccessRate.from_counts(*total)) if total[1] else None,
        "buckets": {name: {**_rate_dict(b.success), "num_tasks": b.num_tasks, "mean_task_rate": b.mean_task_rate}
                    for name, b in summary.buckets.items()},
        "env_tasks": {task: {b: _rate_dict(SuccessRate.from_counts(*c)) for b, c in sorted(buckets.items())}
                      for task, buckets in sorted(by_task_bucket.items())},
        "tasks": {tid: {"env_task": t.env_task, "camera": list(t.camera), "bucket": t.bucket,
                        **_rate_dict(t.success)} for tid, t in summary.tasks.items()},
    }


def summary_markdown(data: dict[str, Any]) -> str:
    s = data["settings"]
    mask = "none" if s["mask"] is None else f"{s['mask']} stream blanked, fill {s['fill']}"
    lines = [
        "# scvc eval summary", "",
        f"- checkpoint: `{s['ckpt']}` (weights: {s['weights']})",
        f"- trained on: {_trained_on_line(s.get('trained_on'))}",
        *([f"- buckets without a tuple among the evaluated tasks: {', '.join(s['empty_buckets'])}"]
          if s.get("empty_buckets") else []),
        *[f"- does not fit: {problem}" for problem in s.get("fit_problems") or []],
        f"- mask: {mask}",
        f"- protocol: {s['trials']} trial(s) per (task, camera) cell, base seed {s['seed']}, "
        f"{s['tuples_per_bucket'] if s['tuples_per_bucket'] is not None else 'all'} official tuple(s) per bucket",
        f"- step limits: {s['max_steps']}; open-loop steps per chunk: {s['num_execute_steps'] or 'full chunk'}",
        f"- episodes: {data['num_episodes']}; success rates with Wilson 95% intervals (episodes pooled)", "",
        "## Per bucket", "", "| bucket | tasks | success [95% CI] |", "|---|---:|---|",
    ]
    for name, b in data["buckets"].items():
        lines.append(f"| {name} | {b['num_tasks']} | {_pct(SuccessRate(**{k: b[k] for k in _RATE_KEYS}))} |")
    lines += ["", "## Per task and bucket", "", "| task | bucket | success [95% CI] |", "|---|---|---|"]
    for task, buckets in data["env_tasks"].items():
        for name, r in buckets.items():
            lines.append(f"| {task} | {name} | {_pct(SuccessRate(**r))} |")
    lines += ["", "## Per (task, camera) cell", "", "| task_id | bucket | success [95% CI] |", "|---|---|---|"]
    for tid, t in data["tasks"].items():
        lines.append(f"| {tid} | {t['bucket']} | {_pct(SuccessRate(**{k: t[k] for k in _RATE_KEYS}))} |")
    return "\n".join(lines) + "\n"


_RATE_KEYS = ("successes", "trials", "rate", "low", "high")


def _trained_on_line(record: dict[str, Any] | None) -> str:
    if record is None:
        return "not recorded in the checkpoint"
    from scvc_lightning.checkpoints import TrainedOn

    trained = TrainedOn.from_dict(record)
    texts = sorted(trained.instructions)
    return f"{trained.describe()}; instructions: {', '.join(repr(t) for t in texts[:3])}" + (
        f" and {len(texts) - 3} more" if len(texts) > 3 else "")


def write_summary(out: Path, settings: dict[str, Any]) -> tuple[dict[str, Any], str]:
    """Summarise ``out/episodes.jsonl`` into ``summary.json`` and ``summary.md``; returns both."""
    data = summary_dict(summarise(read_records(out / RESULTS_FILENAME)), settings)
    text = summary_markdown(data)
    write_atomic(out / SUMMARY_JSON, json.dumps(data, indent=1) + "\n")
    write_atomic(out / SUMMARY_MD, text)
    return data, text


def _run_cells(config: EvalConfig, settings: WorkerSettings, todo: list[EvalCell], videos: set[tuple[str, int]],
               results_path: Path, show_progress: bool) -> None:
    from tqdm import tqdm

    done_successes, done_count = 0, 0
    bar = tqdm(total=len(todo), unit="ep", desc="scvc eval", disable=not show_progress, file=sys.stderr)

    def record_result(record_dict: dict) -> None:
        nonlocal done_successes, done_count
        from scvc_lightning.evaluation.records import EpisodeRecord

        record = EpisodeRecord.from_dict(record_dict)
        append_record(results_path, record)
        done_count += 1
        done_successes += int(record.success)
        bar.update(1)
        bar.set_postfix_str(f"success {done_successes}/{done_count}")

    batches = batch_cells(todo, config.batch_size)
    try:
        if config.workers == 1 or len(batches) <= 1:
            with _torch_threads(config.threads_per_worker):
                evaluator = Evaluator(settings)
                if config.batch_size == 1:
                    for cell in todo:
                        record, _ = evaluator.run(cell, cell.key in videos)
                        record_result(record.to_dict())
                else:
                    for batch in batches:
                        evaluator.run_batch(batch, [c.key in videos for c in batch],
                                            on_done=lambda record, _: record_result(record.to_dict()))
        else:
            context = mp.get_context("spawn")
            with context.Pool(min(config.workers, len(batches)), initializer=init_worker,
                              initargs=(settings,)) as pool:
                if config.batch_size == 1:
                    for record_dict, _ in pool.imap_unordered(run_in_worker, [(c, c.key in videos) for c in todo]):
                        record_result(record_dict)
                else:
                    jobs = [(batch, [c.key in videos for c in batch]) for batch in batches]
                    for done in pool.imap_unordered(run_batch_in_worker, jobs):
                        for record_dict, _ in done:
                            record_result(record_dict)
    finally:
        bar.close()


def part_dir(out: Path, shard_index: int, num_shards: int) -> Path:
    """The run directory of part ``shard_index`` of a ``num_shards``-part (job-array) evaluation."""
    return Path(out) / f"part-{shard_index:04d}-of-{num_shards:04d}"


def shard_cells(cells: Sequence[Any], shard_index: int, num_shards: int) -> list[Any]:
    """The cells of part ``shard_index`` of ``num_shards``: every ``num_shards``-th (task, camera), all its trials."""
    if num_shards < 1 or not 0 <= shard_index < num_shards:
        raise EvalConfigError(f"--shard-index must be in [0, --num-shards) and --num-shards >= 1, got {shard_index} "
                              f"and {num_shards}")
    order = {name: i for i, name in enumerate(dict.fromkeys(c.task_id for c in cells))}
    return [c for c in cells if order[c.task_id] % num_shards == shard_index]


def merge_part_records(out: Path, cells: Sequence[Any], base: dict[str, Any], num_shards: int) -> list[Any]:
    """Check that every part of ``out`` holds exactly its cells under the ``base`` fingerprint, then write their union
    to ``out/episodes.jsonl`` (idempotent); returns the records. Raises naming every part that is not ready."""
    from scvc_lightning.evaluation.records import read_records

    records: list[Any] = []
    problems: list[str] = []
    for index in range(num_shards):
        part = part_dir(out, index, num_shards)
        expected = {c.key for c in shard_cells(cells, index, num_shards)}
        stored = part / FINGERPRINT_FILENAME
        if not (part / RESULTS_FILENAME).is_file() or not stored.is_file():
            problems.append(f"{part.name}: not run yet ({len(expected)} episodes)")
            continue
        if not _same_evaluation(json.loads(stored.read_text()), {**base, "part": [index, num_shards]}) or \
                json.loads(stored.read_text()).get("part") != [index, num_shards]:
            problems.append(f"{part.name}: written with other settings or another checkpoint")
            continue
        part_records = read_records(part / RESULTS_FILENAME)
        missing = expected - {r.cell for r in part_records}
        if missing:
            problems.append(f"{part.name}: {len(missing)} of {len(expected)} episodes missing (rerun that part)")
        records += part_records
    if problems:
        raise EvalConfigError(f"cannot merge {out}: " + "; ".join(problems))
    _check_fingerprint(out, base)
    with _exclusive(out):
        write_atomic(out / RESULTS_FILENAME, "".join(r.to_json() + "\n" for r in records))
        return read_records(out / RESULTS_FILENAME)


def evaluate(config: EvalConfig, ckpt: str | Path, out: str | Path, show_progress: bool = True, *,
             shard_index: int | None = None, num_shards: int | None = None) -> dict[str, Any]:
    """Run (or resume) the evaluation of ``ckpt`` into ``out``, or one job-array part of it (``shard_index`` of
    ``num_shards``, into ``out/part-I-of-N``; :func:`merge` joins the parts); returns the summary dict."""
    from scvc_lightning.evaluation.records import done_cells

    ckpt, out = Path(ckpt), Path(out)
    if not ckpt.is_file():
        raise EvalConfigError(f"--ckpt {str(ckpt)!r} does not exist; pass the .ckpt written by `scvc fit`")
    cameras = bucket_cameras(config.buckets, config.tuples_per_bucket, config.official_tasks, config.carve)
    cells = plan_cells(config.tasks, cameras, config.trials, config.seed, config.init_states)
    from scvc_lightning.checkpoints import ROBOSUITE, EvalTasks
    from scvc_lightning.sim.env import TASKS

    fit = checked_checkpoint(ckpt, EvalTasks(ROBOSUITE, {t: TASKS.get(t, t) for t in config.tasks},
                                             config.image_size), config.allow_mismatch)
    current = fingerprint(config, ckpt)
    if num_shards is not None:
        cells = shard_cells(cells, shard_index or 0, num_shards)
        out = part_dir(out, shard_index or 0, num_shards)
        current = {**current, "part": [shard_index or 0, num_shards]}
    _check_fingerprint(out, current)
    results_path = out / RESULTS_FILENAME
    start = time.perf_counter()
    with _exclusive(out):
        done = done_cells(results_path)
        planned = {c.key for c in cells}
        stray = sorted(done - planned)
        if stray:
            raise EvalConfigError(f"{results_path} holds cells this config does not plan, e.g. {stray[:3]}; it was "
                                  "written by another evaluation: use another --out")
        todo = [c for c in cells if c.key not in done]
        videos = video_cells(cells, config.videos)
        settings = WorkerSettings(
            ckpt=str(ckpt), weights=config.weights, max_steps=dict(config.max_steps),
            num_execute_steps=config.num_execute_steps, num_sample_steps=config.num_sample_steps,
            chunk_size=config.chunk_size, mask=config.mask_spec, msaa=config.msaa, reflections=config.reflections,
            video_dir=str(out / VIDEO_DIRNAME), num_threads=config.threads_per_worker, env_step=config.env_step)
        if todo:
            _run_cells(config, settings, todo, videos, results_path, show_progress)
        records = read_records(results_path)
    weights = sorted({r.extras.get("weights", config.weights) for r in records}) or [config.weights]
    summary_settings = {**config.to_dict(), "ckpt": str(ckpt), "weights": ", ".join(weights), **fit,
                        "num_planned_episodes": len(cells), "num_run_now": len(todo),
                        "seconds_this_call": round(time.perf_counter() - start, 2)}
    data, text = write_summary(out, summary_settings)
    print(text)
    return data


def merge(config: EvalConfig, ckpt: str | Path, out: str | Path, num_shards: int) -> dict[str, Any]:
    """Join the ``num_shards`` parts of an evaluation into ``out`` (:func:`merge_part_records`) with its summary."""
    from scvc_lightning.checkpoints import ROBOSUITE, EvalTasks
    from scvc_lightning.sim.env import TASKS

    ckpt, out = Path(ckpt), Path(out)
    start = time.perf_counter()
    cameras = bucket_cameras(config.buckets, config.tuples_per_bucket, config.official_tasks, config.carve)
    cells = plan_cells(config.tasks, cameras, config.trials, config.seed, config.init_states)
    records = merge_part_records(out, cells, fingerprint(config, ckpt), num_shards)
    fit = checked_checkpoint(ckpt, EvalTasks(ROBOSUITE, {t: TASKS.get(t, t) for t in config.tasks},
                                             config.image_size), config.allow_mismatch)
    weights = sorted({r.extras.get("weights", config.weights) for r in records}) or [config.weights]
    data, text = write_summary(out, {**config.to_dict(), "ckpt": str(ckpt), "weights": ", ".join(weights), **fit,
                                     "num_planned_episodes": len(cells), "num_run_now": 0,
                                     "seconds_this_call": round(time.perf_counter() - start, 2)})
    print(text)
    return data
