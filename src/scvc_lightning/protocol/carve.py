"""The carve spec: which camera values are trained and which are held out (paper Sec. V, "Carving and the sparse-axis
flip"), plus the rules that turn a held-out camera into one of the evaluation buckets.

One YAML document defines everything; the training camera sampler, the leak guard and the bucket assignment all
read this object, so no carve number is restated in code. The shipped default is ``carve_default.yaml`` next to
this module (identical to ``configs/protocol/carve.yaml``). Schema::

    version: 1
    axes:                       # every camera field belongs to exactly one axis
      <axis>:
        fields: [<CameraParams field>, ...]
        magnitude: true|false   # bands apply to |value| (signed otherwise); angles are wrapped to (-180, 180] first
        train: <region>         # the trained range before the held-out regions are removed
        heldout: {<region name>: <region>, ...}   # pairwise disjoint; trained = train minus all of them
    buckets:                    # bucket name -> {axis: region name}; unlisted axes must sit at their nominal value
      <bucket>: {<axis>: in_dist | <held-out region name>, ...}
    coverage:                   # bands whose training count is reported (Sec. V: the severe range must stay covered)
      <name>: {axis: <axis>, range: <region>}

A region is a quoted string in interval notation, ``"[0, 62]"``, ``"(20, 30)"``, ``"(62, 75]"``, or a value set
``"{3, 5, 7}"``, or a list of such strings for a union. An axis with several fields (the endpoint's yaw and pitch)
is trained only if every field is; its region for bucketing is that of its largest-magnitude field (Sec. V: a task
with two endpoint values goes by the larger magnitude).
"""

from __future__ import annotations

import importlib.resources
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import yaml

from scvc_lightning.cameras import NOMINAL, CameraParams, wrap_degrees
from scvc_lightning.data.schema import CAMERA_FIELDS
from scvc_lightning.errors import SCVCError
from scvc_lightning.protocol.regions import Region, RegionError, parse_region

IN_DIST = "in_dist"  # the region name of trained values: the distribution-matched ceiling
OUTSIDE_TRAIN = "outside_train"  # a value in no region at all: neither trained nor a named held-out region
ANGLE_FIELDS = ("azimuth", "elevation", "endpoint_yaw", "endpoint_pitch")  # written modulo 360 in task names
DEFAULT_CARVE_RESOURCE = "carve_default.yaml"
SCHEMA_VERSION = 1
_NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
_BUCKET_RE = re.compile(r"^[A-Za-z0-9_]+(/[A-Za-z0-9_]+)*$")


class CarveError(SCVCError, ValueError):
    """An invalid carve spec; the message names the YAML field, its value and what to write instead."""


def canonical_value(field: str, value: float) -> float:
    """An angle wrapped to (-180, 180] (task names write 350 for -10); scale unchanged."""
    return wrap_degrees(value) if field in ANGLE_FIELDS else float(value)


@dataclass(frozen=True)
class Axis:
    """One carved axis: its camera fields, its trained range and its named held-out regions."""

    name: str
    fields: tuple[str, ...]
    magnitude: bool
    train: Region
    heldout: tuple[tuple[str, Region], ...]

    def transform(self, field: str, value: float) -> float:
        """The number the regions are written in: wrapped angle, then ``|.|`` on a magnitude axis."""
        x = canonical_value(field, value)
        return abs(x) if self.magnitude else x

    def region_of(self, x: float) -> str | None:
        """Region name of an already transformed value: a held-out name, ``in_dist``, or None (outside both)."""
        for name, region in self.heldout:
            if region.contains(x):
                return name
        return IN_DIST if self.train.contains(x) else None

    def is_trained(self, x: float) -> bool:
        return self.region_of(x) == IN_DIST

    @property
    def is_sparse(self) -> bool:
        """A sparse axis trains at a handful of values (the Sec. V flip); a dense one trains on bands."""
        return self.train.is_finite

    @property
    def region_names(self) -> tuple[str, ...]:
        return (IN_DIST,) + tuple(name for name, _ in self.heldout)

    def nominal(self, field: str) -> float:
        return self.transform(field, getattr(NOMINAL, field))

    def is_moved(self, camera: CameraParams) -> bool:
        return any(self.transform(f, getattr(camera, f)) != self.nominal(f) for f in self.fields)

    def value(self, camera: CameraParams) -> float:
        """The axis value of a camera: its field of largest (transformed) magnitude."""
        return max((self.transform(f, getattr(camera, f)) for f in self.fields), key=abs)

    def region(self, camera: CameraParams) -> str | None:
        return self.region_of(self.value(camera))

    def trained_points(self) -> tuple[float, ...]:
        """The trained values of a sparse axis, excluding the nominal one (the values pairs are rendered at)."""
        nominal = {self.nominal(f) for f in self.fields}
        return tuple(x for x in self.train.points() if self.is_trained(x) and x not in nominal)


@dataclass(frozen=True)
class BucketRule:
    """A bucket: each listed axis in the given region, every other axis at its nominal value."""

    name: str
    conditions: tuple[tuple[str, str], ...]  # (axis, region name)


@dataclass(frozen=True)
class CoverageBand:
    """A band whose number of training cameras is reported, e.g. the severe azimuths that must stay covered."""

    name: str
    axis: str
    range: Region


@dataclass(frozen=True)
class FieldViolation:
    """A camera field whose value is not trained: held out (``region`` names the held-out region) or outside."""

    field: str
    value: float
    axis: str
    region: str  # a held-out region name, or "outside_train"



@dataclass(frozen=True)
class CarveSpec:
    """The carve-and-hold-out spec of paper Sec. V (see the module docstring for the YAML schema)."""

    axes: tuple[Axis, ...]
    buckets: tuple[BucketRule, ...]
    coverage: tuple[CoverageBand, ...] = ()
    description: str = ""

    def __post_init__(self) -> None:
        _validate(self)

    # -- loading and saving -------------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "CarveSpec":
        return _from_dict(data)

    @classmethod
    def from_yaml(cls, path: str | Path) -> "CarveSpec":
        path = Path(path)
        if not path.is_file():
            raise CarveError(f"carve spec {str(path)!r} does not exist; the shipped default is "
                             "configs/protocol/carve.yaml (also packaged as "
                             "scvc_lightning/protocol/carve_default.yaml)")
        return cls.from_yaml_text(path.read_text(), source=str(path))

    @classmethod
    def from_yaml_text(cls, text: str, source: str = "<string>") -> "CarveSpec":
        try:
            docs = list(yaml.safe_load_all(text))
        except yaml.YAMLError as err:
            raise CarveError(f"{source}: not valid YAML: {err}") from err
        if len(docs) != 1:
            raise CarveError(f"{source}: a carve spec is ONE YAML document, found {len(docs)}")
        try:
            return cls.from_dict(docs[0])
        except CarveError as err:
            raise CarveError(f"{source}: {err}") from err

    @classmethod
    def default(cls) -> "CarveSpec":
        """The paper's carve, shipped as package data so that it works after ``pip install``."""
        return cls.from_yaml_text(default_carve_text(), source=f"scvc_lightning.protocol/{DEFAULT_CARVE_RESOURCE}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": SCHEMA_VERSION,
            "description": self.description,
            "axes": {
                axis.name: {
                    "fields": list(axis.fields),
                    "magnitude": axis.magnitude,
                    "train": axis.train.to_yaml(),
                    "heldout": {name: region.to_yaml() for name, region in axis.heldout},
                }
                for axis in self.axes
            },
            "buckets": {rule.name: dict(rule.conditions) for rule in self.buckets},
            "coverage": {band.name: {"axis": band.axis, "range": band.range.to_yaml()} for band in self.coverage},
        }

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False, width=120)

    # -- queries ------------------------------------------------------------------------------------------------
    def axis(self, name: str) -> Axis:
        for axis in self.axes:
            if axis.name == name:
                return axis
        raise KeyError(f"carve spec has no axis {name!r}; axes are {[a.name for a in self.axes]}")

    def axis_of_field(self, field: str) -> Axis:
        for axis in self.axes:
            if field in axis.fields:
                return axis
        raise KeyError(f"no carve axis holds camera field {field!r}")

    @property
    def bucket_names(self) -> tuple[str, ...]:
        return tuple(rule.name for rule in self.buckets)

    def moved_axes(self, camera: CameraParams) -> tuple[str, ...]:
        """Axes where the camera differs from nominal, in spec order."""
        return tuple(axis.name for axis in self.axes if axis.is_moved(camera))

    def family(self, camera: CameraParams) -> str:
        """The perturbation family: the moved axes joined by '+' (``azimuth``, ``azimuth+elevation``, ...)."""
        moved = self.moved_axes(camera)
        return "+".join(moved) if moved else "nominal"

    def untrained_fields(self, camera: CameraParams) -> list[FieldViolation]:
        """Every field of the camera whose value the carve does not train (held out or outside the range)."""
        out = []
        for axis in self.axes:
            for field in axis.fields:
                value = getattr(camera, field)
                x = axis.transform(field, value)
                if axis.train.contains(x) and not any(region.contains(x) for _, region in axis.heldout):
                    continue
                out.append(FieldViolation(field, float(value), axis.name, axis.region_of(x) or OUTSIDE_TRAIN))
        return out

    def is_trained(self, camera: CameraParams) -> bool:
        return not self.untrained_fields(camera)


def default_carve_text() -> str:
    return importlib.resources.files("scvc_lightning.protocol").joinpath(DEFAULT_CARVE_RESOURCE).read_text()


def _from_dict(data: Any) -> CarveSpec:
    if not isinstance(data, Mapping):
        raise CarveError(f"a carve spec is a mapping with keys version, axes, buckets, coverage; got {data!r}")
    unknown = set(data) - {"version", "description", "axes", "buckets", "coverage"}
    if unknown:
        raise CarveError(f"unknown top-level key(s) {sorted(unknown)}; allowed: version, description, axes, "
                         "buckets, coverage")
    if data.get("version") != SCHEMA_VERSION:
        raise CarveError(f"version: expected {SCHEMA_VERSION}, got {data.get('version')!r}")
    axes_data = data.get("axes")
    if not isinstance(axes_data, Mapping) or not axes_data:
        raise CarveError(f"axes: expected a mapping axis name -> axis, got {axes_data!r}")
    axes = tuple(_axis_from_dict(str(name), value) for name, value in axes_data.items())

    buckets_data = data.get("buckets")
    if not isinstance(buckets_data, Mapping) or not buckets_data:
        raise CarveError(f"buckets: expected a mapping bucket name -> {{axis: region}}, got {buckets_data!r}")
    buckets = []
    for name, conditions in buckets_data.items():
        if not isinstance(conditions, Mapping) or not conditions:
            raise CarveError(f"buckets.{name}: expected a non-empty mapping axis -> region name, got {conditions!r}")
        buckets.append(BucketRule(str(name), tuple((str(a), str(r)) for a, r in conditions.items())))

    coverage_data = data.get("coverage") or {}
    if not isinstance(coverage_data, Mapping):
        raise CarveError(f"coverage: expected a mapping name -> {{axis, range}}, got {coverage_data!r}")
    coverage = []
    for name, band in coverage_data.items():
        if not isinstance(band, Mapping) or set(band) != {"axis", "range"}:
            raise CarveError(f"coverage.{name}: expected {{axis: <axis>, range: <region>}}, got {band!r}")
        coverage.append(CoverageBand(str(name), str(band["axis"]),
                                     _region(band["range"], f"coverage.{name}.range")))
    description = data.get("description") or ""
    if not isinstance(description, str):
        raise CarveError(f"description: expected a string, got {description!r}")
    return CarveSpec(axes, tuple(buckets), tuple(coverage), description)


def _region(value: Any, where: str) -> Region:
    try:
        return parse_region(value, where)
    except RegionError as err:
        raise CarveError(str(err)) from err


def _axis_from_dict(name: str, data: Any) -> Axis:
    where = f"axes.{name}"
    if not isinstance(data, Mapping):
        raise CarveError(f"{where}: expected a mapping with fields, magnitude, train, heldout; got {data!r}")
    unknown = set(data) - {"fields", "magnitude", "train", "heldout"}
    missing = {"fields", "magnitude", "train"} - set(data)
    if unknown or missing:
        raise CarveError(f"{where}: unknown keys {sorted(unknown)}, missing keys {sorted(missing)}; an axis has "
                         "fields, magnitude, train and optionally heldout")
    fields = data["fields"]
    if isinstance(fields, str) or not isinstance(fields, list) or not fields:
        raise CarveError(f"{where}.fields: expected a non-empty list of camera fields, got {fields!r}")
    if not isinstance(data["magnitude"], bool):
        raise CarveError(f"{where}.magnitude: expected true or false, got {data['magnitude']!r}")
    heldout_data = data.get("heldout") or {}
    if not isinstance(heldout_data, Mapping):
        raise CarveError(f"{where}.heldout: expected a mapping region name -> region, got {heldout_data!r}")
    heldout = tuple((str(k), _region(v, f"{where}.heldout.{k}")) for k, v in heldout_data.items())
    return Axis(name, tuple(str(f) for f in fields), data["magnitude"], _region(data["train"], f"{where}.train"),
                heldout)


def _validate(spec: CarveSpec) -> None:
    seen_fields: dict[str, str] = {}
    names = [axis.name for axis in spec.axes]
    if len(set(names)) != len(names):
        raise CarveError(f"axes: duplicate axis names in {names}")
    for axis in spec.axes:
        where = f"axes.{axis.name}"
        if not _NAME_RE.match(axis.name):
            raise CarveError(f"{where}: axis names are identifiers (letters, digits, _), got {axis.name!r}")
        for field in axis.fields:
            if field not in CAMERA_FIELDS:
                raise CarveError(f"{where}.fields: {field!r} is not a camera field; choose from {CAMERA_FIELDS}")
            if field in seen_fields:
                raise CarveError(f"{where}.fields: {field!r} already belongs to axis {seen_fields[field]!r}")
            seen_fields[field] = axis.name
        if len(axis.fields) > 1 and not axis.magnitude:
            raise CarveError(f"{where}.magnitude: an axis with several fields {list(axis.fields)} is bucketed by "
                             "its largest magnitude, so it must set magnitude: true")
        regions = [("train", axis.train)] + [(f"heldout.{n}", r) for n, r in axis.heldout]
        if axis.magnitude:
            for label, region in regions:
                if region.min_value() < 0:
                    raise CarveError(f"{where}.{label}: {region} has negative values, but magnitude: true means "
                                     "regions are written in |value|")
        held_names = [n for n, _ in axis.heldout]
        for n in held_names:
            if n == IN_DIST or not _NAME_RE.match(n):
                raise CarveError(f"{where}.heldout: region name {n!r} must be an identifier other than {IN_DIST!r}")
        for i, (n1, r1) in enumerate(axis.heldout):
            for n2, r2 in axis.heldout[i + 1:]:
                if r1.intersects(r2):
                    raise CarveError(f"{where}.heldout: regions {n1!r} {r1} and {n2!r} {r2} overlap; a value must "
                                     "belong to one held-out region")
        for field in axis.fields:
            if not axis.is_trained(axis.nominal(field)):
                raise CarveError(f"{where}: the nominal {field} {axis.nominal(field):g} must be trained (every pair "
                                 f"leaves the other axes nominal); add it to {where}.train")
        if axis.is_sparse and not axis.trained_points():
            raise CarveError(f"{where}.train: {axis.train} leaves no trained value besides the nominal one")
    missing = [f for f in CAMERA_FIELDS if f not in seen_fields]
    if missing:
        raise CarveError(f"axes: camera field(s) {missing} belong to no axis; the leak guard must check every field")

    axes = {axis.name: axis for axis in spec.axes}
    bucket_names = [rule.name for rule in spec.buckets]
    if len(set(bucket_names)) != len(bucket_names):
        raise CarveError(f"buckets: duplicate bucket names in {bucket_names}")
    for rule in spec.buckets:
        if not _BUCKET_RE.match(rule.name):
            raise CarveError(f"buckets: bucket name {rule.name!r} must be words joined by '/', "
                             "e.g. 'c2_azimuth/interp'")
        for axis_name, region in rule.conditions:
            if axis_name not in axes:
                raise CarveError(f"buckets.{rule.name}: unknown axis {axis_name!r}; axes are {list(axes)}")
            if region not in axes[axis_name].region_names:
                raise CarveError(f"buckets.{rule.name}.{axis_name}: unknown region {region!r}; axis {axis_name!r} has "
                                 f"{list(axes[axis_name].region_names)}")
    for i, a in enumerate(spec.buckets):
        for b in spec.buckets[i + 1:]:
            if _rules_overlap(a, b, axes):
                raise CarveError(f"buckets: {a.name!r} {dict(a.conditions)} and {b.name!r} {dict(b.conditions)} can "
                                 "match the same camera; every camera must fall in at most one bucket")
    for band in spec.coverage:
        if band.axis not in axes:
            raise CarveError(f"coverage.{band.name}.axis: unknown axis {band.axis!r}; axes are {list(axes)}")


def _rules_overlap(a: BucketRule, b: BucketRule, axes: Mapping[str, Axis]) -> bool:
    """Whether some non-nominal camera satisfies both rules (unlisted axis = nominal, whose region is in_dist)."""
    ca, cb = dict(a.conditions), dict(b.conditions)
    shared_moved = False
    for name in axes:
        ra, rb = ca.get(name), cb.get(name)
        if ra is None and rb is None:
            continue
        if ra is None or rb is None:
            if (ra or rb) != IN_DIST:
                return False
            continue
        if ra != rb:
            return False
        shared_moved = True
    return shared_moved
