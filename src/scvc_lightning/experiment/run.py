"""Run an experiment: submit every job of its plan that is not done through :mod:`scvc_lightning.executor`."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable

from scvc_lightning.experiment.bodies import run_job_entry
from scvc_lightning.experiment.config import ExperimentConfig
from scvc_lightning.experiment.plan import plan

logger = logging.getLogger(__name__)


def run_experiment(config: ExperimentConfig, out: str | Path, log: Callable[[str], None] = logger.info) -> Path:
    """Submit every job that is not done, one line of progress at a time to ``log``; returns ``report.md``.

    Raises :class:`scvc_lightning.executor.ExecutionError` naming every job that failed (the jobs that finished
    are kept: the same call resumes)."""
    from scvc_lightning.executor import execute, raise_if_failed

    e = config.executor
    result = execute(plan(config), out, run_job_entry, kind=e.kind, max_parallel=e.max_parallel,
                     timeout_min=e.timeout_min, slurm=dict(e.slurm), log=log)
    raise_if_failed(result)
    return Path(out) / "report.md"
