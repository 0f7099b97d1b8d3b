"""The leak guard of paper Sec. V: "an automated guard asserts that no held-out value appears in any training row".

A row is one pair of a pair manifest (JSONL) or the ``meta.json`` of one sample of a training shard. Only rows
with ``split == "train"`` are checked; every camera they carry (``camera_perturbed`` and, when present,
``camera_nominal``) must have every field in the carve's trained set. A value in a held-out region is a leak; a
value outside the trained range altogether (say azimuth 80, or endpoint 9) is reported too, as
``outside_train``, because the carve defines what training may contain. Rollout rows (``camera_perturbed`` null)
have no perturbed camera to check but are counted. Comparisons are exact (no tolerance): 20.000001 is in the hole.
"""

from __future__ import annotations

import json
import math
import tarfile
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from scvc_lightning.cameras import CameraParams
from scvc_lightning.data.schema import META_JSON, SPLIT_HELDOUT, SPLIT_TRAIN
from scvc_lightning.errors import SCVCError
from scvc_lightning.protocol.carve import CarveSpec

KEY_FIELDS = ("key", "id", "row_id", "pair_id")  # the first present names a row in reports
CAMERA_COLUMNS = ("camera_perturbed", "camera_nominal")
SPLITS = (SPLIT_TRAIN, SPLIT_HELDOUT)
INDEX_JSON = "index.json"


class ManifestError(SCVCError, ValueError):
    """A manifest or shard directory the guard cannot certify (malformed row, unknown split, missing file)."""


@dataclass(frozen=True)
class Violation:
    """One held-out (or untrained) camera value in a training row."""

    key: str
    column: str  # "camera_perturbed" or "camera_nominal"
    field: str
    value: float
    axis: str
    region: str  # held-out region name, or "outside_train"

    def __str__(self) -> str:
        return (f"{self.key}: {self.column}.{self.field} = {self.value:g} is not trained "
                f"(axis {self.axis}, region {self.region})")


@dataclass
class LeakReport:
    """What the guard read and what it found."""

    num_rows: int = 0
    num_train: int = 0
    num_train_rollout: int = 0  # training rows with camera_perturbed null: counted, no perturbed camera to check
    num_heldout: int = 0
    violations: list[Violation] = field(default_factory=list)
    coverage: dict[str, int] = field(default_factory=dict)  # training perturbed cameras per carve coverage band

    @property
    def ok(self) -> bool:
        return not self.violations

    @property
    def offending_keys(self) -> list[str]:
        return list(dict.fromkeys(v.key for v in self.violations))


class LeakError(SCVCError, AssertionError):
    """Held-out camera values in training rows; ``violations`` lists each with its row key, field and region."""

    def __init__(self, violations: list[Violation]):
        self.violations = violations
        keys = list(dict.fromkeys(v.key for v in violations))
        lines = "\n".join(f"  {v}" for v in violations[:50])
        more = f"\n  ... and {len(violations) - 50} more" if len(violations) > 50 else ""
        super().__init__(f"{len(violations)} held-out camera value(s) in {len(keys)} training row(s):\n{lines}{more}")


def row_key(row: Mapping[str, Any], index: int) -> str:
    for name in KEY_FIELDS:
        if row.get(name) is not None:
            return str(row[name])
    return f"row {index}"


def scan_rows(carve: CarveSpec, rows: Iterable[Mapping[str, Any]]) -> LeakReport:
    """Check every training row; raises :class:`ManifestError` on a row the guard cannot read."""
    report = LeakReport(coverage={band.name: 0 for band in carve.coverage})
    bands = [(band.name, carve.axis(band.axis), band.range) for band in carve.coverage]
    nominal_checked: dict[tuple, list] = {}  # the nominal camera repeats on every row: check each distinct one once
    for index, row in enumerate(rows):
        report.num_rows += 1
        key = row_key(row, index)
        split = row.get("split")
        if split not in SPLITS:
            raise ManifestError(f"{key}: split must be one of {SPLITS}, got {split!r}; the guard cannot tell "
                                "whether this row is training data")
        if split != SPLIT_TRAIN:
            report.num_heldout += 1
            continue
        report.num_train += 1
        if "camera_perturbed" not in row:
            raise ManifestError(f"{key}: training row has no 'camera_perturbed' (use null for a rollout row)")
        if row["camera_perturbed"] is None:
            report.num_train_rollout += 1
        for column in CAMERA_COLUMNS:
            if row.get(column) is None:
                continue
            if column == "camera_nominal":
                cache_key = tuple(row[column]) if isinstance(row[column], (list, tuple)) else None
                if cache_key not in nominal_checked:
                    nominal_checked[cache_key] = carve.untrained_fields(_camera(row[column], key, column))
                bad_fields = nominal_checked[cache_key]
            else:
                camera = _camera(row[column], key, column)
                bad_fields = carve.untrained_fields(camera)
                for name, axis, band in bands:
                    report.coverage[name] += band.contains(axis.value(camera))
            for bad in bad_fields:
                report.violations.append(Violation(key, column, bad.field, bad.value, bad.axis, bad.region))
    return report


def check_rows(carve: CarveSpec, rows: Iterable[Mapping[str, Any]]) -> list[Violation]:
    """Every held-out / untrained camera value in the training rows (empty when clean)."""
    return scan_rows(carve, rows).violations


def assert_no_leak(carve: CarveSpec, rows: Iterable[Mapping[str, Any]]) -> LeakReport:
    """Raise :class:`LeakError` listing the offending rows, else return the report."""
    report = scan_rows(carve, rows)
    if report.violations:
        raise LeakError(report.violations)
    return report


def _camera(value: Any, key: str, column: str) -> CameraParams:
    if not isinstance(value, (list, tuple)) or len(value) != 5:
        raise ManifestError(f"{key}: {column} must be 5 numbers [azimuth, elevation, scale, endpoint_yaw, "
                            f"endpoint_pitch], got {value!r}")
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
        raise ManifestError(f"{key}: {column} must hold finite numbers, got {value!r}")
    try:
        return CameraParams.from_sequence(value)
    except ValueError as err:
        raise ManifestError(f"{key}: {column}: {err}") from err


# -- sources -------------------------------------------------------------------------------------------------------
def read_manifest(path: str | Path) -> Iterator[dict[str, Any]]:
    """Rows of a pair-manifest JSONL; a row without a key field gets ``key = "<file>:<line>"``."""
    path = Path(path)
    with path.open() as fh:
        for lineno, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as err:
                raise ManifestError(f"{path.name}:{lineno}: not valid JSON ({err})") from err
            if not isinstance(row, dict):
                raise ManifestError(f"{path.name}:{lineno}: a manifest row is a JSON object, got {row!r}")
            if not any(row.get(k) is not None for k in KEY_FIELDS):
                row["key"] = f"{path.name}:{lineno}"
            yield row


def read_shard_rows(shard_dir: str | Path) -> Iterator[dict[str, Any]]:
    """``meta.json`` of every sample of the TRAINING shards listed in ``index.json`` (other members are not read).

    Held-out shards are not opened. A train shard must yield as many samples as its index entry's
    ``num_samples`` (a corrupted tar header silently ends a shard, which would hide rows from the guard), and
    each sample's own ``split`` must agree with its shard's.
    """
    shard_dir = Path(shard_dir)
    index_path = shard_dir / INDEX_JSON
    if not index_path.is_file():
        raise ManifestError(f"{shard_dir}: no {INDEX_JSON}; pass a shards directory written by `scvc render` or a "
                            "pair-manifest .jsonl")
    try:
        index = json.loads(index_path.read_text())
    except json.JSONDecodeError as err:
        raise ManifestError(f"{index_path}: not valid JSON ({err})") from err
    entries = index.get("shards") if isinstance(index, dict) else index
    if not isinstance(entries, list):
        raise ManifestError(f"{index_path}: expected a 'shards' list of entries with name and split")
    for entry in entries:
        if not isinstance(entry, dict) or "name" not in entry or entry.get("split") not in SPLITS:
            raise ManifestError(f"{index_path}: shard entry {entry!r} needs a name and a split in {SPLITS}")
        if entry["split"] != SPLIT_TRAIN:
            continue
        shard = shard_dir / entry["name"]
        if not shard.is_file():
            raise ManifestError(f"{shard}: listed in {INDEX_JSON} but missing")
        num_read = 0
        suffix = "." + META_JSON
        try:
            with tarfile.open(shard) as tar:
                for member in tar:
                    if not (member.isfile() and member.name.endswith(suffix)):
                        continue
                    key = member.name[: -len(suffix)]
                    meta = json.loads(tar.extractfile(member).read())
                    if not isinstance(meta, dict):
                        raise ManifestError(f"{shard.name}:{key}: meta.json is not a JSON object")
                    if meta.get("split", SPLIT_TRAIN) != SPLIT_TRAIN:
                        raise ManifestError(f"{shard.name}:{key}: meta.json says split {meta.get('split')!r} but "
                                            "the sample sits in a train shard")
                    num_read += 1
                    yield {**meta, "key": f"{entry['name']}:{key}", "split": SPLIT_TRAIN}
        except (tarfile.TarError, json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ManifestError(f"{shard}: cannot read ({err}); the guard cannot certify this shard") from err
        expected = entry.get("num_samples")
        if expected is not None and expected != num_read:
            raise ManifestError(f"{shard}: {INDEX_JSON} lists {expected} samples but {num_read} meta.json were "
                                "read; the shard is damaged and its rows cannot be certified")


def read_rows(path: str | Path) -> Iterator[dict[str, Any]]:
    """A shards directory (with ``index.json``) or a pair-manifest JSONL file."""
    path = Path(path)
    if path.is_dir():
        return read_shard_rows(path)
    if path.is_file():
        return read_manifest(path)
    raise ManifestError(f"{str(path)!r} does not exist; pass a pair-manifest .jsonl or a shards directory")
