"""Training and held-out camera samplers for same-state pairs (paper Sec. V, "Carving and the sparse-axis flip").

Training cameras follow the official marginal (:mod:`scvc_lightning.protocol.marginal`), then the carve removes
the held-out regions:

1. draw a family with the official family proportions, then one official value tuple of that family with its
   official frequency;
2. dense axes (trained on bands: azimuth, scale): add uniform jitter in ``[-jitter, +jitter]`` so the density
   is continuous at the benchmark's 1-degree / 1-percent grid, and REJECT the draw if any value is held out or
   outside the trained range, redrawing within the same family (so family proportions stay official and the
   surviving density is the official one restricted to the trained bands and renormalised);
3. sparse axes (trained at a few values: endpoint, elevation) are flipped, not rejected: an official value is
   replaced by the nearest trained non-nominal value of the same sign (ties drawn uniformly), e.g. endpoint
   4 -> 3 or 5, 10 -> 7, elevation 15 -> 8 under the default carve.

Two options narrow the training cameras further without changing the carve (so the leak guard and the evaluation
buckets stay the paper's): ``families`` keeps only the named perturbation families (their official proportions
renormalised), and ``max_offset`` rejects a draw whose value of a field lies farther than the given amount from
the nominal camera (e.g. ``{"azimuth": 15}`` keeps |azimuth| <= 15 degrees). Both default to no restriction, and
then the draws are the same as without them.

Everything is drawn from one ``numpy.random.default_rng(seed)``, so a seed fixes the list.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from scvc_lightning.cameras import NOMINAL, CameraParams
from scvc_lightning.data.schema import CAMERA_FIELDS
from scvc_lightning.protocol.carve import IN_DIST, OUTSIDE_TRAIN, CarveSpec
from scvc_lightning.protocol.marginal import (FamilyMarginal, MarginalError, OfficialMarginal, describe_source,
                                              fit_marginal)
from scvc_lightning.protocol.tasks import CameraTask, load_official_tasks

MAX_REJECTIONS = 10_000  # consecutive rejected draws before a family is declared to have no trained mass

Official = OfficialMarginal | str | Path | Sequence[CameraTask] | None


def resolve_marginal(carve: CarveSpec, official: Official = None) -> OfficialMarginal:
    """``None``: the shipped marginal; a ``.yaml``/``.yml`` path: a saved marginal; another path: a task list
    (classification JSON or names) to fit; a sequence of :class:`CameraTask`: fitted directly."""
    if official is None:
        return OfficialMarginal.default()
    if isinstance(official, OfficialMarginal):
        return official
    if isinstance(official, (str, Path)):
        path = Path(official)
        if path.suffix.lower() in (".yaml", ".yml"):
            return OfficialMarginal.load(path)
        parsed = load_official_tasks(path)
        if parsed.unparsed:
            listed = "\n".join(f"  {u.source}: {u.reason}" for u in parsed.unparsed)
            raise MarginalError(f"{path}: {len(parsed.unparsed)} camera task name(s) do not parse; fix the list "
                                f"or remove them:\n{listed}")
        return fit_marginal(carve, parsed.tasks, source=describe_source(path))
    return fit_marginal(carve, official)


def sample_training_cameras(
    carve: CarveSpec, num: int, seed: int, official: Official = None, jitter: float = 0.5,
    families: Sequence[str] | None = None, max_offset: Mapping[str, float] | None = None,
) -> list[CameraParams]:
    """``num`` trained cameras, official-marginal density with the held-out regions removed (module docstring).

    ``families``: draw only from these families of the marginal (e.g. ``["azimuth", "azimuth+elevation"]``).
    ``max_offset``: ``{field: d}``, reject draws with ``|value - nominal| > d`` (degrees or percent).
    """
    _check_count(num, seed)
    if not (isinstance(jitter, (int, float)) and math.isfinite(jitter) and jitter >= 0):
        raise ValueError(f"jitter is a half-width in degrees / percent and must be >= 0, got {jitter!r}")
    limits = check_max_offset(max_offset)
    marginal = resolve_marginal(carve, official)
    rng = np.random.default_rng(seed)
    families = select_families(marginal, families)
    proportions = np.array([f.num_tasks for f in families], dtype=float)
    choice = rng.choice(len(families), size=num, p=proportions / proportions.sum())
    flips: dict[tuple[str, float], tuple[float, ...]] = {}
    cumulative = [np.cumsum([c for _, c in f.counts]) / f.num_tasks for f in families]
    return [_draw_trained(carve, families[i], cumulative[i], rng, jitter, flips, limits) for i in choice]


def select_families(marginal: OfficialMarginal, names: Sequence[str] | None) -> tuple[FamilyMarginal, ...]:
    """The marginal's families named in ``names`` (all of them for ``None``), in the marginal's order."""
    if names is None:
        return marginal.families
    if isinstance(names, str) or not names:
        raise MarginalError(f"families must be a non-empty list of family names, got {names!r}; the marginal's "
                            f"families are {[f.name for f in marginal.families]}")
    known = {f.name for f in marginal.families}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise MarginalError(f"families {unknown} are not in the official marginal; its families are "
                            f"{[f.name for f in marginal.families]}")
    return tuple(f for f in marginal.families if f.name in set(names))


def check_max_offset(max_offset: Mapping[str, float] | None) -> dict[str, float]:
    """``max_offset`` validated: camera field names mapped to finite offsets >= 0."""
    if max_offset is None:
        return {}
    if not isinstance(max_offset, Mapping):
        raise ValueError(f"max_offset maps camera fields to the largest |value - nominal|, e.g. {{azimuth: 15}}; "
                         f"got {max_offset!r}")
    out = {}
    for name, limit in max_offset.items():
        if name not in CAMERA_FIELDS:
            raise ValueError(f"max_offset: {name!r} is not a camera field; use one of {list(CAMERA_FIELDS)}")
        if isinstance(limit, bool) or not isinstance(limit, (int, float)) or not math.isfinite(limit) or limit < 0:
            raise ValueError(f"max_offset.{name} must be a number >= 0 (degrees or percent), got {limit!r}")
        out[name] = float(limit)
    return out


def _draw_trained(carve: CarveSpec, family: FamilyMarginal, cumulative: np.ndarray, rng: np.random.Generator,
                  jitter: float, flips: dict[tuple[str, float], tuple[float, ...]],
                  limits: Mapping[str, float]) -> CameraParams:
    """One trained camera of ``family``; ``cumulative`` is the family's cumulative tuple distribution."""
    for _ in range(MAX_REJECTIONS):
        row = min(int(np.searchsorted(cumulative, rng.random(), side="right")), len(family.counts) - 1)
        values = family.counts[row][0]
        drawn = []
        for field, x in zip(family.fields, values):
            axis = carve.axis_of_field(field)
            if axis.is_sparse:
                options = flips.get((field, x))
                if options is None:
                    options = flips[(field, x)] = _flip_options(carve, field, x)
                drawn.append(options[0] if len(options) == 1 else float(options[rng.integers(len(options))]))
            else:
                drawn.append(x + float(rng.uniform(-jitter, jitter)) if jitter > 0 else x)
        # Fields outside the family stay nominal, which the carve validates as trained.
        if all(carve.axis_of_field(f).is_trained(carve.axis_of_field(f).transform(f, x))
               for f, x in zip(family.fields, drawn)) and all(
                abs(x - getattr(NOMINAL, f)) <= limits[f] for f, x in zip(family.fields, drawn) if f in limits):
            return family.camera(tuple(drawn))
    limited = f" or beyond max_offset {dict(limits)}" if limits else ""
    raise MarginalError(f"family {family.name!r}: {MAX_REJECTIONS} consecutive draws all fell in held-out regions"
                        f"{limited}; the carve leaves this family no trained mass (leave the family out with "
                        "families, or widen max_offset)")


def _flip_options(carve: CarveSpec, field: str, x: float) -> tuple[float, ...]:
    """Trained values replacing an official sparse-axis value: itself if trained, else its nearest trained values
    of the same sign (the Sec. V flip)."""
    axis = carve.axis_of_field(field)
    t = axis.transform(field, x)
    if axis.is_trained(t):
        return (x,)
    sign = math.copysign(1.0, x)
    if axis.magnitude:
        candidates = [sign * m for m in axis.trained_points()]
    else:
        candidates = [p for p in axis.trained_points() if math.copysign(1.0, p) == sign]
    if not candidates:
        raise MarginalError(f"axes.{axis.name}: official {field} {x:g} has no trained value of the same sign to flip "
                            f"to; add one to axes.{axis.name}.train ({axis.train})")
    best = min(abs(c - x) for c in candidates)
    return tuple(c for c in candidates if abs(c - x) == best)


def sample_heldout_cameras(
    carve: CarveSpec, num: int, seed: int, official: Official = None,
    which: Literal["heldout", "all"] = "heldout",
) -> list[CameraParams]:
    """``num`` official cameras drawn with their official frequency, for held-out guard pairs.

    ``which="heldout"`` keeps only cameras the carve does not train; ``"all"`` draws from every official camera.
    """
    _check_count(num, seed)
    if which not in ("heldout", "all"):
        raise ValueError(f"which must be 'heldout' or 'all', got {which!r}")
    pool = [(cam, count) for cam, count in resolve_marginal(carve, official).cameras()
            if which == "all" or not carve.is_trained(cam)]
    if not pool:
        raise MarginalError("the official marginal has no held-out camera under this carve")
    weights = np.array([c for _, c in pool], dtype=float)
    idx = np.random.default_rng(seed).choice(len(pool), size=num, p=weights / weights.sum())
    return [pool[i][0] for i in idx]


def coverage_report(cameras: Iterable[CameraParams], carve: CarveSpec | None = None) -> dict[str, Any]:
    """Counts that show whether a camera list covers the trained envelope and stays out of held-out regions.

    ``coverage`` counts the carve's coverage bands (default: |azimuth| in [31, 62], the severe trained views that
    Sec. V requires to stay covered); ``num_untrained`` must be 0 for a training list.
    """
    carve = carve or CarveSpec.default()
    cameras = list(cameras)
    families: Counter = Counter()
    regions: dict[str, Counter] = {axis.name: Counter() for axis in carve.axes}
    bands: Counter = Counter({band.name: 0 for band in carve.coverage})
    num_untrained = 0
    lo = {f: math.inf for axis in carve.axes for f in axis.fields}
    hi = {f: -math.inf for f in lo}
    for cam in cameras:
        families[carve.family(cam)] += 1
        for axis in carve.axes:
            if axis.is_moved(cam):
                regions[axis.name][axis.region(cam) or OUTSIDE_TRAIN] += 1
        for band in carve.coverage:
            if band.range.contains(carve.axis(band.axis).value(cam)):
                bands[band.name] += 1
        num_untrained += not carve.is_trained(cam)
        for f in lo:
            v = getattr(cam, f)
            lo[f], hi[f] = min(lo[f], v), max(hi[f], v)
    return {
        "num_cameras": len(cameras),
        "num_untrained": num_untrained,
        "families": dict(families),
        "regions": {name: dict(c) for name, c in regions.items()},
        "coverage": {band.name: {"axis": band.axis, "range": str(band.range), "count": bands[band.name]}
                     for band in carve.coverage},
        "ranges": {f: [lo[f], hi[f]] for f in lo if cameras},
        "trained_regions_only": all(set(c) <= {IN_DIST} for c in regions.values()),
    }


def _check_count(num: int, seed: int) -> None:
    if not isinstance(num, (int, np.integer)) or isinstance(num, bool) or num < 0:
        raise ValueError(f"num is the number of cameras to draw and must be an integer >= 0, got {num!r}")
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
