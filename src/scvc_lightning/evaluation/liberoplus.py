"""``scvc eval`` on the real LIBERO-Plus camera track (a config with ``benchmark: liberoplus``).

    scvc eval --config configs/eval_liberoplus.yaml --ckpt last.ckpt --out evals/method [--workers 2]
    scvc eval ... --shard-index $SLURM_ARRAY_TASK_ID --num-shards 64     # one job-array part
    scvc eval ... --merge                                                # after the array: one run directory

Cells. The official tasks of each requested bucket (the carve spec decides, as for the robosuite evaluation;
``nominal`` is the base tasks under the benchmark's nominal camera) in the requested suites, or an explicit
``tasks`` list of official names. Trial ``k`` of a task starts from the benchmark's initial state ``k`` of its
base task (50 per task; LIBERO-Plus asks for 1 trial, the paper's bucketed comparisons 10), after LIBERO's
``num_wait_steps`` no-op steps, and the policy's sampler noise is seeded by ``episode_seed(seed, base task, k)``;
neither depends on the camera or the checkpoint, so two arms are paired. The episode then runs as
:func:`scvc_lightning.evaluation.rollout.run_episode` describes, under the suite's step limit, and succeeds when
the benchmark's own goal predicates hold. Records are the robosuite evaluation's: ``task_id`` is
``<base task>_view_<H>_<V>_<S>_<ER>_<EV>``, ``env_task`` the base task, so ``scvc compare`` works unchanged.

Parallel, batched, resumable, split. ``--workers W`` spawns W processes (one policy and one env at a time each;
cells of one task run one after another, so a task's env is built once per worker). ``batch_size: B`` runs B tasks
in lock-step in each worker (:func:`lane_batches`: a lane per task, its env built once), with one batched sampler
call per replanning step. Records go to ``OUT/episodes.jsonl`` as episodes finish and a rerun skips finished
cells. ``--shard-index I --num-shards N`` runs the cells of every N-th
task (from task I, in plan order) into ``OUT/part-I-of-N/``, a run directory of its own; ``--merge`` with the same
arguments checks that every part holds exactly its cells under the same settings and writes their union to
``OUT/episodes.jsonl`` with the summary.
"""

from __future__ import annotations

import dataclasses
import functools
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import yaml

from scvc_lightning.cameras import CameraParams
from scvc_lightning.evaluation.bucketed import (VIDEO_DIRNAME, EvalConfigError, _check_fingerprint, _exclusive,
                                                _torch_threads, check_policy_settings, checked_checkpoint,
                                                config_from_dict, merge_part_records, part_dir, shard_cells,
                                                write_summary)
from scvc_lightning.evaluation.compare import RESULTS_FILENAME
from scvc_lightning.evaluation.masking import MaskSpec, ObservationMask
from scvc_lightning.evaluation.records import EpisodeRecord, append_record, done_cells, make_task_id, read_records
from scvc_lightning.evaluation.rollout import (NOMINAL_BUCKET, EpisodeResult, EpisodeSpec, EvalPlanError,
                                               _video_frame, env_stepper, episode_seed, finish_episode, observe,
                                               run_to_records, select_tuples)
from scvc_lightning.runs import sha256_file

BENCHMARK = "liberoplus"
ALL_BUCKETS = "all"


@dataclass
class LiberoEvalConfig:
    """``configs/eval_liberoplus.yaml``; keys shared with the robosuite ``EvalConfig`` mean the same.

    suites: camera-track suites to draw tasks from (libero_spatial, libero_object, libero_goal, libero_10).
    tasks: explicit official names (camera tasks or base tasks), instead of buckets x suites; their buckets still
        come from the carve spec.
    base_tasks: only the official camera tasks of these base tasks (and, for ``nominal``, the base tasks
        themselves), bucketed by the carve spec; a bucket without a tuple among them is named (``empty_buckets``
        in the summary) and evaluates nothing. The policy of issue 20 is trained on six base tasks.
    buckets: ``nominal`` and/or carve-spec buckets, or ``all`` (nominal plus every bucket: the 1,599 camera tasks
        and the 40 base tasks).
    tuples_per_bucket: distinct official cameras per bucket, spread over its range (every task with one of them
        runs); null = every official task of the bucket.
    tuples_per: where ``tuples_per_bucket`` counts: ``suite`` (default: per bucket of each suite) or ``base_task``
        (per bucket of each base task, so that every base task with tuples in a bucket keeps some: the
        within-task contrasts of ``scvc experiment`` need them).
    official_tasks: the benchmark's task_classification.json; null = the packaged copy.
    trials: initial states per task (trial k = the benchmark's state k); 1 as LIBERO-Plus asks.
    max_steps: policy steps per suite after the wait (the LIBERO evaluation scripts' limits).
    num_wait_steps: no-op steps after each initial state while objects settle (LIBERO: 10).
    env_step: ``lean`` (default) or ``robosuite``, as in ``EvalConfig``; the lean step reproduces the benchmark's
        envs bit for bit too (their ``_post_action`` housekeeping runs as in robosuite's step).
    batch_size: tasks each worker runs in lock-step (:func:`lane_batches`), each in an env of its own, with one
        batched sampler call per replanning step; 1 runs episodes one at a time. Every lane builds its task's env
        once, as one-at-a-time evaluation does, so batching adds no construction, but every lane holds its scene
        and render context: on CPU about 0.7 to 1.1 GB and 2 to 3.5 CPU s per env at 128 px (``python -m
        scvc_lightning.benchmarks.eval_profile``), so batches of 8 take about 8 GB per worker. Default 1; larger
        batches pay where the sampler's share of an episode is large (a GPU, long episodes).
    """

    benchmark: str = BENCHMARK
    suites: list[str] = field(default_factory=lambda: ["libero_spatial", "libero_object", "libero_goal", "libero_10"])
    tasks: list[str] | None = None
    base_tasks: list[str] | None = None
    buckets: list[str] | str = field(default_factory=lambda: [NOMINAL_BUCKET, "c2_azimuth/interp",
                                                               "c2_azimuth/extrap"])
    tuples_per_bucket: int | None = None
    tuples_per: str = "suite"
    official_tasks: str | None = None
    carve: str | None = None
    trials: int = 1
    seed: int = 0
    max_steps: dict[str, int] = field(default_factory=lambda: {"libero_spatial": 220, "libero_object": 280,
                                                               "libero_goal": 300, "libero_10": 520})
    num_wait_steps: int = 10
    num_execute_steps: int | None = None
    num_sample_steps: int | None = None
    chunk_size: int | None = None  # null: the checkpoint's K (another value is refused)
    weights: str = "ema"
    mask: str | None = None
    fill: str = "black"
    msaa: bool = False
    reflections: bool = False
    workers: int = 1
    threads_per_worker: int = 1
    videos: int = 0
    env_step: str = "lean"
    batch_size: int = 1
    image_size: int | None = None  # null: the checkpoint's; a stated size must be it (EvalConfig)
    allow_mismatch: bool = False  # as EvalConfig: run a checkpoint trained on other scenes anyway

    NON_RESULT_KEYS = ("workers", "threads_per_worker", "videos", "env_step", "batch_size", "image_size",
                       "allow_mismatch")

    def __post_init__(self) -> None:
        from scvc_lightning.sim.liberoplus.tasks import SUITES

        def need(ok: bool, key: str, what: str) -> None:
            if not ok:
                raise EvalConfigError(f"eval config: {key}={getattr(self, key)!r} is invalid; {what}")

        need(self.benchmark == BENCHMARK, "benchmark", f"this evaluator runs benchmark: {BENCHMARK}")
        need(isinstance(self.suites, list) and bool(self.suites) and all(s in SUITES for s in self.suites),
             "suites", f"list some of {list(SUITES)}")
        need(self.tasks is None or (isinstance(self.tasks, list) and bool(self.tasks)), "tasks",
             "list official task names or use null")
        need(self.base_tasks is None or (isinstance(self.base_tasks, list) and bool(self.base_tasks)), "base_tasks",
             "list base task names (e.g. pick_up_the_ketchup_and_place_it_in_the_basket) or use null")
        need(self.tasks is None or self.base_tasks is None, "base_tasks", "give tasks or base_tasks, not both")
        need(self.buckets == ALL_BUCKETS or (isinstance(self.buckets, list) and bool(self.buckets)), "buckets",
             f"list e.g. [nominal, c2_azimuth/extrap] or use {ALL_BUCKETS!r}")
        need(self.tuples_per_bucket is None or self.tuples_per_bucket >= 1, "tuples_per_bucket", "use >= 1 or null")
        need(self.tuples_per in ("suite", "base_task"), "tuples_per", "use suite or base_task")
        need(1 <= self.trials <= 50, "trials", "use 1..50 (the benchmark ships 50 initial states per task)")
        need(isinstance(self.max_steps, dict) and all(self.max_steps.get(s, 0) >= 1 for s in self.suites),
             "max_steps", "map every suite to a positive step limit, e.g. {libero_goal: 300}")
        need(self.num_wait_steps >= 0, "num_wait_steps", "use >= 0")
        check_policy_settings(self, need)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "<dict>") -> "LiberoEvalConfig":
        return config_from_dict(cls, data, source, "the LIBERO-Plus eval keys")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def mask_spec(self) -> MaskSpec:
        return MaskSpec(self.mask, self.fill)


@dataclass(frozen=True)
class LiberoCell:
    """One episode: an official task (or base task), its bucket and a trial (= the initial state's index)."""

    name: str
    suite: str
    base_task: str
    camera: CameraParams
    bucket: str
    trial: int
    seed: int

    @property
    def task_id(self) -> str:
        return make_task_id(self.base_task, self.camera)

    @property
    def key(self) -> tuple[str, int]:
        return (self.task_id, self.trial)


def plan_tasks(config: LiberoEvalConfig) -> list[tuple[Any, str]]:
    """(task, bucket) pairs in plan order: suites as listed, then buckets as listed, then task names."""
    from scvc_lightning.protocol import CarveSpec, assign_buckets, bucket_of, parse_task_name
    from scvc_lightning.sim.liberoplus.tasks import catalogue, resolve_task

    carve = CarveSpec.from_yaml(config.carve) if config.carve is not None else CarveSpec.default()
    cat = catalogue(config.official_tasks)
    if config.tasks is not None:
        out = []
        for name in config.tasks:
            task = resolve_task(name, config.official_tasks)
            bucket = NOMINAL_BUCKET if task.is_nominal else bucket_of(carve, task.camera)[0]
            if bucket is None:
                raise EvalPlanError(f"{name}: {bucket_of(carve, task.camera)[1]}")
            out.append((task, bucket))
        return out
    names = [NOMINAL_BUCKET, *carve.bucket_names] if config.buckets == ALL_BUCKETS else list(config.buckets)
    if len(set(names)) != len(names):
        raise EvalPlanError(f"buckets lists a bucket twice: {names}")
    unknown = [b for b in names if b != NOMINAL_BUCKET and b not in carve.bucket_names]
    if unknown:
        raise EvalPlanError(f"unknown bucket(s) {unknown}; the carve spec defines {list(carve.bucket_names)} "
                            f"(plus {NOMINAL_BUCKET!r})")
    wanted = None
    if config.base_tasks is not None:
        wanted = set()
        for name in config.base_tasks:
            task = resolve_task(name, config.official_tasks)
            if not task.is_nominal:
                raise EvalPlanError(f"base_tasks: {name} is a camera task; name its base task {task.base_task}")
            wanted.add(task.base_task)
    out = []
    for suite in config.suites:
        camera_tasks = [t for t in cat.camera_tasks((suite,)) if wanted is None or t.base_task in wanted]
        assignment = assign_buckets(carve, [parse_task_name(t.name, suite) for t in camera_tasks])
        by_name = {t.name: t for t in camera_tasks}
        for bucket in names:
            if bucket == NOMINAL_BUCKET:
                out += [(t, bucket) for t in sorted(cat.base_tasks((suite,)), key=lambda t: t.name)
                        if wanted is None or t.base_task in wanted]
                continue
            members = assignment.buckets[bucket]
            strata = ([members] if config.tuples_per == "suite" else
                      [[t for t in members if by_name[t.name].base_task == b]
                       for b in sorted({by_name[t.name].base_task for t in members})])
            chosen = {(id(stratum), camera) for stratum in strata for camera in select_tuples(
                sorted({t.camera for t in stratum}, key=CameraParams.as_list), config.tuples_per_bucket)}
            out += [(by_name[t.name], bucket) for stratum in strata for t in sorted(stratum, key=lambda t: t.name)
                    if (id(stratum), t.camera) in chosen]
    return out


def empty_buckets(config: LiberoEvalConfig, cells: Sequence[LiberoCell]) -> list[str]:
    """The requested buckets that no planned cell falls in (e.g. no tuple among the chosen base tasks)."""
    from scvc_lightning.protocol import CarveSpec

    if config.tasks is not None:
        return []
    carve = CarveSpec.from_yaml(config.carve) if config.carve is not None else CarveSpec.default()
    names = [NOMINAL_BUCKET, *carve.bucket_names] if config.buckets == ALL_BUCKETS else list(config.buckets)
    present = {c.bucket for c in cells}
    return [b for b in names if b not in present]


def plan_cells(config: LiberoEvalConfig) -> list[LiberoCell]:
    """Every cell in plan order (task-major, then trial)."""
    cells = [LiberoCell(task.name, task.suite, task.base_task, task.camera, bucket, trial,
                        episode_seed(config.seed, task.base_task, trial))
             for task, bucket in plan_tasks(config) for trial in range(config.trials)]
    if not cells:
        raise EvalPlanError("the plan has no cells: no official task of the requested suites falls in the buckets")
    seen: set[tuple[str, int]] = set()
    for cell in cells:
        if cell.key in seen:
            raise EvalPlanError(f"{cell.name} is planned twice (listed twice, or in two requested buckets)")
        seen.add(cell.key)
    return cells


# ----------------------------------------------------------------------------------------------------------------
# Episodes and workers


def run_liberoplus_episode(env: Any, policy: Any, *, init_state: int, seed: int, max_steps: int,
                           num_wait_steps: int, mask: ObservationMask, record_video: bool = False,
                           env_step: str = "lean") -> EpisodeResult:
    """Initial state ``init_state`` and the wait, then the closed loop of ``rollout.run_episode``."""
    step = env_stepper(env, env_step)
    success = env.set_init_state(init_state, num_wait_steps, lean_step=env_step == "lean")
    policy.reset(seed)
    mask.reset(seed)
    frames: list[np.ndarray] = []
    plans_before, steps = policy.num_plans, 0
    while steps < max_steps and not success:
        if policy.needs_observation or record_video:
            seen = mask(observe(env, policy.needs_wrist))
            if policy.needs_observation:
                policy.plan(seen)
            if record_video:
                frames.append(_video_frame(seen.scene, policy.last_plan.future_scene))
        _, success = step(policy.next_action())
        steps += 1
    if record_video:
        last = policy.last_plan.future_scene if policy.last_plan is not None else None
        frames.append(_video_frame(mask(observe(env, policy.needs_wrist)).scene, last))
    return EpisodeResult(success=success, steps=steps, num_plans=policy.num_plans - plans_before, frames=frames)


@dataclass(frozen=True)
class LiberoWorkerSettings:
    ckpt: str
    weights: str = "ema"
    max_steps: dict[str, int] = field(default_factory=dict)
    num_wait_steps: int = 10
    num_execute_steps: int | None = None
    num_sample_steps: int | None = None
    chunk_size: int | None = None
    mask: MaskSpec = MaskSpec()
    msaa: bool = False
    reflections: bool = False
    official_tasks: str | None = None
    video_dir: str | None = None
    num_threads: int = 1
    env_step: str = "lean"
    trials: int = 1  # trials per task: their fixture poses are computed at once (sim.liberoplus.fixtures)


class LiberoEvaluator:
    """One policy; one benchmark env at a time (built when the task changes, the previous one closed)."""

    def __init__(self, settings: LiberoWorkerSettings, policy: Any = None) -> None:
        from scvc_lightning.evaluation.policy import SCVCPolicy

        self.settings = settings
        self.policy = policy if policy is not None else SCVCPolicy.from_checkpoint(
            settings.ckpt, weights=settings.weights, num_execute_steps=settings.num_execute_steps,
            num_sample_steps=settings.num_sample_steps, chunk_size=settings.chunk_size)
        if settings.mask.target == "wrist" and not self.policy.needs_wrist:
            raise EvalPlanError("mask='wrist' but this checkpoint's layout never sees the wrist camera; the wrist "
                                "audit needs a wrist-enabled (cosmos_wrist) checkpoint")
        height, width = self.policy.image_size
        if height != width:
            raise EvalPlanError(f"the checkpoint's images are {height}x{width}; the simulator renders square images")
        self.mask = ObservationMask(settings.mask)
        self._envs: dict[int, Any] = {}  # lane -> the env of the task it last ran (one-at-a-time: lane 0)

    def env_for(self, name: str, lane: int = 0) -> Any:
        """The env of task ``name`` for ``lane``: kept while the lane's task stays, rebuilt when it changes."""
        from scvc_lightning.sim.liberoplus.env import make_liberoplus_env

        env = self._envs.get(lane)
        if env is None or env.benchmark_task.name != name:
            if env is not None:
                env.close()
            env = self._envs[lane] = make_liberoplus_env(
                name, image_size=self.policy.image_size[0], msaa=self.settings.msaa,
                reflections=self.settings.reflections, classification=self.settings.official_tasks)
            env.planned_trials = self.settings.trials
        return env

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()

    def run(self, cell: LiberoCell, record_video: bool = False) -> tuple[EpisodeRecord, list[str]]:
        env = self.env_for(cell.name)
        result = run_liberoplus_episode(env, self.policy, init_state=cell.trial, seed=cell.seed,
                                        max_steps=self.settings.max_steps[cell.suite],
                                        num_wait_steps=self.settings.num_wait_steps, mask=self.mask,
                                        record_video=record_video, env_step=self.settings.env_step)
        return self._finish(cell, result, record_video)

    def run_batch(self, cells: Sequence[LiberoCell], record_video: Sequence[bool],
                  on_done: Callable[[EpisodeRecord, list[str]], None] | None = None
                  ) -> list[tuple[EpisodeRecord, list[str]]]:
        """Run ``cells`` (distinct tasks, :func:`lane_batches`) in lock-step with ``rollout.run_episodes``: cell ``i``
        in lane ``i``'s env, started as :func:`run_liberoplus_episode` starts it. ``on_done(record, videos)`` is
        called as each episode finishes; returns them in order."""
        if len(record_video) != len(cells):
            raise ValueError(f"run_batch: {len(cells)} cells but {len(record_video)} record_video flags")
        wanted = [c.name for c in cells]
        if len(set(wanted)) != len(cells):
            raise ValueError("run_batch: a LIBERO-Plus batch runs distinct tasks, one lane each; use lane_batches")
        # a task keeps the lane whose env it ran in; the other tasks take lanes whose tasks are done (closed first)
        held = {env.benchmark_task.name: lane for lane, env in self._envs.items()}
        for lane in [lane for name, lane in held.items() if name not in wanted]:
            self._envs.pop(lane).close()
        free = iter(lane for lane in range(len(cells) + len(held)) if lane not in held.values() or
                    self._envs.get(lane) is None)
        lanes = [held[name] if name in held and held[name] in self._envs else next(free) for name in wanted]
        specs = []
        for lane, cell, video in zip(lanes, cells, record_video):
            env = self.env_for(cell.name, lane)
            start = functools.partial(env.set_init_state, cell.trial, self.settings.num_wait_steps,
                                      lean_step=self.settings.env_step == "lean")
            specs.append(EpisodeSpec(env=env, camera=cell.camera, seed=cell.seed,
                                     max_steps=self.settings.max_steps[cell.suite],
                                     mask=ObservationMask(self.settings.mask), record_video=video,
                                     env_step=self.settings.env_step, start=start))
        return run_to_records(self.policy, specs, lambda i, result: self._finish(cells[i], result, record_video[i]),
                              on_done)

    def _finish(self, cell: LiberoCell, result: EpisodeResult, record_video: bool) -> tuple[EpisodeRecord, list[str]]:
        extras = {**self.settings.mask.extras(), "weights": self.policy.weights, "benchmark": BENCHMARK,
                  "suite": cell.suite, "official_name": cell.name, "init_state": cell.trial}
        return finish_episode(cell, cell.base_task, result, self.settings.video_dir if record_video else None, extras)


def lane_batches(cells: Sequence[LiberoCell], batch_size: int) -> list[list[list[LiberoCell]]]:
    """The cells as groups of at most ``batch_size`` tasks (in plan order), each a list of lock-step batches:
    batch ``k`` of a group holds the ``k``-th remaining trial of each of its tasks, task ``i`` in lane ``i``.

    So a lane keeps its task's env for all of the task's trials (one construction per task, as one at a time); a
    group is the unit a worker runs."""
    if batch_size < 1:
        raise EvalPlanError(f"batch_size must be >= 1, got {batch_size}")
    by_task: dict[str, list[LiberoCell]] = {}
    for cell in cells:
        by_task.setdefault(cell.name, []).append(cell)
    tasks = list(by_task.values())
    groups = []
    for first in range(0, len(tasks), batch_size):
        group = tasks[first:first + batch_size]
        longest = max(len(t) for t in group)
        groups.append([[t[k] for t in group if k < len(t)] for k in range(longest)])
    return groups


_WORKER: LiberoEvaluator | None = None


def init_worker(settings: LiberoWorkerSettings) -> None:
    import torch

    global _WORKER
    torch.set_num_threads(settings.num_threads)
    _WORKER = LiberoEvaluator(settings)


def run_in_worker(task: tuple[LiberoCell, bool]) -> tuple[dict, list[str]]:
    cell, record_video = task
    if _WORKER is None:
        raise RuntimeError("run_in_worker called in a process without init_worker")
    record, videos = _WORKER.run(cell, record_video)
    return record.to_dict(), videos


def run_group_in_worker(task: tuple[list[list[LiberoCell]], set[tuple[str, int]]]) -> list[tuple[dict, list[str]]]:
    """One group of :func:`lane_batches` in this worker: its batches in order, lanes keeping their envs."""
    batches, videos = task
    if _WORKER is None:
        raise RuntimeError("run_group_in_worker called in a process without init_worker")
    return [(record.to_dict(), paths) for batch in batches
            for record, paths in _WORKER.run_batch(batch, [c.key in videos for c in batch])]


# ----------------------------------------------------------------------------------------------------------------
# Runs


def fingerprint(config: LiberoEvalConfig, ckpt: Path) -> dict[str, Any]:
    """What decides the results (the config's result keys, the checkpoint and file hashes)."""
    from scvc_lightning.protocol.tasks import packaged_classification

    settings = {k: v for k, v in config.to_dict().items() if k not in LiberoEvalConfig.NON_RESULT_KEYS}
    tasks_file = Path(config.official_tasks) if config.official_tasks is not None else packaged_classification()
    settings["official_tasks"] = {"path": str(config.official_tasks), "sha256": sha256_file(tasks_file)}
    if config.carve is not None and Path(config.carve).is_file():
        settings["carve"] = {"path": config.carve, "sha256": sha256_file(Path(config.carve))}
    return {"config": settings, "ckpt": {"path": str(ckpt), "sha256": sha256_file(ckpt)}}


def _video_keys(cells: Sequence[LiberoCell], num: int) -> set[tuple[str, int]]:
    order = sorted(range(len(cells)), key=lambda i: (cells[i].trial, i))
    return {cells[i].key for i in order[: max(0, num)]}


def _run(config: LiberoEvalConfig, settings: LiberoWorkerSettings, todo: list[LiberoCell],
         videos: set[tuple[str, int]], results: Path, show_progress: bool) -> None:
    from tqdm import tqdm

    bar = tqdm(total=len(todo), unit="ep", desc="scvc eval liberoplus", disable=not show_progress, file=sys.stderr)
    counts = [0, 0]

    def record(record_dict: dict) -> None:
        rec = EpisodeRecord.from_dict(record_dict)
        append_record(results, rec)
        counts[0] += int(rec.success)
        counts[1] += 1
        bar.update(1)
        bar.set_postfix_str(f"success {counts[0]}/{counts[1]}")

    groups = lane_batches(todo, config.batch_size)
    try:
        if config.workers == 1 or len(todo) <= 1 or (config.batch_size > 1 and len(groups) <= 1):
            with _torch_threads(config.threads_per_worker):
                evaluator = LiberoEvaluator(settings)
                try:
                    if config.batch_size == 1:
                        for cell in todo:
                            rec, _ = evaluator.run(cell, cell.key in videos)
                            record(rec.to_dict())
                    else:
                        for batch in (b for group in groups for b in group):
                            evaluator.run_batch(batch, [c.key in videos for c in batch],
                                                on_done=lambda rec, _: record(rec.to_dict()))
                finally:
                    evaluator.close()
        elif config.batch_size > 1:
            # a group is one job: its lanes keep their envs from batch to batch; its records arrive when it ends
            context = mp.get_context("spawn")
            with context.Pool(min(config.workers, len(groups)), initializer=init_worker,
                              initargs=(settings,)) as pool:
                for done in pool.imap_unordered(run_group_in_worker, [(g, videos) for g in groups]):
                    for record_dict, _ in done:
                        record(record_dict)
        else:
            # chunks of one task's trials keep a worker on one env; the result does not depend on the split
            context = mp.get_context("spawn")
            with context.Pool(min(config.workers, len(todo)), initializer=init_worker, initargs=(settings,)) as pool:
                jobs = [(c, c.key in videos) for c in todo]
                for record_dict, _ in pool.imap_unordered(run_in_worker, jobs, chunksize=max(1, config.trials)):
                    record(record_dict)
    finally:
        bar.close()


def _summary_settings(config: LiberoEvalConfig, ckpt: Path, records: list[EpisodeRecord], num_planned: int,
                      num_run: int, start: float, fit: dict[str, Any]) -> dict[str, Any]:
    weights = sorted({r.extras.get("weights", config.weights) for r in records}) or [config.weights]
    return {**config.to_dict(), "ckpt": str(ckpt), "weights": ", ".join(weights), **fit,
            "empty_buckets": empty_buckets(config, plan_cells(config)),
            "num_planned_episodes": num_planned, "num_run_now": num_run,
            "seconds_this_call": round(time.perf_counter() - start, 2)}


def check_checkpoint(config: LiberoEvalConfig, ckpt: Path, cells: Sequence[LiberoCell]) -> dict[str, Any]:
    """:func:`~scvc_lightning.evaluation.bucketed.checked_checkpoint` against the base tasks the cells run."""
    from scvc_lightning.checkpoints import LIBERO, EvalTasks
    from scvc_lightning.sim.liberoplus.tasks import instruction

    tasks = {c.base_task: instruction(c.base_task) for c in cells}
    return checked_checkpoint(ckpt, EvalTasks(LIBERO, tasks, config.image_size), config.allow_mismatch)


def evaluate(config: LiberoEvalConfig, ckpt: str | Path, out: str | Path, *, shard_index: int | None = None,
             num_shards: int | None = None, show_progress: bool = True) -> dict[str, Any]:
    """Run (or resume) the evaluation, or one job-array part of it; returns the summary dict."""
    ckpt, out = Path(ckpt), Path(out)
    if not ckpt.is_file():
        raise EvalConfigError(f"--ckpt {str(ckpt)!r} does not exist; pass the .ckpt written by `scvc fit`")
    cells = plan_cells(config)
    fit = check_checkpoint(config, ckpt, cells)
    current = fingerprint(config, ckpt)
    if num_shards is not None:
        cells = shard_cells(cells, shard_index or 0, num_shards)
        out = part_dir(out, shard_index or 0, num_shards)
        current = {**current, "part": [shard_index or 0, num_shards]}
    _check_fingerprint(out, current)
    results = out / RESULTS_FILENAME
    start = time.perf_counter()
    with _exclusive(out):
        done = done_cells(results)
        stray = sorted(done - {c.key for c in cells})
        if stray:
            raise EvalConfigError(f"{results} holds cells this config does not plan, e.g. {stray[:3]}; it was written "
                                  "by another evaluation: use another --out")
        todo = [c for c in cells if c.key not in done]
        settings = LiberoWorkerSettings(
            ckpt=str(ckpt), weights=config.weights, max_steps=dict(config.max_steps),
            num_wait_steps=config.num_wait_steps, num_execute_steps=config.num_execute_steps,
            num_sample_steps=config.num_sample_steps, chunk_size=config.chunk_size, mask=config.mask_spec,
            msaa=config.msaa, reflections=config.reflections, official_tasks=config.official_tasks,
            video_dir=str(out / VIDEO_DIRNAME), num_threads=config.threads_per_worker, env_step=config.env_step,
            trials=config.trials)
        if todo:
            _run(config, settings, todo, _video_keys(cells, config.videos), results, show_progress)
        records = read_records(results)
    data, text = write_summary(out, _summary_settings(config, ckpt, records, len(cells), len(todo), start, fit))
    print(text)
    return data


def merge(config: LiberoEvalConfig, ckpt: str | Path, out: str | Path, num_shards: int) -> dict[str, Any]:
    """Check every job-array part and write their union to ``out/episodes.jsonl`` (idempotent)."""
    ckpt, out = Path(ckpt), Path(out)
    cells = plan_cells(config)
    start = time.perf_counter()
    merged = merge_part_records(out, cells, fingerprint(config, ckpt), num_shards)
    fit = check_checkpoint(config, ckpt, cells)
    data, text = write_summary(out, _summary_settings(config, ckpt, merged, len(cells), 0, start, fit))
    print(text)
    return data


def is_liberoplus_config(path: str | Path) -> bool:
    """Whether an eval YAML names ``benchmark: liberoplus``."""
    path = Path(path)
    if not path.is_file():
        return False
    data = yaml.safe_load(path.read_text()) or {}
    return isinstance(data, dict) and data.get("benchmark") == BENCHMARK
