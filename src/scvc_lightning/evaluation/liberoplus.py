"""The LIBERO-Plus benchmark of the evaluation driver: the real camera track (a config with ``benchmark: liberoplus``).

    scvc eval --config configs/eval_liberoplus.yaml --ckpt last.ckpt --out evals/method [--workers 2]
    scvc eval ... --shard-index $SLURM_ARRAY_TASK_ID --num-shards 64     # one job-array part
    scvc eval ... --merge                                                # after the array: one run directory

Cells. The official tasks of each requested bucket (the carve spec decides, as for the robosuite benchmark;
``nominal`` is the base tasks under the benchmark's nominal camera) in the requested suites, or an explicit
``tasks`` list of official names. Trial ``k`` of a task starts from the benchmark's initial state ``k`` of its
base task (50 per task; LIBERO-Plus asks for 1 trial, the paper's bucketed comparisons 10), after LIBERO's
``num_wait_steps`` no-op steps, and the policy's sampler noise is seeded by ``episode_seed(seed, base task, k)``;
neither depends on the camera or the checkpoint, so two arms are paired. The episode then runs as
:func:`scvc_lightning.evaluation.rollout.run_episode` describes, under the suite's step limit, and succeeds when
the benchmark's own goal predicates hold. Records are the robosuite benchmark's: ``task_id`` is
``<base task>_view_<H>_<V>_<S>_<ER>_<EV>``, ``env_task`` the base task, so ``scvc compare`` works unchanged.

Envs and lanes. An evaluator holds one benchmark env per lane, built when the lane's task changes (the previous one
closed). ``batch_size: B`` runs B tasks in lock-step (:func:`lane_batches`: a lane per task, its env built once for
all the task's trials), with one batched sampler call per replanning step; a group of lanes is one worker job.
Everything else (workers, resume, job-array parts and merge) is the driver's
(:mod:`scvc_lightning.evaluation.driver`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Sequence

from scvc_lightning.cameras import NOMINAL_BUCKET, CameraParams
from scvc_lightning.checkpoints import LIBERO, EvalTasks
from scvc_lightning.evaluation.config import (EvalConfig, EvalPlanError, WorkerSettings, carve_spec,
                                              requested_buckets)
from scvc_lightning.evaluation.masking import ObservationMask
from scvc_lightning.evaluation.records import EpisodeRecord, make_task_id
from scvc_lightning.evaluation.rollout import (EpisodeResult, EpisodeSpec, check_policy, episode_seed,
                                               finish_episode, load_policy, run_episode, run_to_records,
                                               select_tuples)

BENCHMARK_NAME = "liberoplus"


@dataclass
class LiberoEvalConfig(EvalConfig):
    """``configs/eval_liberoplus.yaml``: :class:`~scvc_lightning.evaluation.config.EvalConfig` (every shared key
    means the same) with this benchmark's own keys, and the defaults of the benchmark's own protocol.

    suites: camera-track suites to draw tasks from (libero_spatial, libero_object, libero_goal, libero_10).
    base_tasks: only the official camera tasks of these base tasks (and, for ``nominal``, the base tasks
        themselves), bucketed by the carve spec; a bucket without a tuple among them is named (``empty_buckets``
        in the summary) and evaluates nothing. The policy of issue 20 is trained on six base tasks.
    tuples_per: where ``tuples_per_bucket`` counts: ``suite`` (default: per bucket of each suite) or ``base_task``
        (per bucket of each base task, so that every base task with tuples in a bucket keeps some: the
        within-task contrasts of ``scvc experiment`` need them).
    num_wait_steps: no-op steps after each initial state while objects settle (LIBERO: 10).

    Shared keys with this benchmark's meaning or default: ``tasks`` explicit official names (camera tasks or base
    tasks) instead of buckets x suites, their buckets still from the carve spec (default null); ``buckets`` may be
    ``all`` (nominal plus every bucket: the 1,599 camera tasks and the 40 base tasks); ``tuples_per_bucket``
    distinct official cameras per bucket (every task with one of them runs; default null = all); ``trials``
    initial states per task, trial k = the benchmark's state k (default 1, as LIBERO-Plus asks; at most 50);
    ``max_steps`` per suite (the LIBERO evaluation scripts' limits); ``init_states`` only ``shared`` (the
    benchmark's fixed initial states); ``batch_size`` tasks per worker in lock-step, each in an env of its own:
    every lane holds its scene and render context, on CPU about 0.7 to 1.1 GB and 2 to 3.5 CPU s per env at 128 px
    (``python -m scvc_lightning.benchmarks.eval_profile``), so batches of 8 take about 8 GB per worker. Default 1;
    larger batches pay where the sampler's share of an episode is large (a GPU, long episodes).
    """

    BENCHMARK: ClassVar[str] = BENCHMARK_NAME
    STEP_LIMIT_KEY: ClassVar[str] = "suites"

    benchmark: str = BENCHMARK_NAME
    tasks: list[str] | None = None
    tuples_per_bucket: int | None = None
    trials: int = 1
    max_steps: dict[str, int] = field(default_factory=lambda: {"libero_spatial": 220, "libero_object": 280,
                                                               "libero_goal": 300, "libero_10": 520})
    batch_size: int = 1
    suites: list[str] = field(default_factory=lambda: ["libero_spatial", "libero_object", "libero_goal", "libero_10"])
    base_tasks: list[str] | None = None
    tuples_per: str = "suite"
    num_wait_steps: int = 10

    def check(self, need: Callable[[bool, str, str], None]) -> None:
        from scvc_lightning.sim.liberoplus.tasks import SUITES

        need(isinstance(self.suites, list) and bool(self.suites) and all(s in SUITES for s in self.suites),
             "suites", f"list some of {list(SUITES)}")
        super().check(need)
        need(self.base_tasks is None or (isinstance(self.base_tasks, list) and bool(self.base_tasks)), "base_tasks",
             "list base task names (e.g. pick_up_the_ketchup_and_place_it_in_the_basket) or use null")
        need(self.tasks is None or self.base_tasks is None, "base_tasks", "give tasks or base_tasks, not both")
        need(self.tuples_per in ("suite", "base_task"), "tuples_per", "use suite or base_task")
        need(self.trials <= 50, "trials", "use 1..50 (the benchmark ships 50 initial states per task)")
        need(self.init_states == "shared", "init_states",
             "use shared: trial k starts from the benchmark's initial state k under every camera")
        need(self.num_wait_steps >= 0, "num_wait_steps", "use >= 0")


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
    from scvc_lightning.protocol import assign_buckets, bucket_of, parse_task_name
    from scvc_lightning.sim.liberoplus.tasks import catalogue, resolve_task

    carve = carve_spec(config)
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
    names = requested_buckets(config)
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
    if config.tasks is not None:
        return []
    names = requested_buckets(config)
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


class LiberoEvaluator:
    """One policy; one benchmark env per lane (built when the lane's task changes, the previous one closed)."""

    def __init__(self, settings: WorkerSettings, policy: Any = None) -> None:
        self.settings, self.config = settings, settings.config
        self.policy = policy if policy is not None else load_policy(settings)
        check_policy(self.policy, self.config.mask_spec)
        self.mask = ObservationMask(self.config.mask_spec)
        self._envs: dict[int, Any] = {}  # lane -> the env of the task it last ran (one-at-a-time: lane 0)

    def env_for(self, name: str, lane: int = 0) -> Any:
        """The env of task ``name`` for ``lane``: kept while the lane's task stays, rebuilt when it changes."""
        from scvc_lightning.sim.liberoplus.env import make_liberoplus_env

        env = self._envs.get(lane)
        if env is None or env.benchmark_task.name != name:
            if env is not None:
                env.close()
            env = self._envs[lane] = make_liberoplus_env(
                name, image_size=self.policy.image_size[0], msaa=self.config.msaa,
                reflections=self.config.reflections, classification=self.config.official_tasks)
            env.planned_trials = self.config.trials
        return env

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()

    def _start(self, env: Any, cell: LiberoCell) -> Callable[[], bool]:
        """How an episode of ``cell`` starts: the benchmark's initial state ``trial`` and LIBERO's wait."""
        return functools.partial(env.set_init_state, cell.trial, self.config.num_wait_steps,
                                 lean_step=self.config.env_step == "lean")

    def run(self, cell: LiberoCell, record_video: bool = False) -> tuple[EpisodeRecord, list[str]]:
        env = self.env_for(cell.name)
        result = run_episode(env, self.policy, camera=cell.camera, seed=cell.seed,
                             max_steps=self.config.max_steps[cell.suite], mask=self.mask, record_video=record_video,
                             env_step=self.config.env_step, start=self._start(env, cell))
        return self._finish(cell, result, record_video)

    def run_batch(self, cells: Sequence[LiberoCell], record_video: Sequence[bool],
                  on_done: Callable[[EpisodeRecord, list[str]], None] | None = None
                  ) -> list[tuple[EpisodeRecord, list[str]]]:
        """Run ``cells`` (distinct tasks, :func:`lane_batches`) in lock-step with ``rollout.run_episodes``: cell ``i``
        in lane ``i``'s env, started as :meth:`run` starts it. ``on_done(record, videos)`` is called as each
        episode finishes; returns them in order."""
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
            specs.append(EpisodeSpec(env=env, camera=cell.camera, seed=cell.seed,
                                     max_steps=self.config.max_steps[cell.suite],
                                     mask=ObservationMask(self.config.mask_spec), record_video=video,
                                     env_step=self.config.env_step, start=self._start(env, cell)))
        return run_to_records(self.policy, specs, lambda i, result: self._finish(cells[i], result, record_video[i]),
                              on_done)

    def _finish(self, cell: LiberoCell, result: EpisodeResult, record_video: bool) -> tuple[EpisodeRecord, list[str]]:
        extras = {**self.config.mask_spec.extras(), "weights": self.policy.weights, "benchmark": BENCHMARK_NAME,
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


class LiberoPlusBenchmark:
    """The official LIBERO-Plus camera tasks (module docstring); needs the ``liberoplus`` extra to run episodes."""

    name = BENCHMARK_NAME
    config_class = LiberoEvalConfig

    def plan_cells(self, config: LiberoEvalConfig) -> list[LiberoCell]:
        return plan_cells(config)

    def eval_tasks(self, config: LiberoEvalConfig, cells: Sequence[LiberoCell]) -> EvalTasks:
        from scvc_lightning.sim.liberoplus.tasks import instruction

        return EvalTasks(LIBERO, {c.base_task: instruction(c.base_task) for c in cells}, config.image_size)

    def evaluator(self, settings: WorkerSettings, policy: Any = None) -> LiberoEvaluator:
        return LiberoEvaluator(settings, policy)

    def groups(self, cells: Sequence[LiberoCell], batch_size: int) -> list[list[list[LiberoCell]]]:
        return lane_batches(cells, batch_size)

    def summary_notes(self, config: LiberoEvalConfig, cells: Sequence[LiberoCell]) -> dict[str, Any]:
        return {"empty_buckets": empty_buckets(config, cells)}


BENCHMARK = LiberoPlusBenchmark()
