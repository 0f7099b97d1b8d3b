"""Per-episode evaluation records: one JSON object per line, shared by the evaluator and ``scvc compare``.

A record is one closed-loop episode of one task under one camera. The unit of analysis (paper Sec. V-C) is the
*task*: a (base task, camera) cell like one official LIBERO-Plus task instance, named by ``task_id``; its success
rate is the mean over its trials. An evaluation *cell* is ``(task_id, trial)`` and appears at most once per run,
which is what makes an interrupted run resumable: :func:`done_cells` says what is finished and the evaluator
appends only the rest.

File format (``episodes.jsonl``): UTF-8, one record per line, keys as the :class:`EpisodeRecord` fields::

    {"task_id": "Lift_view_30_0_100_0_0", "env_task": "Lift", "camera": [30.0, 0.0, 100.0, 0.0, 0.0],
     "bucket": "c2_azimuth/interp", "trial": 0, "seed": 1000, "success": true, "steps": 41, "extras": {}}

:func:`append_record` writes one line with a single ``O_APPEND`` write, then flushes and fsyncs it, so a killed
run loses at most the line being written; :func:`read_records` accepts such a truncated last line (with a
:class:`TruncatedRecordWarning`) and nothing else malformed.
"""

from __future__ import annotations

import json
import math
import numbers
import os
import warnings
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from scvc_lightning.cameras import CameraParams
from scvc_lightning.errors import SCVCError
from scvc_lightning.stats import wilson_interval

RESULTS_FILENAME = "episodes.jsonl"  # the records file of an evaluation run directory
RECORD_FIELDS = ("task_id", "env_task", "camera", "bucket", "trial", "seed", "success", "steps", "extras")
NUM_CAMERA_PARAMS = 5
ANGLE_INDICES = (0, 1, 3, 4)  # azimuth, elevation, endpoint yaw, endpoint pitch: written modulo 360 in task names
NUM_EXAMPLES = 5  # offending rows quoted in an error message


class RecordError(SCVCError, ValueError):
    """An episode record or records file that cannot be trusted as written."""


class DuplicateCellError(RecordError):
    """The same (task_id, trial) cell appears more than once in one run."""


class TruncatedRecordWarning(UserWarning):
    """The last line of a records file is incomplete (the run was killed mid-write); it is ignored."""


def _format_camera_value(value: float, is_angle: bool) -> str:
    if is_angle:
        value = value % 360.0
    if value == round(value):
        return str(int(round(value)))
    return f"{value:.6f}".rstrip("0").rstrip(".")


def make_task_id(env_task: str, camera: CameraParams | Sequence[float]) -> str:
    """Name a (task, camera) cell the way LIBERO-Plus names its task instances: ``<task>_view_<H>_<V>_<S>_<ER>_<EV>``.

    Angles are written modulo 360 (azimuth -30 is ``330``), the scale in percent; whole numbers without a decimal
    point, e.g. ``make_task_id("Lift", [30, 0, 100, 0, 0]) == "Lift_view_30_0_100_0_0"``.
    """
    if not isinstance(env_task, str) or not env_task:
        raise ValueError(f"env_task must be a non-empty task name, got {env_task!r}")
    params = camera if isinstance(camera, CameraParams) else CameraParams.from_sequence(camera)
    parts = [_format_camera_value(v, i in ANGLE_INDICES) for i, v in enumerate(params.as_list())]
    return f"{env_task}_view_" + "_".join(parts)


def _require_int(name: str, value, minimum: int | None = None) -> int:
    # numpy integers are accepted (and stored as int); bool is an int subclass, but a success flag in an integer
    # field is a bug, not a number.
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise RecordError(f"EpisodeRecord.{name} must be an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise RecordError(f"EpisodeRecord.{name} must be >= {minimum}, got {value!r}")
    return int(value)


@dataclass
class EpisodeRecord:
    """One closed-loop episode. ``camera`` is [azimuth, elevation, scale, endpoint_yaw, endpoint_pitch] (5,)."""

    task_id: str  # the (task, camera) cell, e.g. "Lift_view_30_0_100_0_0" (make_task_id)
    env_task: str  # simulator task the policy ran, e.g. "Lift"
    camera: list[float]  # LIBERO-Plus camera parameters, degrees / percent
    bucket: str  # protocol bucket of the camera, e.g. "c2_azimuth/extrap"; "nominal" for the nominal camera
    trial: int  # trial index within the task, 0-based
    seed: int  # environment seed of this episode
    success: bool
    steps: int  # environment steps taken
    extras: dict = field(default_factory=dict)  # anything else worth keeping (JSON-serialisable)

    def __post_init__(self) -> None:
        for name in ("task_id", "env_task", "bucket"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                raise RecordError(f"EpisodeRecord.{name} must be a non-empty string, got {value!r}")
        if isinstance(self.camera, CameraParams):
            self.camera = self.camera.as_list()
        try:
            camera = [float(v) for v in self.camera]
        except (TypeError, ValueError) as err:
            raise RecordError(f"EpisodeRecord.camera must be 5 numbers, got {self.camera!r}") from err
        if len(camera) != NUM_CAMERA_PARAMS or not all(math.isfinite(v) for v in camera):
            raise RecordError(
                "EpisodeRecord.camera must be 5 finite numbers [azimuth, elevation, scale, endpoint_yaw, "
                f"endpoint_pitch], got {self.camera!r}"
            )
        self.camera = camera
        self.trial = _require_int("trial", self.trial, minimum=0)
        self.seed = _require_int("seed", self.seed)
        self.steps = _require_int("steps", self.steps, minimum=0)
        # A simulator's success flag is often numpy.bool_; a 0/1 or a reward is refused rather than guessed at.
        if not isinstance(self.success, (bool, np.bool_)):
            raise RecordError(f"EpisodeRecord.success must be true or false, got {self.success!r}")
        self.success = bool(self.success)
        if not isinstance(self.extras, dict):
            raise RecordError(f"EpisodeRecord.extras must be a dict, got {type(self.extras).__name__}")

    @property
    def cell(self) -> tuple[str, int]:
        return (self.task_id, self.trial)

    def to_dict(self) -> dict:
        return asdict(self)

    def to_json(self) -> str:
        try:
            return json.dumps(self.to_dict(), allow_nan=False, separators=(",", ":"))
        except (TypeError, ValueError) as err:
            raise RecordError(f"EpisodeRecord {self.cell} is not JSON-serialisable (check extras): {err}") from err

    @classmethod
    def from_dict(cls, data: dict) -> "EpisodeRecord":
        if not isinstance(data, dict):
            raise RecordError(f"an episode record is a JSON object, got {type(data).__name__}")
        missing = [name for name in RECORD_FIELDS if name not in data]
        unknown = sorted(set(data) - set(RECORD_FIELDS))
        if missing or unknown:
            raise RecordError(
                f"episode record has missing fields {missing} and unknown fields {unknown}; the fields are "
                f"{list(RECORD_FIELDS)} (put anything else under 'extras')"
            )
        return cls(**{f.name: data[f.name] for f in fields(cls)})


def _repair_tail(path: Path) -> None:
    """Make the file end in a newline before appending, so a new record never glues onto a cut-off line."""
    with open(path, "rb+") as handle:
        handle.seek(0, os.SEEK_END)
        if handle.tell() == 0:
            return
        handle.seek(-1, os.SEEK_END)
        if handle.read(1) == b"\n":
            return
        handle.seek(0)
        data = handle.read()
        cut = data.rfind(b"\n") + 1
        tail = data[cut:]
        try:
            EpisodeRecord.from_dict(json.loads(tail.decode("utf-8")))
        except (UnicodeDecodeError, json.JSONDecodeError, RecordError, TypeError):
            warnings.warn(
                f"{path}: dropping an incomplete last line ({len(tail)} bytes) left by an interrupted write",
                TruncatedRecordWarning,
                stacklevel=3,
            )
            handle.truncate(cut)
        else:
            handle.seek(0, os.SEEK_END)
            handle.write(b"\n")  # a complete record whose newline was cut off
        handle.flush()
        os.fsync(handle.fileno())


def append_record(path: str | os.PathLike, rec: EpisodeRecord) -> None:
    """Append ``rec`` as one line and fsync it. Creates the file (and its folder) if needed.

    Does not look for duplicates (that would re-read the file per episode); :func:`read_records` refuses them, and
    the evaluator skips :func:`done_cells`. Meant for a single writer per file.
    """
    if not isinstance(rec, EpisodeRecord):
        raise TypeError(f"append_record takes an EpisodeRecord, got {type(rec).__name__}")
    path = Path(path)
    line = (rec.to_json() + "\n").encode("utf-8")
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        _repair_tail(path)
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        written = os.write(fd, line)
        if written != len(line):
            raise OSError(f"{path}: short write ({written} of {len(line)} bytes)")
        os.fsync(fd)
    finally:
        os.close(fd)


def _parse_line(raw: bytes) -> EpisodeRecord:
    return EpisodeRecord.from_dict(json.loads(raw.decode("utf-8")))


def read_records(path: str | os.PathLike) -> list[EpisodeRecord]:
    """All records of a JSON-lines file, in file order.

    Tolerates exactly one defect: an incomplete last line without a trailing newline (a run killed mid-write),
    which is skipped with a :class:`TruncatedRecordWarning`. Any other malformed line, a duplicate
    (task_id, trial) cell, or a task_id whose env_task / camera / bucket differ between its lines raises
    :class:`RecordError`. Blank lines are ignored.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no episode records at {path} (expected a JSON-lines file written by the evaluator)")
    chunks = path.read_bytes().split(b"\n")
    # After the final newline split() leaves b""; anything else there is a line whose newline never landed.
    tail = chunks.pop()
    records: list[EpisodeRecord] = []
    line_numbers: list[int] = []
    for number, raw in enumerate(chunks, start=1):
        if not raw.strip():
            continue
        try:
            records.append(_parse_line(raw))
        except (UnicodeDecodeError, json.JSONDecodeError, RecordError, TypeError) as err:
            raise RecordError(
                f"{path}:{number}: not a valid episode record ({err}); only an incomplete last line is tolerated"
            ) from err
        line_numbers.append(number)
    if tail.strip():
        try:
            records.append(_parse_line(tail))
            line_numbers.append(len(chunks) + 1)
        except (UnicodeDecodeError, json.JSONDecodeError, RecordError, TypeError):
            warnings.warn(
                f"{path}:{len(chunks) + 1}: ignoring an incomplete last line ({len(tail)} bytes), "
                "left by an interrupted write; that episode will be re-run on resume",
                TruncatedRecordWarning,
                stacklevel=2,
            )
    _check_unique_cells(path, records, line_numbers)
    _check_consistent_tasks(path, records)
    return records


def _check_unique_cells(path: Path, records: list[EpisodeRecord], line_numbers: list[int]) -> None:
    seen: dict[tuple[str, int], list[int]] = defaultdict(list)
    for rec, number in zip(records, line_numbers):
        seen[rec.cell].append(number)
    duplicates = {cell: lines for cell, lines in seen.items() if len(lines) > 1}
    if duplicates:
        examples = "; ".join(
            f"(task_id={cell[0]!r}, trial={cell[1]}) on lines {lines}"
            for cell, lines in list(duplicates.items())[:NUM_EXAMPLES]
        )
        raise DuplicateCellError(
            f"{path}: {len(duplicates)} (task_id, trial) cells appear more than once, e.g. {examples}. "
            "Each cell is one episode; two runs were probably written into one file: keep one of them"
        )


def _check_consistent_tasks(path: Path, records: list[EpisodeRecord]) -> None:
    first: dict[str, EpisodeRecord] = {}
    for rec in records:
        ref = first.setdefault(rec.task_id, rec)
        for name in ("env_task", "camera", "bucket"):
            if getattr(rec, name) != getattr(ref, name):
                raise RecordError(
                    f"{path}: task_id {rec.task_id!r} has {name}={getattr(ref, name)!r} on trial {ref.trial} but "
                    f"{getattr(rec, name)!r} on trial {rec.trial}; one task_id must name one (task, camera, bucket)"
                )


def done_cells(path: str | os.PathLike) -> set[tuple[str, int]]:
    """The (task_id, trial) cells already recorded in ``path``; empty when the file does not exist yet."""
    path = Path(path)
    if not path.exists():
        return set()
    return {rec.cell for rec in read_records(path)}


@dataclass(frozen=True)
class SuccessRate:
    """Successes out of episodes, with the rate and its Wilson 95% interval (proportions, not percent)."""

    successes: int
    trials: int
    rate: float
    low: float
    high: float

    @classmethod
    def from_counts(cls, successes: int, trials: int) -> "SuccessRate":
        low, high = wilson_interval(successes, trials)
        return cls(int(successes), int(trials), successes / trials, low, high)


@dataclass(frozen=True)
class TaskSummary:
    task_id: str
    env_task: str
    camera: tuple[float, ...]
    bucket: str
    success: SuccessRate  # over the task's trials


@dataclass(frozen=True)
class BucketSummary:
    bucket: str
    num_tasks: int
    success: SuccessRate  # pooled over every episode of the bucket
    mean_task_rate: float  # mean over tasks of their success rates: the quantity Table II compares


@dataclass(frozen=True)
class RunSummary:
    tasks: dict[str, TaskSummary]  # by task_id, sorted
    buckets: dict[str, BucketSummary]  # by bucket, sorted


def summarise(records: Iterable[EpisodeRecord]) -> RunSummary:
    """Per-task and per-bucket success with Wilson 95% intervals.

    The bucket interval treats its episodes as independent Bernoulli trials (as the paper's audit CIs do); for the
    method-vs-control question use the paired task bootstrap in ``scvc compare``, which resamples tasks.
    """
    by_task: dict[str, list[EpisodeRecord]] = defaultdict(list)
    for rec in records:
        by_task[rec.task_id].append(rec)
    tasks: dict[str, TaskSummary] = {}
    for task_id in sorted(by_task):
        recs = by_task[task_id]
        ref = recs[0]
        tasks[task_id] = TaskSummary(
            task_id=task_id,
            env_task=ref.env_task,
            camera=tuple(ref.camera),
            bucket=ref.bucket,
            success=SuccessRate.from_counts(sum(r.success for r in recs), len(recs)),
        )
    by_bucket: dict[str, list[TaskSummary]] = defaultdict(list)
    for task in tasks.values():
        by_bucket[task.bucket].append(task)
    buckets: dict[str, BucketSummary] = {}
    for bucket in sorted(by_bucket):
        members = by_bucket[bucket]
        buckets[bucket] = BucketSummary(
            bucket=bucket,
            num_tasks=len(members),
            success=SuccessRate.from_counts(
                sum(t.success.successes for t in members), sum(t.success.trials for t in members)
            ),
            mean_task_rate=sum(t.success.rate for t in members) / len(members),
        )
    return RunSummary(tasks=tasks, buckets=buckets)


__all__ = [
    "BucketSummary",
    "DuplicateCellError",
    "EpisodeRecord",
    "RECORD_FIELDS",
    "RecordError",
    "RunSummary",
    "SuccessRate",
    "TaskSummary",
    "TruncatedRecordWarning",
    "append_record",
    "done_cells",
    "make_task_id",
    "read_records",
    "summarise",
]
