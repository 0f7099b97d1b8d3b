"""The benchmark's tasks by name: the camera track, its base tasks, and the errors for names that are neither.

The catalogue is the benchmark's own ``task_classification.json`` (a packaged copy by default,
``protocol/data/README.md``). A camera task ``<base>_view_<H>_<V>_<S>_<ER>_<EV>_initstate_0`` is its base LIBERO
task (same BDDL, objects, init states, success predicate, language) seen from a moved agentview; the base task
itself, under the benchmark's nominal camera, is what bucket ``nominal`` evaluates. This module is pure Python.
"""

from __future__ import annotations

import difflib
import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from scvc_lightning.cameras import NOMINAL, CameraParams
from scvc_lightning.errors import SCVCError
from scvc_lightning.protocol.tasks import (CAMERA_CATEGORY, load_official_tasks, packaged_classification,
                                           read_task_list_text)

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")  # the suites of the camera track
NOMINAL_CATEGORY = "nominal"  # a base task: the camera track's tasks without their camera move
NUM_CLOSEST = 5


class UnknownTaskError(SCVCError, ValueError):
    """A name that is no task of the benchmark; the message lists the closest official names."""


class NotACameraTaskError(SCVCError, ValueError):
    """An official task of another perturbation category; the message names its category."""


@dataclass(frozen=True)
class BenchmarkTask:
    """One task the adapter can build: an official camera task, or a base task under the nominal camera."""

    name: str  # as the benchmark names it
    suite: str
    base_task: str  # the BDDL / init-state file stem
    camera: CameraParams
    category: str  # "Camera Viewpoints" or "nominal"

    @property
    def is_nominal(self) -> bool:
        return self.category == NOMINAL_CATEGORY

    @property
    def language(self) -> str:
        return instruction(self.base_task)


def instruction(base_task: str) -> str:
    """The instruction the benchmark's task loader gives a policy, without its camera suffix bug.

    The loader derives it from the file name: underscores become spaces, and LIBERO-10's ``<SCENE>_SCENE<n>_``
    prefix is dropped (camera-geometry.md, "Encoding"; the BDDL's own ``:language`` differs for some tasks in
    LIBERO-Plus, e.g. "Put the bowl on the top of the drawer" for ``put_the_bowl_on_top_of_the_cabinet``).
    """
    name = base_task
    if name[:1].isupper() and "SCENE" in name:
        rest = name[name.find("SCENE") + len("SCENE"):]
        name = rest.split("_", 1)[1] if "_" in rest else rest
    return " ".join(name.split("_"))


@dataclass(frozen=True)
class Catalogue:
    tasks: dict[str, BenchmarkTask]  # camera tasks and base tasks, by name
    other_categories: dict[str, tuple[str, str]]  # name -> (suite, category) of every non-camera official task

    def camera_tasks(self, suites: tuple[str, ...] = SUITES) -> list[BenchmarkTask]:
        return [t for t in self.tasks.values() if not t.is_nominal and t.suite in suites]

    def base_tasks(self, suites: tuple[str, ...] = SUITES) -> list[BenchmarkTask]:
        return [t for t in self.tasks.values() if t.is_nominal and t.suite in suites]


@lru_cache(maxsize=4)
def _catalogue(path: str) -> Catalogue:
    parsed = load_official_tasks(path)
    if parsed.unparsed:
        raise ValueError(f"{path}: {len(parsed.unparsed)} camera task names do not parse, e.g. "
                         f"{parsed.unparsed[0].name!r}: {parsed.unparsed[0].reason}")
    tasks: dict[str, BenchmarkTask] = {}
    for t in parsed.tasks:
        if t.suite not in SUITES:
            raise ValueError(f"{path}: camera task {t.name!r} is in suite {t.suite!r}, not one of {SUITES}")
        tasks[t.name] = BenchmarkTask(t.name, t.suite, t.base_task, t.camera, CAMERA_CATEGORY)
        known = tasks.get(t.base_task)
        if known is not None and known.suite != t.suite:
            raise ValueError(f"{path}: base task {t.base_task!r} is in suites {known.suite!r} and {t.suite!r}")
        tasks[t.base_task] = BenchmarkTask(t.base_task, t.suite, t.base_task, NOMINAL, NOMINAL_CATEGORY)
    others: dict[str, tuple[str, str]] = {}
    for suite, entries in json.loads(read_task_list_text(path)).items():
        for entry in entries:
            if entry["category"] != CAMERA_CATEGORY and entry["name"] not in tasks:
                others[entry["name"]] = (suite, entry["category"])
    return Catalogue(tasks, others)


def catalogue(path: str | Path | None = None) -> Catalogue:
    """The catalogue of a classification JSON (default: the packaged copy)."""
    return _catalogue(str(Path(path) if path is not None else packaged_classification()))


def resolve_task(name: str, path: str | Path | None = None) -> BenchmarkTask:
    """The task called ``name``; raises :class:`UnknownTaskError` or :class:`NotACameraTaskError` otherwise."""
    cat = catalogue(path)
    name = str(name).strip()
    if name in cat.tasks:
        return cat.tasks[name]
    if name in cat.other_categories:
        suite, category = cat.other_categories[name]
        raise NotACameraTaskError(
            f"{name!r} is a LIBERO-Plus {category!r} task ({suite}), not in the camera track; scvc evaluates the "
            f"{CAMERA_CATEGORY!r} tasks and their base tasks (nominal camera) only")
    closest = difflib.get_close_matches(name, list(cat.tasks), n=NUM_CLOSEST, cutoff=0.0)
    listed = "\n".join(f"  {c}" for c in closest)
    raise UnknownTaskError(f"{name!r} is not a LIBERO-Plus camera task or base task; the closest official names "
                           f"are:\n{listed}")
