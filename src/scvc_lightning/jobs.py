"""An experiment as a plan of jobs: what each job is, what it needs, and whether it is done.

A :class:`Job` is data: a name (its directory under the experiment's output), a kind (what runs it), its settings
(everything that decides its result) and the names of the jobs whose outputs it reads. This module knows nothing
about SCVC and nothing about submitit; :mod:`scvc_lightning.experiment` makes the plan, and
:mod:`scvc_lightning.executor` submits it.

A job's directory holds ``settings.json`` from its start and ``done.json`` at its end: the settings, the sha256 of
each input's ``done.json`` (so a job done on inputs that changed since is not taken as done), its outputs, the
wall time and the git commit. :func:`status` reads them back:

* ``done``: ``done.json`` with these settings and these inputs: the job is skipped;
* ``started``: ``settings.json`` only (cut off): run again, and it resumes (a fit from its ``last.ckpt``, an
  evaluation from its ``episodes.jsonl``);
* ``pending``: nothing yet;
* other settings, or inputs that changed: :class:`JobSettingsError`, naming the job, the first difference and
  the fix (never a silent rerun that would mix two experiments in one directory).
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

from scvc_lightning.errors import SCVCError
from scvc_lightning.runs import canonical, first_difference, git_commit, write_json_atomic

SETTINGS_FILENAME = "settings.json"
DONE_FILENAME = "done.json"


class JobSettingsError(SCVCError, ValueError):
    """A job directory written with other settings or inputs; the message names the job, the change and the fix."""


class PlanError(SCVCError, ValueError):
    """A plan that cannot run (a duplicate name, a missing or circular dependency)."""


@dataclass(frozen=True)
class Job:
    """One unit of work. ``array``: jobs sharing it are submitted together (a Slurm job array)."""

    name: str
    kind: str
    settings: Mapping[str, Any]
    needs: tuple[str, ...] = ()
    array: str | None = None
    cost: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "settings": canonical(dict(self.settings)), "needs": list(self.needs)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Job":
        return cls(data["name"], data["kind"], data["settings"], tuple(data.get("needs") or ()), data.get("array"),
                   data.get("cost", ""))


def check_plan(jobs: Sequence[Job]) -> None:
    """Refuse duplicate names and dependencies that are missing or circular."""
    names = [j.name for j in jobs]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise PlanError(f"the plan names jobs twice: {duplicates[:5]}")
    known = set(names)
    for job in jobs:
        missing = [n for n in job.needs if n not in known]
        if missing:
            raise PlanError(f"job {job.name} needs {missing}, which the plan does not have")
    order = {name: i for i, name in enumerate(names)}
    for job in jobs:
        later = [n for n in job.needs if order[n] >= order[job.name]]
        if later:
            raise PlanError(f"job {job.name} needs {later}, planned at or after it (the plan must be in dependency "
                            "order, which also rules out cycles)")


def _digest(path: Path) -> str | None:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def input_digests(out: Path, job: Job) -> dict[str, str | None]:
    """The sha256 of each input job's ``done.json`` now (None: not done)."""
    return {name: _digest(Path(out) / name / DONE_FILENAME) for name in job.needs}


def status(out: str | Path, job: Job) -> str:
    """``done``, ``started`` or ``pending`` (module docstring); raises :class:`JobSettingsError` on a conflict."""
    directory = Path(out) / job.name
    settings = canonical(dict(job.settings))
    for filename in (DONE_FILENAME, SETTINGS_FILENAME):
        path = directory / filename
        if not path.is_file():
            continue
        stored = json.loads(path.read_text())
        if stored["settings"] != settings:
            raise JobSettingsError(
                f"job {job.name} in {out} {'finished' if filename == DONE_FILENAME else 'started'} with other "
                f"settings ({first_difference(stored['settings'], settings)}). Restore them, use another --out, or "
                f"delete {directory} (and the jobs that need it) to rerun")
        if filename == DONE_FILENAME:
            now = input_digests(Path(out), job)
            if stored.get("inputs", now) != now:
                changed = sorted(k for k in now if stored["inputs"].get(k) != now[k])
                raise JobSettingsError(f"job {job.name} in {out} was done on other inputs: {changed} changed since. "
                                       f"Delete {directory} to rerun it on the new ones")
            return "done"
    return "started" if (directory / SETTINGS_FILENAME).is_file() else "pending"


def outputs(out: str | Path, name: str) -> dict[str, Any]:
    """The outputs a done job recorded."""
    path = Path(out) / name / DONE_FILENAME
    if not path.is_file():
        raise JobSettingsError(f"job {name} is not done in {out} (no {path}); run the experiment to make it")
    return json.loads(path.read_text())["outputs"]


def run_job(job: Job, out: str | Path, body: Callable[[Job, Path, dict[str, dict[str, Any]]], dict[str, Any]]
            ) -> dict[str, Any]:
    """Run ``body(job, job_dir, inputs)`` unless the job is done; records ``settings.json`` and ``done.json``.

    ``inputs`` maps each needed job's name to its outputs. Returns this job's outputs."""
    out = Path(out)
    if status(out, job) == "done":
        return outputs(out, job.name)
    directory = out / job.name
    for name in job.needs:
        if not (out / name / DONE_FILENAME).is_file():
            raise JobSettingsError(f"job {job.name} needs {name}, which is not done in {out}")
    write_json_atomic(directory / SETTINGS_FILENAME, {"job": job.name, "kind": job.kind,
                                                      "settings": canonical(dict(job.settings))})
    inputs = {name: outputs(out, name) for name in job.needs}
    digests = input_digests(out, job)
    start = time.perf_counter()
    result = body(job, directory, inputs)
    commit = git_commit(Path(__file__).parent)
    write_json_atomic(directory / DONE_FILENAME, {
        "job": job.name, "kind": job.kind, "settings": canonical(dict(job.settings)), "inputs": digests,
        "outputs": canonical(result), "seconds": round(time.perf_counter() - start, 2),
        "finished_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "git_commit": None if commit is None else str(commit)})
    return result


@dataclass
class PlanSummary:
    """What :func:`describe` prints: per kind, how many jobs are done, started and pending."""

    counts: dict[str, dict[str, int]] = field(default_factory=dict)
    lines: list[str] = field(default_factory=list)


def describe(jobs: Iterable[Job], out: str | Path | None = None) -> PlanSummary:
    """One line per job (name, kind, cost, status when ``out`` is given) and the counts per kind."""
    summary = PlanSummary()
    for job in jobs:
        state = status(out, job) if out is not None and Path(out).is_dir() else "pending"
        per = summary.counts.setdefault(job.kind, {"done": 0, "started": 0, "pending": 0})
        per[state] += 1
        needs = f"  <- {', '.join(job.needs)}" if job.needs and len(job.needs) <= 2 else (
            f"  <- {len(job.needs)} jobs" if job.needs else "")
        summary.lines.append(f"{state:<8} {job.kind:<10} {job.name}{f'  ({job.cost})' if job.cost else ''}{needs}")
    return summary
