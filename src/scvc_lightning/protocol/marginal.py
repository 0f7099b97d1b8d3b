"""The official benchmark's camera marginal, fitted from the task list (paper Sec. V: training pairs sample the
benchmark's axes "with density matched to the benchmark marginal").

The fit is the empirical distribution of the official cameras, kept per perturbation family (the moved axes, which
never mix on the official track): the family proportions, and per family the count of each value tuple of the
moved fields (the signed azimuth histogram, the scale histogram, the joint endpoint sign/magnitude patterns).
It is derived statistics, not task names, so a fitted marginal ships as
``scvc_lightning/protocol/official_marginal.yaml``, regenerated with::

    scvc protocol fit-marginal --tasks <LIBERO-Plus>/libero/libero/benchmark/task_classification.json \\
        --out src/scvc_lightning/protocol/official_marginal.yaml
"""

from __future__ import annotations

import hashlib
import importlib.resources
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from scvc_lightning.cameras import CameraParams
from scvc_lightning.errors import SCVCError
from scvc_lightning.protocol.carve import CarveSpec
from scvc_lightning.protocol.tasks import CameraTask

DEFAULT_MARGINAL_RESOURCE = "official_marginal.yaml"
FIT_COMMAND = "scvc protocol fit-marginal --tasks <task_classification.json> --out official_marginal.yaml"


class MarginalError(SCVCError, ValueError):
    """An invalid marginal file or fit; the message names the field and value."""


@dataclass(frozen=True)
class FamilyMarginal:
    """One family: the moved fields and the count of every official value tuple of those fields."""

    name: str  # moved axes joined by '+', as CarveSpec.family
    fields: tuple[str, ...]
    counts: tuple[tuple[tuple[float, ...], int], ...]  # ((values per field), number of official tasks), sorted

    @property
    def num_tasks(self) -> int:
        return sum(c for _, c in self.counts)

    def camera(self, values: tuple[float, ...]) -> CameraParams:
        return CameraParams(**dict(zip(self.fields, values)))


@dataclass(frozen=True)
class OfficialMarginal:
    families: tuple[FamilyMarginal, ...]
    source: str = ""  # what it was fitted from (file name and sha256)

    @property
    def num_tasks(self) -> int:
        return sum(f.num_tasks for f in self.families)

    def family(self, name: str) -> FamilyMarginal:
        for fam in self.families:
            if fam.name == name:
                return fam
        raise KeyError(f"marginal has no family {name!r}; families are {[f.name for f in self.families]}")

    def cameras(self) -> list[tuple[CameraParams, int]]:
        """Every distinct official camera with its task count."""
        return [(fam.camera(values), count) for fam in self.families for values, count in fam.counts]

    # -- persistence --------------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "num_tasks": self.num_tasks,
            "families": {
                fam.name: {
                    "fields": list(fam.fields),
                    "num_tasks": fam.num_tasks,
                    "counts": [[*_plain(values), count] for values, count in fam.counts],
                }
                for fam in self.families
            },
        }

    def to_yaml(self) -> str:
        header = (f"# The official LIBERO-Plus camera marginal (derived counts, no task names).\n"
                  f"# Regenerate: {FIT_COMMAND}\n"
                  f"# counts rows are [<value per field>..., <number of official tasks>].\n")
        return header + yaml.safe_dump(self.to_dict(), sort_keys=False, width=120, default_flow_style=None)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_yaml())

    @classmethod
    def from_dict(cls, data: Any, source: str = "<dict>") -> "OfficialMarginal":
        if not isinstance(data, dict) or not isinstance(data.get("families"), dict) or not data["families"]:
            raise MarginalError(f"{source}: expected a mapping with 'families: {{name: {{fields, counts}}}}'")
        families = []
        for name, fam in data["families"].items():
            where = f"{source}: families.{name}"
            if not isinstance(fam, dict) or not isinstance(fam.get("fields"), list) or not fam.get("counts"):
                raise MarginalError(f"{where}: expected {{fields: [...], counts: [[values..., count], ...]}}")
            fields = tuple(str(f) for f in fam["fields"])
            rows = []
            for i, row in enumerate(fam["counts"]):
                if not isinstance(row, list) or len(row) != len(fields) + 1:
                    raise MarginalError(f"{where}.counts[{i}]: expected {len(fields)} values and a count, got {row!r}")
                count = row[-1]
                if not isinstance(count, int) or count <= 0:
                    raise MarginalError(f"{where}.counts[{i}]: the count must be a positive integer, got {count!r}")
                rows.append((tuple(float(v) for v in row[:-1]), count))
            stated = fam.get("num_tasks")
            if stated is not None and stated != sum(c for _, c in rows):
                raise MarginalError(f"{where}.num_tasks: says {stated} but the counts sum to {sum(c for _, c in rows)}")
            families.append(FamilyMarginal(str(name), fields, tuple(sorted(rows))))
        return cls(tuple(families), str(data.get("source", "")))

    @classmethod
    def load(cls, path: str | Path) -> "OfficialMarginal":
        path = Path(path)
        if not path.is_file():
            raise MarginalError(f"marginal file {str(path)!r} does not exist; create it with: {FIT_COMMAND}")
        return cls.from_dict(yaml.safe_load(path.read_text()), source=str(path))

    @classmethod
    def default(cls) -> "OfficialMarginal":
        """The shipped marginal fitted from LIBERO-Plus task_classification.json (commit 4976dc3)."""
        text = importlib.resources.files("scvc_lightning.protocol").joinpath(DEFAULT_MARGINAL_RESOURCE).read_text()
        return cls.from_dict(yaml.safe_load(text), source=f"scvc_lightning.protocol/{DEFAULT_MARGINAL_RESOURCE}")


def fit_marginal(carve: CarveSpec, tasks: Iterable[CameraTask], source: str = "") -> OfficialMarginal:
    """Empirical per-family marginal of the official cameras (families = moved axes of ``carve``)."""
    per_family: dict[str, Counter] = {}
    fields_of: dict[str, tuple[str, ...]] = {}
    for task in tasks:
        moved = carve.moved_axes(task.camera)
        if not moved:
            raise MarginalError(f"task {task.name!r} has the nominal camera; a camera marginal is fitted from "
                                "perturbed tasks only")
        name = "+".join(moved)
        fields = tuple(f for axis in moved for f in carve.axis(axis).fields)
        fields_of[name] = fields
        per_family.setdefault(name, Counter())[tuple(getattr(task.camera, f) for f in fields)] += 1
    if not per_family:
        raise MarginalError("no tasks to fit a marginal from")
    order = [a.name for a in carve.axes]
    names = sorted(per_family, key=lambda n: [order.index(a) for a in n.split("+")])
    return OfficialMarginal(tuple(FamilyMarginal(n, fields_of[n], tuple(sorted(per_family[n].items())))
                                  for n in names), source)


def describe_source(path: str | Path) -> str:
    """``name (sha256 <first 16 hex>)`` of a task-list file, recorded in a fitted marginal."""
    path = Path(path)
    return f"{path.name} (sha256 {hashlib.sha256(path.read_bytes()).hexdigest()[:16]})"


def _plain(values: tuple[float, ...]) -> list[float | int]:
    return [int(v) if float(v).is_integer() else float(v) for v in values]
