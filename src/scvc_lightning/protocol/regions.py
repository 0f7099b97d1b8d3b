"""Subsets of the real line written in the notation of paper Sec. V: ``"[0, 62]"``, ``"(20, 30)"``, ``"{3, 5, 7}"``.

The carve is all about which end of an interval is open: the hole ``(20, 30)`` is open, so azimuth 20 and 30 are
trained and 21 ... 29 are held out. Writing intervals as strings keeps that visible in the YAML and makes an
unquoted YAML list (``[0, 62]``, which YAML reads as two numbers) a loud error instead of a silent point set.
Membership is exact: a guard has no business rounding a value into or out of a hole.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

from scvc_lightning.errors import SCVCError

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_INTERVAL_RE = re.compile(rf"^\s*([\[(])\s*({_NUMBER})\s*,\s*({_NUMBER})\s*([\])])\s*$")
_POINTS_RE = re.compile(rf"^\s*\{{\s*({_NUMBER}(?:\s*,\s*{_NUMBER})*)\s*\}}\s*$")


class RegionError(SCVCError, ValueError):
    """A region string that does not parse or is empty; the message names the field and the value."""


def format_number(value: float) -> str:
    """Integers without a trailing ``.0`` so that ``to_yaml`` writes ``[0, 62]`` as the paper does."""
    return str(int(value)) if float(value).is_integer() else repr(float(value))


@dataclass(frozen=True)
class Interval:
    """``lo .. hi`` with each end open or closed; ``[a, a]`` is the single point a."""

    lo: float
    hi: float
    lo_closed: bool
    hi_closed: bool

    def contains(self, x: float) -> bool:
        above = x >= self.lo if self.lo_closed else x > self.lo
        below = x <= self.hi if self.hi_closed else x < self.hi
        return above and below

    @property
    def length(self) -> float:
        return self.hi - self.lo

    def __str__(self) -> str:
        left = "[" if self.lo_closed else "("
        right = "]" if self.hi_closed else ")"
        return f"{left}{format_number(self.lo)}, {format_number(self.hi)}{right}"


@dataclass(frozen=True)
class PointSet:
    """A finite set of values, ``{3, 5, 7}``: the sparse axes of the benchmark."""

    values: tuple[float, ...]

    def contains(self, x: float) -> bool:
        return x in self.values

    def __str__(self) -> str:
        return "{" + ", ".join(format_number(v) for v in self.values) + "}"


Part = Interval | PointSet


@dataclass(frozen=True)
class Region:
    """A finite union of intervals and point sets."""

    parts: tuple[Part, ...]

    def contains(self, x: float) -> bool:
        for part in self.parts:  # a plain loop: the leak guard calls this millions of times
            if part.contains(x):
                return True
        return False

    @property
    def is_finite(self) -> bool:
        """True when the region is a set of points (a sparse axis) rather than bands of positive length."""
        return all(isinstance(p, PointSet) or p.length == 0 for p in self.parts)

    def points(self) -> tuple[float, ...]:
        """The values of a finite region in increasing order."""
        if not self.is_finite:
            raise RegionError(f"region {self} has bands of positive length; it has no finite list of points")
        values: set[float] = set()
        for part in self.parts:
            values.update(part.values if isinstance(part, PointSet) else (part.lo,))
        return tuple(sorted(values))

    def intersects(self, other: "Region") -> bool:
        return any(_parts_intersect(a, b) for a in self.parts for b in other.parts)

    def min_value(self) -> float:
        return min(p.lo if isinstance(p, Interval) else p.values[0] for p in self.parts)

    def to_yaml(self) -> str | list[str]:
        strings = [str(p) for p in self.parts]
        return strings[0] if len(strings) == 1 else strings

    def __str__(self) -> str:
        return " U ".join(str(p) for p in self.parts)


def _as_intervals(part: Part) -> tuple[Interval, ...]:
    if isinstance(part, Interval):
        return (part,)
    return tuple(Interval(v, v, True, True) for v in part.values)


def _parts_intersect(a: Part, b: Part) -> bool:
    for x in _as_intervals(a):
        for y in _as_intervals(b):
            lo, hi = max(x.lo, y.lo), min(x.hi, y.hi)
            if lo < hi:
                return True
            if lo == hi and x.contains(lo) and y.contains(lo):
                return True
    return False


def parse_part(text: str, where: str) -> Part:
    """Parse one ``"[a, b]"`` / ``"(a, b]"`` / ``"{a, b, c}"`` string; ``where`` names the YAML field for errors."""
    match = _INTERVAL_RE.match(text)
    if match:
        left, lo, hi, right = match.groups()
        part = Interval(float(lo), float(hi), left == "[", right == "]")
        if not (math.isfinite(part.lo) and math.isfinite(part.hi)):
            raise RegionError(f"{where}: {text!r} has a non-finite bound")
        if part.lo > part.hi or (part.lo == part.hi and not (part.lo_closed and part.hi_closed)):
            raise RegionError(f"{where}: {text!r} is empty; write bounds as low, high, e.g. '(20, 30)'")
        return part
    match = _POINTS_RE.match(text)
    if match:
        values = tuple(float(v) for v in match.group(1).split(","))
        if len(set(values)) != len(values):
            raise RegionError(f"{where}: {text!r} lists a value twice")
        return PointSet(tuple(sorted(values)))
    raise RegionError(
        f"{where}: cannot parse {text!r}; write an interval as a quoted string '[0, 62]', '(20, 30)', '(62, 75]' "
        "or a set of values as '{3, 5, 7}'"
    )


def parse_region(value: Any, where: str) -> Region:
    """A region from YAML: one notation string, or a list of them for a union."""
    if isinstance(value, str):
        items = [value]
    elif isinstance(value, (list, tuple)) and value and all(isinstance(v, str) for v in value):
        items = list(value)
    else:
        raise RegionError(
            f"{where}: expected a quoted region string such as '[0, 62]' or '{{3, 5, 7}}' (or a list of them), "
            f"got {value!r}; note that YAML reads an unquoted [0, 62] as the two numbers 0 and 62"
        )
    return Region(tuple(parse_part(item, f"{where}[{i}]" if len(items) > 1 else where) for i, item in
                        enumerate(items)))
