"""Assign official camera tasks to the twelve evaluation buckets of paper Sec. V ("Buckets, controls, ...").

The rules live in the carve spec (``buckets:``): a bucket lists a region per axis, and every axis it does not
list must sit at its nominal value. Buckets inside trained bands are the distribution-matched ceiling
(``*/in_dist``), buckets in holes are interpolation, buckets beyond the trained range extrapolation.

Decisions this module makes explicit:

- An official azimuth-only task whose |H| the carve trains (|H| in [0, 20] or [30, 62] under the default carve)
  goes to ``c2_azimuth/in_dist``; likewise a trained-scale dolly task to ``c1_dolly/in_dist``. Those poses were
  trained on, so these buckets carry no OOD claim.
- An elevation task (V = 15) is bucketed by its azimuth: trained azimuth -> ``c2_elevation/extrap``, azimuth in
  the hole -> ``compound/elev_az_hole``, beyond -> ``compound/elev_az_beyond``.
- A task that matches no rule (the nominal camera, a mix of families the benchmark never uses, an elevation or
  endpoint value the carve trains, a value outside every region) is returned in ``unknown`` with the reason.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from scvc_lightning.cameras import CameraParams
from scvc_lightning.errors import SCVCError
from scvc_lightning.protocol.carve import CarveSpec
from scvc_lightning.protocol.tasks import CameraTask


class BucketError(SCVCError, ValueError):
    """Tasks that could not be bucketed where every task must be; the message lists them."""


@dataclass(frozen=True)
class UnknownTask:
    task: CameraTask
    reason: str


@dataclass
class BucketAssignment:
    """Tasks per bucket (every bucket of the spec present, possibly empty) and the tasks no rule matched."""

    buckets: dict[str, list[CameraTask]]
    unknown: list[UnknownTask] = field(default_factory=list)

    @property
    def counts(self) -> dict[str, int]:
        return {name: len(tasks) for name, tasks in self.buckets.items()}

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def bucket_of(carve: CarveSpec, camera: CameraParams) -> tuple[str | None, str]:
    """The bucket of one camera and a reason: ``(name, "")`` or ``(None, why no rule matched)``."""
    moved = carve.moved_axes(camera)
    if not moved:
        return None, "nominal camera: not a camera perturbation"
    regions = {axis.name: axis.region(camera) for axis in carve.axes}
    for rule in carve.buckets:
        conditions = dict(rule.conditions)
        if any(name not in conditions for name in moved):
            continue
        if all(regions[name] == region for name, region in conditions.items()):
            return rule.name, ""
    described = ", ".join(f"{name}={carve.axis(name).value(camera):g} ({regions[name] or 'outside every region'})"
                          for name in moved)
    return None, f"no bucket rule matches moved axes {described}"


def assign_buckets(carve: CarveSpec, tasks: Iterable[CameraTask]) -> BucketAssignment:
    """Bucket every task; unmatched ones are collected in ``unknown`` (never dropped)."""
    out = BucketAssignment({name: [] for name in carve.bucket_names})
    for task in tasks:
        name, reason = bucket_of(carve, task.camera)
        if name is None:
            out.unknown.append(UnknownTask(task, reason))
        else:
            out.buckets[name].append(task)
    return out


def official_camera_tuples(
    tasks: Iterable[CameraTask], carve: CarveSpec | None = None, allow_unknown: bool = False
) -> dict[str, list[CameraParams]]:
    """The DISTINCT official cameras of each bucket (sorted), for evaluation.

    Raises :class:`BucketError` listing the tasks no rule matched unless ``allow_unknown``.
    """
    carve = carve or CarveSpec.default()
    assignment = assign_buckets(carve, tasks)
    if assignment.unknown and not allow_unknown:
        listed = "\n".join(f"  {u.task.name}: {u.reason}" for u in assignment.unknown)
        raise BucketError(f"{len(assignment.unknown)} task(s) fall in no bucket (pass allow_unknown=True to "
                          f"evaluate the rest):\n{listed}")
    return {name: sorted({t.camera for t in tasks_}, key=CameraParams.as_list)
            for name, tasks_ in assignment.buckets.items()}
