"""Submit a plan of jobs through submitit: its local executor on one machine, Slurm on a cluster.

:func:`execute` knows nothing about SCVC. It takes the jobs (:mod:`scvc_lightning.jobs`) and one top-level function
``run(job_dict, out)`` that runs a job in whatever process submitit gives it, then repeats: submit every job whose
inputs are done (at most ``max_parallel`` at a time; jobs that share an ``array`` key go together as one
``map_array`` call, a Slurm job array), wait for one to end, record it. A job that fails stops the jobs that need
it, not the others; the run ends with every failure named with its log files. Jobs already done are skipped
(:func:`scvc_lightning.jobs.status`), so running the same plan again resumes it.

submitit writes each job's pickled call, result, stdout and stderr under ``OUT/_submitit/`` (``%j`` is the job
id). ``slurm`` parameters (partition, time, cpus per task, ...) go to ``submitit.AutoExecutor.update_parameters``
with their ``slurm_`` names.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from scvc_lightning.errors import SCVCError
from scvc_lightning.jobs import Job, check_plan, status

EXECUTORS = ("local", "slurm")
logger = logging.getLogger(__name__)


class ExecutorConfigError(SCVCError, ValueError):
    """An executor asked for that does not exist, or a bound that cannot hold."""


class ExecutionError(SCVCError, RuntimeError):
    """Some jobs failed; the message names each with its log file."""


@dataclass
class ExecutionReport:
    done: list[str] = field(default_factory=list)  # ran now
    skipped: list[str] = field(default_factory=list)  # done earlier
    failed: dict[str, str] = field(default_factory=dict)  # name -> what failed and where its log is
    blocked: list[str] = field(default_factory=list)  # not run: an input failed


def make_executor(kind: str, folder: Path, *, timeout_min: float = 24 * 60, slurm: Mapping[str, Any] | None = None):
    """The submitit executor of ``kind`` writing under ``folder``."""
    import submitit

    if kind == "local":
        executor = submitit.LocalExecutor(folder=str(folder / "%j"))
        executor.update_parameters(timeout_min=timeout_min)
        return executor
    if kind == "slurm":
        executor = submitit.AutoExecutor(folder=str(folder / "%j"), cluster="slurm")
        executor.update_parameters(timeout_min=timeout_min, **dict(slurm or {}))
        return executor
    raise ExecutorConfigError(f"executor must be one of {EXECUTORS}, got {kind!r}")


def _cause(error: BaseException) -> str:
    """The job's own exception line out of submitit's failure report (the last ``Name: message`` line of its trace)."""
    import re

    lines = [line for line in str(error).splitlines() if re.match(r"^[A-Za-z_][\w.]*(Error|Exception|Interrupt)\b",
                                                                  line)]
    return (lines[-1] if lines else f"{type(error).__name__}: {str(error).strip()[:200]}")[:400]


def _log_of(handle: Any) -> str:
    paths = getattr(handle, "paths", None)
    return "" if paths is None else f" (logs: {paths.stdout}, {paths.stderr})"


def execute(jobs: Sequence[Job], out: str | Path, run: Callable[[dict[str, Any], str], Any], *,
            kind: str = "local", max_parallel: int = 2, poll_seconds: float = 2.0, timeout_min: float = 24 * 60,
            slurm: Mapping[str, Any] | None = None, log: Callable[[str], None] = logger.info) -> ExecutionReport:
    """Run every job of ``jobs`` that is not done, in dependency order (module docstring); one line of progress
    per event goes to ``log`` (the command passes ``print``)."""
    check_plan(jobs)
    if max_parallel < 1:
        raise ExecutorConfigError(f"max_parallel must be >= 1, got {max_parallel}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    executor = make_executor(kind, out / "_submitit", timeout_min=timeout_min, slurm=slurm)
    report = ExecutionReport()
    finished: set[str] = set()
    for job in jobs:
        if status(out, job) == "done":
            finished.add(job.name)
            report.skipped.append(job.name)
    pending = [j for j in jobs if j.name not in finished]
    running: dict[str, Any] = {}
    total, start = len(pending), time.perf_counter()
    log(f"{len(report.skipped)} of {len(jobs)} jobs done earlier; {total} to run ({kind} executor, up to "
        f"{max_parallel} at a time)")
    while pending or running:
        failed_inputs = {n for n in report.failed} | set(report.blocked)
        for job in [j for j in pending if any(n in failed_inputs for n in j.needs)]:
            pending.remove(job)
            report.blocked.append(job.name)
            log(f"    blocked  {job.name}: an input failed")
        ready = [j for j in pending if all(n in finished for n in j.needs)]
        slots = max_parallel - len(running)
        while ready and slots > 0:
            head = ready[0]
            group = [j for j in ready if head.array is not None and j.array == head.array][:slots] or [head]
            handles = (executor.map_array(run, [j.to_dict() for j in group], [str(out)] * len(group))
                       if len(group) > 1 else [executor.submit(run, head.to_dict(), str(out))])
            for job, handle in zip(group, handles):
                running[job.name] = handle
                pending.remove(job)
                ready.remove(job)
                log(f"    start    {job.name}{f' ({job.cost})' if job.cost else ''}")
            slots -= len(group)
        if not running:
            if pending:  # nothing can start and nothing runs: the inputs of the rest never finish
                report.blocked += [j.name for j in pending]
                pending.clear()
            break
        time.sleep(poll_seconds)
        for name, handle in list(running.items()):
            if not handle.done():
                continue
            del running[name]
            error = handle.exception()
            if error is None:
                finished.add(name)
                report.done.append(name)
                log(f"    done     {name}  [{len(report.done)}/{total}, {time.perf_counter() - start:.0f} s]")
            else:
                report.failed[name] = f"{_cause(error)}{_log_of(handle)}"
                log(f"    FAILED   {name}: {report.failed[name]}")
    return report


def raise_if_failed(report: ExecutionReport) -> None:
    if report.failed or report.blocked:
        lines = [f"  {name}: {why}" for name, why in report.failed.items()]
        if report.blocked:
            lines.append(f"  not run because an input failed: {', '.join(report.blocked[:8])}"
                         + (f" and {len(report.blocked) - 8} more" if len(report.blocked) > 8 else ""))
        raise ExecutionError("some jobs did not finish; fix the cause and run the same command again (finished "
                             "jobs are kept):\n" + "\n".join(lines))
