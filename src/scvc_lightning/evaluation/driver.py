"""The one evaluation driver (paper Sec. V-C, Sec. VI): run, resume, split and merge the evaluation of a checkpoint.

    scvc eval --config configs/eval.yaml --ckpt runs/.../last.ckpt --out evals/method [--workers 2]
    scvc eval ... --shard-index $SLURM_ARRAY_TASK_ID --num-shards 64     # one job-array part
    scvc eval ... --merge --num-shards 64                                # after the array: one run directory

The config names its benchmark (``benchmark``, default ``robosuite``), and :data:`BENCHMARKS` maps the name to the
module that implements the :class:`~scvc_lightning.evaluation.benchmark.Benchmark` protocol; ``scvc eval``,
``BucketedEval`` and ``scvc experiment`` all choose through this one table. Everything below is the same for every
benchmark.

Resume. :func:`evaluate` runs ``trials`` episodes for every cell the benchmark plans. Each finished episode is
appended to ``OUT/episodes.jsonl`` at once (fsynced), so an interrupted run loses only the episodes in flight;
running the same command again skips the finished cells and runs the rest, which repeats and loses nothing.
``OUT/eval_config.json`` fingerprints the settings that decide the results (config, checkpoint hash, task-file
hashes), and a rerun with different ones is refused instead of mixing two evaluations in one file. At the end the
per-bucket, per-task-and-bucket and per-cell success rates with Wilson 95% intervals are written to
``OUT/summary.md`` and ``OUT/summary.json`` (:mod:`~scvc_lightning.evaluation.summary`); ``scvc compare`` pairs
two such directories.

Workers and batches. ``workers: W`` spawns W processes, each with its own policy copy and envs; the benchmark
groups the cells into jobs (lists of lock-step batches) and the pool hands out jobs. ``batch_size: B`` runs up to
B cells in lock-step, each in its own env, with one batched sampler call per replanning step
(:func:`~scvc_lightning.evaluation.rollout.run_episodes`). Results depend on neither W nor B (the sampler's float
rounding aside), because every episode is a function of its cell and seed alone. Records are appended as episodes
finish; with several workers a job's records arrive when the job is done, so a killed run loses at most the jobs
in flight.

Job arrays. ``shard_index`` of ``num_shards`` runs every ``num_shards``-th (task, camera) cell, all its trials,
into ``OUT/part-I-of-N/``, a run directory of its own; :func:`merge` checks that every part holds exactly its cells
under the same settings and writes their union to ``OUT/episodes.jsonl`` with the summary.
"""

from __future__ import annotations

import contextlib
import fcntl
import importlib
import json
import logging
import multiprocessing as mp
import sys
import time
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

from scvc_lightning.evaluation.benchmark import Benchmark, Evaluator
from scvc_lightning.evaluation.config import EvalConfig, EvalConfigError, WorkerSettings, read_eval_yaml
from scvc_lightning.evaluation.records import (RESULTS_FILENAME, EpisodeRecord, append_record, done_cells,
                                               read_records)
from scvc_lightning.evaluation.rollout import video_cells
from scvc_lightning.evaluation.summary import write_summary
from scvc_lightning.runs import changed_keys, check_settings, sha256_file, write_atomic

log = logging.getLogger(__name__)

# benchmark name -> the module whose ``BENCHMARK`` implements it (imported when first used)
BENCHMARKS = {
    "robosuite": "scvc_lightning.evaluation.robosuite",
    "liberoplus": "scvc_lightning.evaluation.liberoplus",
}
DEFAULT_BENCHMARK = "robosuite"
FINGERPRINT_FILENAME = "eval_config.json"
LOCK_FILENAME = ".scvc_eval.lock"
VIDEO_DIRNAME = "videos"
# result keys added after run directories were written, with the value those runs had: a directory without the key
# is the same evaluation as one with its default
ADDED_RESULT_KEYS = {"init_states": "shared", "tuples_per": "suite"}


# ----------------------------------------------------------------------------------------------------------------
# The table


def get_benchmark(name: str) -> Benchmark:
    """The benchmark called ``name`` in :data:`BENCHMARKS`."""
    if name not in BENCHMARKS:
        raise EvalConfigError(f"eval config: benchmark={name!r} is unknown; use one of {sorted(BENCHMARKS)}")
    return importlib.import_module(BENCHMARKS[name]).BENCHMARK


def config_class(data: Mapping[str, Any]) -> type[EvalConfig]:
    """The config class of the benchmark ``data`` names (``benchmark``, default robosuite)."""
    return get_benchmark(data.get("benchmark", DEFAULT_BENCHMARK)).config_class


def load_eval_config(data: Mapping[str, Any] | str | Path, source: str | None = None) -> EvalConfig:
    """The validated eval config of a mapping or an eval YAML, of the class of the benchmark it names."""
    if not isinstance(data, Mapping):
        source, data = source or str(data), read_eval_yaml(data)
    return config_class(data).from_dict(dict(data), source or "<dict>")


def benchmark_of(config: EvalConfig) -> Benchmark:
    return get_benchmark(config.benchmark)


# ----------------------------------------------------------------------------------------------------------------
# Run directories: fingerprint, lock, parts


def fingerprint(config: EvalConfig, ckpt: Path) -> dict[str, Any]:
    """What decides the results of a run directory: the config's result keys, the checkpoint's hash and the hashes
    of the task files the plan reads (the packaged task classification when ``official_tasks`` is null)."""
    from scvc_lightning.protocol.tasks import packaged_classification

    settings = {k: v for k, v in config.to_dict().items() if k not in config.NON_RESULT_KEYS}
    tasks = Path(config.official_tasks) if config.official_tasks is not None else packaged_classification()
    if tasks.is_file():
        settings["official_tasks"] = {"path": config.official_tasks, "sha256": sha256_file(tasks)}
    if config.carve is not None and Path(config.carve).is_file():
        settings["carve"] = {"path": config.carve, "sha256": sha256_file(Path(config.carve))}
    return {"config": settings, "ckpt": {"path": str(ckpt), "sha256": sha256_file(ckpt)}}


def same_evaluation(stored: Mapping[str, Any], current: Mapping[str, Any]) -> bool:
    """The checkpoint's hash and the result keys decide; a moved checkpoint file is the same evaluation."""
    config = {**{k: v for k, v in ADDED_RESULT_KEYS.items() if k in current["config"]}, **stored["config"]}
    return (stored["ckpt"]["sha256"] == current["ckpt"]["sha256"] and config == current["config"]
            and stored.get("part") == current.get("part"))


def check_fingerprint(out: Path, current: dict[str, Any]) -> None:
    """Write ``out``'s fingerprint, or refuse when it holds an evaluation with other settings (naming them)."""
    def refuse(stored: dict[str, Any]) -> EvalConfigError:
        diff = changed_keys(stored["config"], current["config"])
        if stored["ckpt"]["sha256"] != current["ckpt"]["sha256"]:
            diff.append("ckpt")
        if stored.get("part") != current.get("part"):
            diff.append("part")
        return EvalConfigError(f"{out} holds an evaluation with different settings ({', '.join(diff)}); resuming "
                               "would mix two evaluations in one file. Use another --out, or delete it")

    check_settings(out / FINGERPRINT_FILENAME, current, refuse, same=same_evaluation)


@contextlib.contextmanager
def exclusive(out: Path) -> Iterator[None]:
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


def part_dir(out: str | Path, shard_index: int, num_shards: int) -> Path:
    """The run directory of part ``shard_index`` of a ``num_shards``-part (job-array) evaluation."""
    return Path(out) / f"part-{shard_index:04d}-of-{num_shards:04d}"


def shard_cells(cells: Sequence[Any], shard_index: int, num_shards: int) -> list[Any]:
    """The cells of part ``shard_index`` of ``num_shards``: every ``num_shards``-th (task, camera), all its trials."""
    if num_shards < 1 or not 0 <= shard_index < num_shards:
        raise EvalConfigError(f"--shard-index must be in [0, --num-shards) and --num-shards >= 1, got {shard_index} "
                              f"and {num_shards}")
    order = {name: i for i, name in enumerate(dict.fromkeys(c.task_id for c in cells))}
    return [c for c in cells if order[c.task_id] % num_shards == shard_index]


def checked_checkpoint(ckpt: Path, config: EvalConfig, cells: Sequence[Any]) -> dict[str, Any]:
    """Check that ``ckpt`` fits the evaluation (:func:`scvc_lightning.checkpoints.check_fit`, against the
    benchmark's tasks); returns what the summary keeps: ``trained_on`` and ``fit_problems``."""
    from scvc_lightning.checkpoints import check_fit, read_trained_on

    trained = read_trained_on(ckpt)
    problems = check_fit(trained, benchmark_of(config).eval_tasks(config, cells),
                         allow_mismatch=config.allow_mismatch, where=f"--ckpt {ckpt}")
    return {"trained_on": None if trained is None else trained.to_dict(),
            "fit_problems": [f"{p.what}: {p.message}" for p in problems]}


# ----------------------------------------------------------------------------------------------------------------
# Running cells: in this process or in worker processes


@contextlib.contextmanager
def torch_threads(num: int) -> Iterator[None]:
    """torch limited to ``num`` threads inside the block."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(num)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def run_job(evaluator: Evaluator, job: Sequence[Sequence[Any]], videos: set[tuple[str, int]],
            on_done: Any) -> None:
    """One job of lock-step batches with ``evaluator``, in order; ``on_done(record, videos)`` per episode. Batches of
    one cell run one at a time (:meth:`Evaluator.run`), larger ones in lock-step (:meth:`Evaluator.run_batch`)."""
    for batch in job:
        if len(batch) == 1:
            on_done(*evaluator.run(batch[0], batch[0].key in videos))
        else:
            evaluator.run_batch(batch, [c.key in videos for c in batch], on_done=on_done)


_WORKER: Evaluator | None = None  # the evaluator of a spawned worker process


def init_worker(settings: WorkerSettings) -> None:
    """Pool initializer: one evaluator (one policy) per worker process, torch limited to its threads."""
    import torch

    global _WORKER
    torch.set_num_threads(settings.config.threads_per_worker)
    _WORKER = benchmark_of(settings.config).evaluator(settings)


def run_job_in_worker(task: tuple[list[list[Any]], set[tuple[str, int]]]) -> list[dict[str, Any]]:
    """One job in this worker; returns its records (as dicts) in the order its episodes finished."""
    job, videos = task
    if _WORKER is None:
        raise RuntimeError("run_job_in_worker called in a process without init_worker")
    done: list[dict[str, Any]] = []
    run_job(_WORKER, job, videos, lambda record, _: done.append(record.to_dict()))
    return done


def run_cells(settings: WorkerSettings, todo: list[Any], videos: set[tuple[str, int]], results: Path,
              show_progress: bool) -> None:
    """Run ``todo`` (the benchmark's jobs over ``config.workers`` processes) appending each record to ``results``."""
    from tqdm import tqdm

    config = settings.config
    counts = [0, 0]
    bar = tqdm(total=len(todo), unit="ep", desc=f"scvc eval {config.benchmark}", disable=not show_progress,
               file=sys.stderr)

    def record(rec: EpisodeRecord) -> None:
        append_record(results, rec)
        counts[0] += int(rec.success)
        counts[1] += 1
        bar.update(1)
        bar.set_postfix_str(f"success {counts[0]}/{counts[1]}")

    jobs = benchmark_of(config).groups(todo, config.batch_size)
    try:
        if config.workers == 1 or len(jobs) <= 1:
            with torch_threads(config.threads_per_worker):
                evaluator = benchmark_of(config).evaluator(settings)
                try:
                    for job in jobs:
                        run_job(evaluator, job, videos, lambda rec, _: record(rec))
                finally:
                    evaluator.close()
        else:
            context = mp.get_context("spawn")
            with context.Pool(min(config.workers, len(jobs)), initializer=init_worker, initargs=(settings,)) as pool:
                for done in pool.imap_unordered(run_job_in_worker, [(job, videos) for job in jobs]):
                    for record_dict in done:
                        record(EpisodeRecord.from_dict(record_dict))
    finally:
        bar.close()


# ----------------------------------------------------------------------------------------------------------------
# evaluate and merge


def _summary_settings(config: EvalConfig, ckpt: Path, records: Sequence[EpisodeRecord], all_cells: Sequence[Any],
                      num_planned: int, num_run: int, start: float, fit: dict[str, Any]) -> dict[str, Any]:
    weights = sorted({r.extras.get("weights", config.weights) for r in records}) or [config.weights]
    return {**config.to_dict(), "ckpt": str(ckpt), "weights": ", ".join(weights), **fit,
            **benchmark_of(config).summary_notes(config, all_cells), "num_planned_episodes": num_planned,
            "num_run_now": num_run, "seconds_this_call": round(time.perf_counter() - start, 2)}


def evaluate(config: EvalConfig, ckpt: str | Path, out: str | Path, *, shard_index: int | None = None,
             num_shards: int | None = None, show_progress: bool = True) -> dict[str, Any]:
    """Run (or resume) the evaluation of ``ckpt`` into ``out``, or one job-array part of it (``shard_index`` of
    ``num_shards``, into ``out/part-I-of-N``; :func:`merge` joins the parts); returns the summary dict."""
    ckpt, out = Path(ckpt), Path(out)
    if not ckpt.is_file():
        raise EvalConfigError(f"--ckpt {str(ckpt)!r} does not exist; pass the .ckpt written by `scvc fit`")
    if shard_index is not None and num_shards is None:
        raise EvalConfigError("--shard-index needs --num-shards")
    start = time.perf_counter()
    all_cells = benchmark_of(config).plan_cells(config)
    fit = checked_checkpoint(ckpt, config, all_cells)
    current = fingerprint(config, ckpt)
    cells = all_cells
    if num_shards is not None:
        cells = shard_cells(all_cells, shard_index or 0, num_shards)
        out = part_dir(out, shard_index or 0, num_shards)
        current = {**current, "part": [shard_index or 0, num_shards]}
    check_fingerprint(out, current)
    results = out / RESULTS_FILENAME
    with exclusive(out):
        done = done_cells(results)
        stray = sorted(done - {c.key for c in cells})
        if stray:
            raise EvalConfigError(f"{results} holds cells this config does not plan, e.g. {stray[:3]}; it was written "
                                  "by another evaluation: use another --out")
        todo = [c for c in cells if c.key not in done]
        results.touch()  # a job-array part with no cells is a complete part with no records
        settings = WorkerSettings(config=config, ckpt=str(ckpt), video_dir=str(out / VIDEO_DIRNAME))
        if todo:
            run_cells(settings, todo, video_cells(cells, config.videos), results, show_progress)
        records = read_records(results)
    data, _ = write_summary(out, _summary_settings(config, ckpt, records, all_cells, len(cells), len(todo), start, fit))
    return data


def merge_part_records(out: Path, cells: Sequence[Any], base: dict[str, Any], num_shards: int) -> list[EpisodeRecord]:
    """Check that every part of ``out`` holds exactly its cells under the ``base`` fingerprint, then write their union
    to ``out/episodes.jsonl`` (idempotent); returns the records. Raises naming every part that is not ready."""
    records: list[EpisodeRecord] = []
    problems: list[str] = []
    for index in range(num_shards):
        part = part_dir(out, index, num_shards)
        expected = {c.key for c in shard_cells(cells, index, num_shards)}
        stored = part / FINGERPRINT_FILENAME
        if not (part / RESULTS_FILENAME).is_file() or not stored.is_file():
            problems.append(f"{part.name}: not run yet ({len(expected)} episodes)")
            continue
        if not same_evaluation(json.loads(stored.read_text()), {**base, "part": [index, num_shards]}):
            problems.append(f"{part.name}: written with other settings or another checkpoint")
            continue
        part_records = read_records(part / RESULTS_FILENAME)
        missing = expected - {r.cell for r in part_records}
        if missing:
            problems.append(f"{part.name}: {len(missing)} of {len(expected)} episodes missing (rerun that part)")
        records += part_records
    if problems:
        raise EvalConfigError(f"cannot merge {out}: " + "; ".join(problems))
    check_fingerprint(out, base)
    with exclusive(out):
        write_atomic(out / RESULTS_FILENAME, "".join(r.to_json() + "\n" for r in records))
        return read_records(out / RESULTS_FILENAME)


def merge(config: EvalConfig, ckpt: str | Path, out: str | Path, num_shards: int) -> dict[str, Any]:
    """Join the ``num_shards`` parts of an evaluation into ``out`` (:func:`merge_part_records`) with its summary;
    returns the summary dict."""
    ckpt, out = Path(ckpt), Path(out)
    start = time.perf_counter()
    cells = benchmark_of(config).plan_cells(config)
    records = merge_part_records(out, cells, fingerprint(config, ckpt), num_shards)
    fit = checked_checkpoint(ckpt, config, cells)
    data, _ = write_summary(out, _summary_settings(config, ckpt, records, cells, len(cells), 0, start, fit))
    return data
