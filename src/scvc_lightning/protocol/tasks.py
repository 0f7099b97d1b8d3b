"""The official LIBERO-Plus camera tasks, read from the benchmark's task classification JSON or a plain name list.

A camera task's parameters exist only in its name (docs: camera-geometry.md, "Encoding")::

    <base>_view_<H>_<V>_<S>_<ER>_<EV>_initstate_<K>

``H`` azimuth, ``V`` elevation, ``ER`` endpoint yaw and ``EV`` endpoint pitch are integer degrees written modulo
360 (350 means -10) and are wrapped to (-180, 180]; ``S`` is the distance scale in percent. Names that do not
parse are returned in ``OfficialTasks.unparsed`` with the reason, never dropped.
"""

from __future__ import annotations

import gzip
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from scvc_lightning.cameras import CameraParams, wrap_degrees
from scvc_lightning.errors import SCVCError

PACKAGED_CLASSIFICATION = "data/liberoplus_task_classification.json.gz"  # the benchmark's JSON, see data/README.md
CAMERA_CATEGORY = "Camera Viewpoints"  # the camera track's category in task_classification.json
_TASK_RE = re.compile(r"^(?P<base>.+?)_view_(?P<params>[^_]+(?:_[^_]+){4})_initstate_(?P<init>[^_]+)$")
_INT_RE = re.compile(r"^-?\d+$")


class TaskListError(SCVCError, ValueError):
    """A task list file that cannot be read at all (missing, malformed JSON, wrong structure)."""


class TaskNameError(SCVCError, ValueError):
    """A task name that is not ``<base>_view_<H>_<V>_<S>_<ER>_<EV>_initstate_<K>``."""


@dataclass(frozen=True)
class CameraTask:
    """One official camera task: its name, suite, base LIBERO task and parsed camera."""

    name: str
    base_task: str
    camera: CameraParams
    init_state: int
    suite: str | None = None  # None when read from a plain name list
    task_id: int | None = None  # the JSON's 1-based ``id``
    difficulty_level: int | None = None  # the benchmark's level; never used for bucketing (not monotone in angle)


@dataclass(frozen=True)
class UnparsedTask:
    """A camera-track name that could not be parsed, with where it came from and why."""

    name: str
    reason: str
    suite: str | None = None
    source: str = ""  # e.g. "task_classification.json:libero_goal[12]" or "tasks.txt:7"


@dataclass
class OfficialTasks:
    """Parsed camera tasks plus every camera-track name that failed to parse."""

    tasks: list[CameraTask] = field(default_factory=list)
    unparsed: list[UnparsedTask] = field(default_factory=list)
    num_other_category: int = 0  # JSON entries of other perturbation categories (not camera tasks)


def parse_task_name(name: str, suite: str | None = None) -> CameraTask:
    """Parse one camera-task name; raises :class:`TaskNameError` naming the problem."""
    match = _TASK_RE.match(name.strip())
    if not match:
        raise TaskNameError(f"{name!r} is not '<base>_view_<H>_<V>_<S>_<ER>_<EV>_initstate_<K>'")
    parts = match.group("params").split("_")
    labels = ("H", "V", "S", "ER", "EV")
    for label, text in zip(labels, parts):
        if not _INT_RE.match(text):
            raise TaskNameError(f"{name!r}: camera parameter {label} = {text!r} is not an integer")
    if not _INT_RE.match(match.group("init")):
        raise TaskNameError(f"{name!r}: initstate {match.group('init')!r} is not an integer")
    h, v, s, er, ev = (int(p) for p in parts)
    if s <= 0:
        raise TaskNameError(f"{name!r}: scale S = {s} must be a positive percentage")
    camera = CameraParams(azimuth=wrap_degrees(h), elevation=wrap_degrees(v), scale=float(s),
                          endpoint_yaw=wrap_degrees(er), endpoint_pitch=wrap_degrees(ev))
    return CameraTask(name=name.strip(), base_task=match.group("base"), camera=camera,
                      init_state=int(match.group("init")), suite=suite)


def packaged_classification() -> Path:
    """The copy of LIBERO-Plus's ``task_classification.json`` shipped with the package (gzip; data/README.md)."""
    return Path(__file__).resolve().parent / PACKAGED_CLASSIFICATION


def read_task_list_text(path: str | Path) -> str:
    """The text of a task list file; ``.gz`` files are decompressed."""
    path = Path(path)
    if path.suffix.lower() == ".gz":
        with gzip.open(path, "rt", encoding="utf-8") as f:
            return f.read()
    return path.read_text()


def load_official_tasks(path: str | Path) -> OfficialTasks:
    """Read ``task_classification.json`` (suites -> entries, category "Camera Viewpoints" kept) or a ``.txt`` list.

    A ``.json`` file (or any file whose first non-blank character is ``{``) is read as the classification JSON;
    anything else as one task name per line, blank lines and ``#`` comments ignored. ``.gz`` files are read
    decompressed (:func:`packaged_classification` is one).
    """
    path = Path(path)
    if not path.is_file():
        raise TaskListError(f"task list {str(path)!r} does not exist; point --tasks at LIBERO-Plus's "
                            "libero/libero/benchmark/task_classification.json or a text file of task names")
    text = read_task_list_text(path)
    if path.suffix.lower() == ".gz":
        path = path.with_suffix("")
    if path.suffix.lower() == ".json" or text.lstrip().startswith("{"):
        return _from_classification_json(text, path)
    return _from_name_list(text, path)


def _from_classification_json(text: str, path: Path) -> OfficialTasks:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise TaskListError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(data, dict) or not data:
        raise TaskListError(f"{path}: expected a JSON object of suites -> list of task entries")
    out = OfficialTasks()
    for suite, entries in data.items():
        if not isinstance(entries, list):
            raise TaskListError(f"{path}: suite {suite!r} should be a list of task entries, "
                                f"got {type(entries).__name__}")
        for i, entry in enumerate(entries):
            where = f"{path.name}:{suite}[{i}]"
            if not isinstance(entry, dict) or "name" not in entry or "category" not in entry:
                raise TaskListError(f"{where}: an entry needs at least 'name' and 'category', got {entry!r}")
            if entry["category"] != CAMERA_CATEGORY:
                out.num_other_category += 1
                continue
            try:
                task = parse_task_name(str(entry["name"]), suite=suite)
            except TaskNameError as err:
                out.unparsed.append(UnparsedTask(str(entry["name"]), str(err), suite, where))
                continue
            out.tasks.append(CameraTask(task.name, task.base_task, task.camera, task.init_state, suite,
                                        _int_or_none(entry.get("id")), _int_or_none(entry.get("difficulty_level"))))
    return out


def _from_name_list(text: str, path: Path) -> OfficialTasks:
    out = OfficialTasks()
    for lineno, line in enumerate(text.splitlines(), start=1):
        name = line.split("#", 1)[0].strip()
        if not name:
            continue
        try:
            out.tasks.append(parse_task_name(name))
        except TaskNameError as err:
            out.unparsed.append(UnparsedTask(name, str(err), None, f"{path.name}:{lineno}"))
    return out


def _int_or_none(value) -> int | None:
    return int(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None
