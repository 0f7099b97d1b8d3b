"""The :class:`Benchmark` protocol: what one benchmark contributes to the one evaluation driver.

A benchmark plans the cells of its config, says which tasks a checkpoint must have been trained on, builds the
evaluator a worker runs its cells with, and groups cells into the jobs a worker runs (each job a list of lock-step
batches). The driver (:mod:`scvc_lightning.evaluation.driver`) does everything else the same way for every
benchmark: the resume fingerprint, the records file, worker processes, job-array parts and their merge, the
summary. Robosuite (:mod:`~scvc_lightning.evaluation.robosuite`) and LIBERO-Plus
(:mod:`~scvc_lightning.evaluation.liberoplus`) are its implementations; adding a benchmark is one module with a
``BENCHMARK`` object and a line in ``driver.BENCHMARKS``.
"""

from __future__ import annotations

from typing import Any, Callable, Protocol, Sequence

from scvc_lightning.cameras import CameraParams
from scvc_lightning.checkpoints import EvalTasks
from scvc_lightning.evaluation.config import EvalConfig, WorkerSettings
from scvc_lightning.evaluation.records import EpisodeRecord

RecordAndVideos = tuple[EpisodeRecord, list[str]]


class Cell(Protocol):
    """One episode to run: a (task, camera) cell and a trial. ``key`` is ``(task_id, trial)``, unique in a run."""

    camera: CameraParams
    bucket: str
    trial: int
    seed: int

    @property
    def task_id(self) -> str: ...

    @property
    def key(self) -> tuple[str, int]: ...


class Evaluator(Protocol):
    """Runs cells with one policy in one process (its envs are its own business)."""

    def run(self, cell: Any, record_video: bool = False) -> RecordAndVideos:
        """One episode alone (:func:`scvc_lightning.evaluation.rollout.run_episode`)."""

    def run_batch(self, cells: Sequence[Any], record_video: Sequence[bool],
                  on_done: Callable[[EpisodeRecord, list[str]], None] | None = None) -> list[RecordAndVideos]:
        """One lock-step batch (:func:`scvc_lightning.evaluation.rollout.run_episodes`); ``on_done`` per episode."""

    def close(self) -> None:
        """Release what the evaluator holds (envs)."""


class Benchmark(Protocol):
    """One benchmark behind the driver (module docstring)."""

    name: str
    config_class: type[EvalConfig]

    def plan_cells(self, config: EvalConfig) -> list[Any]:
        """Every cell of ``config`` in a fixed plan order; refuses an empty or ambiguous plan by name."""

    def eval_tasks(self, config: EvalConfig, cells: Sequence[Any]) -> EvalTasks:
        """What a checkpoint must have been trained on to be evaluated on ``cells``."""

    def evaluator(self, settings: WorkerSettings, policy: Any = None) -> Evaluator:
        """The evaluator of one process; ``policy`` None loads it from ``settings.ckpt``."""

    def groups(self, cells: Sequence[Any], batch_size: int) -> list[list[list[Any]]]:
        """The cells as worker jobs, in plan order: each job a list of lock-step batches (with ``batch_size`` 1,
        batches of one cell, which run one at a time)."""

    def summary_notes(self, config: EvalConfig, cells: Sequence[Any]) -> dict[str, Any]:
        """Benchmark-specific entries of the summary's settings (e.g. buckets without a tuple)."""
