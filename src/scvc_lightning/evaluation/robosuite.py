"""The robosuite benchmark of the evaluation driver: the carve buckets' official camera tuples on robosuite tasks.

Cells. An evaluation *cell* is (simulator task, camera, trial); paper Sec. V-C. The cameras come from the official
LIBERO-Plus parameter tuples of each requested bucket (``protocol.buckets.official_camera_tuples``), plus the
nominal camera as bucket ``"nominal"`` (in-distribution competence); trial ``k`` of task ``t`` starts from the
seeded initial state of :func:`~scvc_lightning.evaluation.rollout.episode_seed`. Each episode follows the contract
of :mod:`scvc_lightning.evaluation.rollout`.

Envs. A worker builds one env per task (construction costs seconds) and keeps it for the whole run; lock-step lanes
get envs without a render context of their own, drawn by the task's rendering env.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from scvc_lightning.cameras import NOMINAL, NOMINAL_BUCKET, CameraParams
from scvc_lightning.checkpoints import ROBOSUITE, EvalTasks
from scvc_lightning.evaluation.config import INIT_STATES, EvalConfig, EvalPlanError, WorkerSettings, requested_buckets
from scvc_lightning.evaluation.masking import ObservationMask
from scvc_lightning.evaluation.policy import SCVCPolicy
from scvc_lightning.evaluation.records import EpisodeRecord, make_task_id
from scvc_lightning.evaluation.rollout import (EpisodeResult, EpisodeSpec, check_policy, episode_seed,
                                               finish_episode, load_policy, run_episode, run_to_records,
                                               select_tuples)


@dataclass(frozen=True)
class EvalCell:
    """One episode to run: a (task, camera) cell and a trial."""

    env_task: str
    camera: CameraParams
    bucket: str
    trial: int
    seed: int

    @property
    def task_id(self) -> str:
        return make_task_id(self.env_task, self.camera)

    @property
    def key(self) -> tuple[str, int]:
        return (self.task_id, self.trial)


def bucket_cameras(buckets: Sequence[str], tuples_per_bucket: int | None, official_tasks: str | Path | None,
                   carve: str | Path | None = None) -> dict[str, list[CameraParams]]:
    """The cameras of every requested bucket: official tuples (selected) or the nominal camera."""
    if not buckets:
        raise EvalPlanError("buckets is empty; list at least one, e.g. [nominal, c2_azimuth/extrap]")
    if len(set(buckets)) != len(buckets):
        raise EvalPlanError(f"buckets lists a bucket twice: {list(buckets)}")
    out: dict[str, list[CameraParams]] = {}
    official = [b for b in buckets if b != NOMINAL_BUCKET]
    if official:
        from scvc_lightning.protocol import CarveSpec, load_official_tasks, official_camera_tuples
        from scvc_lightning.protocol.tasks import packaged_classification

        # null: the packaged copy of the benchmark's task_classification.json (protocol/data/README.md)
        path = Path(official_tasks) if official_tasks is not None else packaged_classification()
        if not path.is_file():
            raise EvalPlanError(f"official_tasks {str(path)!r} does not exist; point it at LIBERO-Plus's "
                                "libero/libero/benchmark/task_classification.json (or a text file of task names)")
        spec = CarveSpec.from_yaml(carve) if carve is not None else CarveSpec.default()
        parsed = load_official_tasks(path)
        if parsed.unparsed:
            names = ", ".join(u.name for u in parsed.unparsed[:5])
            raise EvalPlanError(f"{path}: {len(parsed.unparsed)} camera task name(s) do not parse (e.g. {names}); "
                                "fix the file or remove those entries")
        tuples = official_camera_tuples(parsed.tasks, spec, allow_unknown=True)
        unknown = [b for b in official if b not in tuples]
        if unknown:
            raise EvalPlanError(f"unknown bucket(s) {unknown}; the carve spec defines {sorted(tuples)} "
                                f"(plus {NOMINAL_BUCKET!r})")
        for b in official:
            if not tuples[b]:
                raise EvalPlanError(f"bucket {b!r} has no official tasks in {path}; drop it from buckets")
    for b in buckets:
        out[b] = [NOMINAL] if b == NOMINAL_BUCKET else select_tuples(tuples[b], tuples_per_bucket)
    return out


def plan_cells(tasks: Sequence[str], cameras: dict[str, list[CameraParams]], num_trials: int,
               base_seed: int, init_states: str = "shared") -> list[EvalCell]:
    """Every cell, in a fixed order: task, then bucket (as listed), camera (sorted), trial.

    ``init_states``: ``"shared"`` (every camera of a task starts trial k from the same state) or ``"per_cell"``
    (each (task, camera) cell its own initial states; :mod:`scvc_lightning.evaluation.rollout`)."""
    from scvc_lightning.sim.env import TASKS

    if num_trials < 1:
        raise EvalPlanError(f"trials must be >= 1, got {num_trials}")
    if init_states not in INIT_STATES:
        raise EvalPlanError(f"init_states must be one of {INIT_STATES}, got {init_states!r}")
    unknown = [t for t in tasks if t not in TASKS]
    if unknown or not tasks:
        raise EvalPlanError(f"tasks must be a non-empty list of {sorted(TASKS)}, got {list(tasks)}")
    per_cell = init_states == "per_cell"
    cells = [EvalCell(task, camera, bucket, trial, episode_seed(base_seed, task, trial, camera if per_cell else None))
             for task in tasks for bucket, cams in cameras.items() for camera in cams
             for trial in range(num_trials)]
    seen: dict[tuple[str, int], str] = {}
    for cell in cells:  # one camera in two requested buckets would run, and be recorded, twice
        if cell.key in seen and seen[cell.key] != cell.bucket:
            raise EvalPlanError(f"camera {cell.task_id} falls in buckets {seen[cell.key]!r} and {cell.bucket!r}")
        seen[cell.key] = cell.bucket
    return cells


def batch_cells(cells: Sequence[EvalCell], batch_size: int) -> list[list[EvalCell]]:
    """Consecutive cells in groups of at most ``batch_size`` that share a task (their envs are one task's lanes)."""
    if batch_size < 1:
        raise EvalPlanError(f"batch_size must be >= 1, got {batch_size}")
    batches: list[list[EvalCell]] = []
    for cell in cells:
        if batches and len(batches[-1]) < batch_size and batches[-1][-1].env_task == cell.env_task:
            batches[-1].append(cell)
        else:
            batches.append([cell])
    return batches


_ENVS: dict[tuple, Any] = {}  # envs per (task, render settings, lane) and process: construction costs seconds


def env_for(task: str, image_size: int, msaa: bool = False, reflections: bool = False, lane: int | None = None) -> Any:
    """A cached env of ``task`` in this process: the rendering env (``lane=None``), or the env of lane ``lane`` of
    lock-step batches, built without a render context (the rendering env draws it:
    :func:`~scvc_lightning.evaluation.rollout.observe`)."""
    from scvc_lightning.sim.env import make_env

    key = (task, image_size, msaa, reflections, lane)
    if key not in _ENVS:
        _ENVS[key] = make_env(task, image_size=image_size, render=lane is None, msaa=msaa, reflections=reflections)
    return _ENVS[key]


class RobosuiteEvaluator:
    """Runs cells with one policy; builds (and caches, per process) one env per task at the policy's image size."""

    def __init__(self, settings: WorkerSettings, policy: SCVCPolicy | None = None) -> None:
        self.settings, self.config = settings, settings.config
        self.policy = policy if policy is not None else load_policy(settings)
        check_policy(self.policy, self.config.mask_spec)
        self.mask = ObservationMask(self.config.mask_spec)

    def _max_steps(self, cell: EvalCell) -> int:
        if cell.env_task not in self.config.max_steps:
            raise EvalPlanError(f"no step limit for task {cell.env_task!r}: add it to max_steps")
        return self.config.max_steps[cell.env_task]

    def _env(self, task: str, lane: int | None = None) -> Any:
        return env_for(task, self.policy.image_size[0], self.config.msaa, self.config.reflections, lane)

    def run(self, cell: EvalCell, record_video: bool = False) -> tuple[EpisodeRecord, list[str]]:
        """Run one cell; returns its record and the paths of any video written."""
        result = run_episode(self._env(cell.env_task), self.policy, camera=cell.camera, seed=cell.seed,
                             max_steps=self._max_steps(cell), mask=self.mask, record_video=record_video,
                             env_step=self.config.env_step)
        return self._finish(cell, result, record_video)

    def run_batch(self, cells: Sequence[EvalCell], record_video: Sequence[bool],
                  on_done: Callable[[EpisodeRecord, list[str]], None] | None = None
                  ) -> list[tuple[EpisodeRecord, list[str]]]:
        """Run ``cells`` in lock-step (:func:`~scvc_lightning.evaluation.rollout.run_episodes`), one env per cell:
        lane ``i`` of a task keeps its env across batches, and the task's rendering env draws them all.
        ``on_done(record, videos)`` is called as each episode finishes; returns them in order."""
        if len(record_video) != len(cells):
            raise ValueError(f"run_batch: {len(cells)} cells but {len(record_video)} record_video flags")
        lanes: dict[str, int] = {}
        specs = []
        for cell, video in zip(cells, record_video):
            lane = lanes[cell.env_task] = lanes.get(cell.env_task, -1) + 1
            specs.append(EpisodeSpec(env=self._env(cell.env_task, lane), camera=cell.camera, seed=cell.seed,
                                     max_steps=self._max_steps(cell), mask=ObservationMask(self.config.mask_spec),
                                     record_video=video, renderer=self._env(cell.env_task),
                                     env_step=self.config.env_step))
        return run_to_records(self.policy, specs, lambda i, result: self._finish(cells[i], result, record_video[i]),
                              on_done)

    def close(self) -> None:
        """Nothing to release: the envs stay cached for the process's next evaluation."""

    def _finish(self, cell: EvalCell, result: EpisodeResult, record_video: bool) -> tuple[EpisodeRecord, list[str]]:
        """The episode's record, and its video written when asked."""
        return finish_episode(cell, cell.env_task, result, self.settings.video_dir if record_video else None,
                              {**self.config.mask_spec.extras(), "weights": self.policy.weights})


class RobosuiteBenchmark:
    """robosuite tasks under the carve buckets' official camera tuples (module docstring)."""

    name = "robosuite"
    config_class = EvalConfig

    def plan_cells(self, config: EvalConfig) -> list[EvalCell]:
        cameras = bucket_cameras(requested_buckets(config), config.tuples_per_bucket, config.official_tasks,
                                 config.carve)
        return plan_cells(config.tasks or [], cameras, config.trials, config.seed, config.init_states)

    def eval_tasks(self, config: EvalConfig, cells: Sequence[EvalCell]) -> EvalTasks:
        from scvc_lightning.sim.env import TASKS

        return EvalTasks(ROBOSUITE, {t: TASKS.get(t, t) for t in config.tasks or []}, config.image_size)

    def evaluator(self, settings: WorkerSettings, policy: SCVCPolicy | None = None) -> RobosuiteEvaluator:
        return RobosuiteEvaluator(settings, policy)

    def groups(self, cells: Sequence[EvalCell], batch_size: int) -> list[list[list[EvalCell]]]:
        """One job per lock-step batch (:func:`batch_cells`); one job per cell when ``batch_size`` is 1."""
        return [[batch] for batch in batch_cells(cells, batch_size)]

    def summary_notes(self, config: EvalConfig, cells: Sequence[EvalCell]) -> dict[str, Any]:
        return {}


BENCHMARK = RobosuiteBenchmark()
