"""The experiment YAML as typed, frozen sections, each validated when the YAML is read.

One section per top-level key (``configs/experiment/grid_lift.yaml`` documents every key; ``docs/experiment.md``
lists them): the training ``data`` sources, the ``reference`` the arms start from, the ``arms``' training
settings, the ``grid`` of seeds x lambdas x recipe variants, the ``eval`` suites, the ``endpoints`` fixed before
anything runs, the ``stats`` of the report and the ``executor``. Paths in the YAML are relative to it; here they
are absolute. A section refuses a bad value in ``__post_init__``, so a section built in code (or changed with
:func:`dataclasses.replace`) is held to the same rules as one read from YAML; every message names the key, the
value and the fix.

Checks that need more than one section (the fits of a variant differ in lambda and seed only, the suites are
valid evaluations, the endpoints are buckets) run in :func:`scvc_lightning.experiment.load.load_experiment`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Union

import yaml

from scvc_lightning.errors import SCVCError
from scvc_lightning.executor import EXECUTORS

SUITES = ("nominal", "buckets")  # the nominal camera alone; the carve buckets
MIN_SEEDS = 3  # a claim about the method needs at least this many training seeds per arm (paper Sec. V-C)
TOP_LEVEL_KEYS = ("data", "reference", "arms", "grid", "eval", "endpoints", "stats", "executor")


class ExperimentError(SCVCError, ValueError):
    """An experiment config or run directory that cannot be used; the message names the problem and the fix."""


# ---- value checks (shared by the sections) ----------------------------------------------------------------------


def _int(where: str, value: Any, minimum: int = 1) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ExperimentError(f"{where} must be an integer >= {minimum}, got {value!r}")
    return value


def _optional_int(where: str, value: Any, minimum: int = 1) -> int | None:
    return None if value is None else _int(where, value, minimum)


def _number(where: str, value: Any) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise ExperimentError(f"{where} must be a finite number, got {value!r}")
    return float(value)


def _mapping(where: str, value: Any) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ExperimentError(f"{where} must be a mapping, got {value!r}")
    return dict(value)


def _keys(where: str, data: Mapping[str, Any], allowed: tuple[str, ...] | set[str]) -> None:
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise ExperimentError(f"{where}: unknown key(s) {unknown}; the keys are {sorted(allowed)}")


def _path(root: Path, value: Any, where: str, *, must_exist: bool = True, kind: str = "file") -> Path:
    if not isinstance(value, (str, Path)):
        raise ExperimentError(f"{where}: expected a path, got {value!r}")
    path = Path(value) if Path(value).is_absolute() else (root / value).resolve()
    if must_exist and not (path.is_file() if kind == "file" else path.is_dir()):
        raise ExperimentError(f"{where}: no {kind} at {path}; paths in an experiment YAML are relative to the YAML")
    return path


def _paths(root: Path, value: Any, where: str) -> tuple[Path, ...]:
    values = [] if value is None else [value] if isinstance(value, str) else value
    if not isinstance(values, list):
        raise ExperimentError(f"{where}: expected a path or a list of paths, got {value!r}")
    return tuple(_path(root, v, where) for v in values)


def _names(where: str, value: Any) -> tuple[str, ...]:
    values = [value] if isinstance(value, str) else value
    if not isinstance(values, (list, tuple)) or not all(isinstance(v, str) and v for v in values):
        raise ExperimentError(f"{where} must be a list of names, got {value!r}")
    return tuple(values)


# ---- data ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ShardSource:
    """``data.<name>: {shards: DIR}``: pair shards rendered elsewhere, adopted after the leak guard reruns."""

    shards: Path

    kind = "adopt_shards"

    def to_settings(self) -> dict[str, Any]:
        return {"shards": str(self.shards)}


@dataclass(frozen=True)
class RenderSource:
    """``data.<name>: {render: YAML, settings: {...}, workers: N}``: shards rendered here by ``scvc render``.

    settings: deep-merged into the render YAML (e.g. fewer episodes); workers: render processes."""

    render: Path
    settings: Mapping[str, Any] = field(default_factory=dict)
    workers: int = 1

    kind = "render"

    def __post_init__(self) -> None:
        _int("data.<name>.workers", self.workers)

    def to_settings(self) -> dict[str, Any]:
        return {"render": str(self.render), "settings": dict(self.settings), "workers": self.workers}


DataSource = Union[ShardSource, RenderSource]


def _data_source(root: Path, name: str, spec: Any) -> DataSource:
    where = f"data.{name}"
    spec = _mapping(where, spec)
    _keys(where, spec, {"shards", "render", "settings", "workers"})
    if ("shards" in spec) == ("render" in spec):
        raise ExperimentError(f"{where}: give either shards (adopt rendered shards) or render (a render YAML to "
                              "render them)")
    if "shards" in spec:
        if set(spec) != {"shards"}:
            raise ExperimentError(f"{where}: settings and workers belong to a render source; adopted shards take "
                                  "shards only")
        return ShardSource(_path(root, spec["shards"], f"{where}.shards", must_exist=False))
    return RenderSource(_path(root, spec["render"], f"{where}.render"), _mapping(f"{where}.settings",
                                                                                 spec.get("settings")),
                        _int(f"{where}.workers", spec.get("workers", 1)))


# ---- reference ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AdoptedReference:
    """``reference: {init: CKPT}``: a single-view reference checkpoint trained elsewhere."""

    init: Path

    kind = "adopt_reference"


@dataclass(frozen=True)
class FittedReference:
    """``reference: {overlays: [...], steps: N, data: <name>, batch_size: N}``: the reference fitted here first,
    single view, from ``arms.base`` and ``overlays`` on data source ``data``; ``batch_size`` (rows) defaults to
    the arms' (pairs)."""

    overlays: tuple[Path, ...]
    steps: int
    data: str
    batch_size: int | None = None

    kind = "fit"

    def __post_init__(self) -> None:
        _int("reference.steps", self.steps)
        _optional_int("reference.batch_size", self.batch_size)


Reference = Union[AdoptedReference, FittedReference]


def _reference(root: Path, spec: Any, data: Mapping[str, DataSource]) -> Reference:
    spec = _mapping("reference", spec)
    _keys("reference", spec, {"init", "overlays", "steps", "data", "batch_size"})
    if "init" in spec:
        if set(spec) != {"init"}:
            raise ExperimentError(f"reference: init adopts a checkpoint as is; remove {sorted(set(spec) - {'init'})}"
                                  " or remove init to fit the reference here")
        return AdoptedReference(_path(root, spec["init"], "reference.init"))
    if "steps" not in spec:
        raise ExperimentError("reference: give init (a single-view reference checkpoint) or overlays and steps "
                              "(fit it here as the first job)")
    source = spec.get("data", next(iter(data)))
    if source not in data:
        raise ExperimentError(f"reference.data: {source!r} is not one of data {sorted(data)}")
    return FittedReference(_paths(root, spec.get("overlays"), "reference.overlays"), spec["steps"], source,
                           spec.get("batch_size"))


# ---- arms ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ArmSettings:
    """``arms``: what every arm fit shares.

    base: the fit config every arm starts from (``scvc fit --config base [--config overlay ...]``).
    steps: optimizer steps of each fit; checkpoints: the steps whose checkpoints are evaluated (multiples of
    checkpoint_every, at most steps; default [steps]).
    batch_size (pairs), val_every (steps between validations), limit_val_batches, guard_max_batches (held-out
    batches of the covariant guard; None: all), ema_decay, num_workers (loader processes), threads (torch threads
    of each job: two jobs side by side on two cores take one each).
    """

    base: Path
    steps: int
    checkpoints: tuple[int, ...]
    checkpoint_every: int
    batch_size: int = 16
    val_every: int = 250
    limit_val_batches: int | float | None = None
    guard_max_batches: int | None = None
    ema_decay: float = 0.999
    num_workers: int = 0
    threads: int = 1

    def __post_init__(self) -> None:
        _int("arms.steps", self.steps)
        _int("arms.checkpoint_every", self.checkpoint_every)
        if not self.checkpoints or list(self.checkpoints) != sorted(set(self.checkpoints)):
            raise ExperimentError(f"arms.checkpoints must be distinct steps in increasing order, got "
                                  f"{list(self.checkpoints)}")
        for step in self.checkpoints:
            _int("arms.checkpoints[]", step)
        if any(s % self.checkpoint_every or s > self.steps for s in self.checkpoints):
            raise ExperimentError(f"arms.checkpoints {list(self.checkpoints)} must be multiples of checkpoint_every="
                                  f"{self.checkpoint_every} and at most arms.steps={self.steps}")
        for name in ("batch_size", "val_every", "threads"):
            _int(f"arms.{name}", getattr(self, name))
        _int("arms.num_workers", self.num_workers, 0)
        _optional_int("arms.guard_max_batches", self.guard_max_batches)
        limit = self.limit_val_batches
        if limit is not None and not (isinstance(limit, int) and not isinstance(limit, bool) and limit >= 1) and \
                not (isinstance(limit, float) and 0.0 < limit <= 1.0):
            raise ExperimentError(f"arms.limit_val_batches must be null, a number of batches >= 1 or a fraction in "
                                  f"(0, 1], got {limit!r}")
        if not 0.0 <= _number("arms.ema_decay", self.ema_decay) < 1.0:
            raise ExperimentError(f"arms.ema_decay must be in [0, 1), got {self.ema_decay!r}")


def _arms(root: Path, spec: Any) -> ArmSettings:
    spec = _mapping("arms", spec)
    optional = ("batch_size", "val_every", "limit_val_batches", "guard_max_batches", "ema_decay", "num_workers",
                "threads")
    _keys("arms", spec, {"base", "steps", "checkpoints", "checkpoint_every", *optional})
    steps = _int("arms.steps", spec.get("steps"))
    checkpoints = spec.get("checkpoints") or [steps]
    if not isinstance(checkpoints, list):
        raise ExperimentError(f"arms.checkpoints must be a list of steps, got {checkpoints!r}")
    checkpoints = tuple(sorted({_int("arms.checkpoints[]", s) for s in checkpoints}))
    every = spec.get("checkpoint_every", checkpoints[0])
    return ArmSettings(_path(root, spec.get("base"), "arms.base"), steps, checkpoints, every,
                       **{k: spec[k] for k in optional if k in spec})


# ---- grid ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Variant:
    """``grid.variants.<name>``: a recipe, the base fit config with ``overlays``, trained at each of ``lambdas``
    (0 is the variant's control) on data source ``data``."""

    overlays: tuple[Path, ...]
    lambdas: tuple[float, ...]
    data: str

    def __post_init__(self) -> None:
        if 0.0 not in self.lambdas or len(self.lambdas) < 2 or len(set(self.lambdas)) != len(self.lambdas):
            raise ExperimentError(f"grid.variants.<name>.lambdas must list the control 0 and at least one other "
                                  f"value, each once; got {list(self.lambdas)}")
        if any(lam < 0 for lam in self.lambdas):
            raise ExperimentError(f"grid.variants.<name>.lambdas must be >= 0, got {list(self.lambdas)}")


@dataclass(frozen=True)
class Grid:
    """``grid``: the training ``seeds`` (at least :data:`MIN_SEEDS`), the recipe ``variants``, and ``aa_seeds``:
    as many more control seeds of the first variant for the A/A comparison (seed i against aa seed i)."""

    seeds: tuple[int, ...]
    variants: Mapping[str, Variant]
    aa_seeds: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        for seed in (*self.seeds, *self.aa_seeds):
            _int("grid.seeds[] and grid.aa_seeds[]", seed, 0)
        if len(set(self.seeds)) < MIN_SEEDS or len(set(self.seeds)) != len(self.seeds):
            raise ExperimentError(f"grid.seeds: a claim about the method needs at least {MIN_SEEDS} training seeds, "
                                  f"distinct, per arm; got {list(self.seeds)}")
        if set(self.aa_seeds) & set(self.seeds) or len(set(self.aa_seeds)) != len(self.aa_seeds) or (
                self.aa_seeds and len(self.aa_seeds) != len(self.seeds)):
            raise ExperimentError("grid.aa_seeds: as many extra control seeds as grid.seeds, distinct and none of "
                                  f"them in grid.seeds (the A/A comparison pairs seed i with aa seed i); got "
                                  f"{list(self.aa_seeds)} against {list(self.seeds)}")
        if not self.variants:
            raise ExperimentError("grid.variants is empty; name at least one recipe (overlays: [] is the base alone)")


def _grid(root: Path, spec: Any, data: Mapping[str, DataSource]) -> Grid:
    spec = _mapping("grid", spec)
    _keys("grid", spec, {"seeds", "aa_seeds", "variants"})
    variants = {}
    for name, vspec in _mapping("grid.variants", spec.get("variants")).items():
        where = f"grid.variants.{name}"
        vspec = _mapping(where, vspec)
        _keys(where, vspec, {"overlays", "lambdas", "data"})
        lambdas = vspec.get("lambdas") or []
        if not isinstance(lambdas, list):
            raise ExperimentError(f"{where}.lambdas must be a list, got {lambdas!r}")
        source = vspec.get("data", next(iter(data)))
        if source not in data:
            raise ExperimentError(f"{where}.data: {source!r} is not one of data {sorted(data)}")
        try:
            variants[name] = Variant(_paths(root, vspec.get("overlays"), f"{where}.overlays"),
                                     tuple(sorted(_number(f"{where}.lambdas[]", x) for x in lambdas)), source)
        except ExperimentError as exc:
            raise ExperimentError(str(exc).replace("grid.variants.<name>", where)) from None
    seeds, aa_seeds = spec.get("seeds") or [], spec.get("aa_seeds") or []
    if not isinstance(seeds, list) or not isinstance(aa_seeds, list):
        raise ExperimentError(f"grid.seeds and grid.aa_seeds must be lists, got {seeds!r} and {aa_seeds!r}")
    return Grid(tuple(seeds), variants, tuple(aa_seeds))


# ---- eval ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EvalSettings:
    """``eval``: the ``scvc eval`` config ``base`` and the ``settings`` merged over it for every evaluation;
    ``suites`` drawn from :data:`SUITES` (``nominal``: the nominal camera with ``nominal_trials`` trials;
    ``buckets``: the listed or all carve buckets); ``parts``: evaluation parts per checkpoint and suite (a job
    array, then a merge job); ``seed``: the evaluation's base seed (initial states), the same in every arm."""

    base: Path
    suites: tuple[str, ...] = SUITES
    nominal_trials: int = 30
    settings: Mapping[str, Any] = field(default_factory=dict)
    parts: int = 1
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.suites or not set(self.suites) <= set(SUITES) or len(set(self.suites)) != len(self.suites):
            raise ExperimentError(f"eval.suites must be drawn from {SUITES}, each once, got {list(self.suites)}")
        _int("eval.nominal_trials", self.nominal_trials)
        _int("eval.parts", self.parts)
        _int("eval.seed", self.seed, 0)
        if "workers" in self.settings:
            raise ExperimentError("eval.settings.workers: one process per job (the executor runs jobs side by side); "
                                  "remove it")
        if "seed" in self.settings:
            raise ExperimentError("eval.settings.seed: the evaluation seed is eval.seed; move it there")


def _eval(root: Path, spec: Any) -> EvalSettings:
    spec = _mapping("eval", spec)
    _keys("eval", spec, {"base", "suites", "nominal_trials", "settings", "parts", "seed"})
    return EvalSettings(_path(root, spec.get("base"), "eval.base"),
                        _names("eval.suites", spec.get("suites", list(SUITES))),
                        spec.get("nominal_trials", 30), _mapping("eval.settings", spec.get("settings")),
                        spec.get("parts", 1), spec.get("seed", 0))


# ---- endpoints, stats, executor -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Interaction:
    """``endpoints.interactions.<axis>``: the held-out bucket and the in-distribution bucket it is contrasted with."""

    held_out: str
    in_dist: str


@dataclass(frozen=True)
class Endpoints:
    """``endpoints``: fixed before anything is evaluated and reported whatever they show: the ``primary`` buckets
    and, per axis, the interaction contrast (held-out difference minus in-distribution difference)."""

    primary: tuple[str, ...]
    interactions: Mapping[str, Interaction] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.primary:
            raise ExperimentError("endpoints.primary: fix the primary endpoints before anything runs (the paper's: "
                                  "[c2_azimuth/interp, c2_azimuth/extrap])")

    def buckets(self) -> set[str]:
        """Every bucket the endpoints name."""
        return {*self.primary, *(b for c in self.interactions.values() for b in (c.held_out, c.in_dist))}


def _endpoints(spec: Any) -> Endpoints:
    spec = _mapping("endpoints", spec)
    _keys("endpoints", spec, {"primary", "interactions"})
    interactions = {}
    for axis, ispec in _mapping("endpoints.interactions", spec.get("interactions")).items():
        ispec = _mapping(f"endpoints.interactions.{axis}", ispec)
        if set(ispec) != {"held_out", "in_dist"} or not all(isinstance(v, str) for v in ispec.values()):
            raise ExperimentError(f"endpoints.interactions.{axis}: give held_out and in_dist buckets, got {ispec}")
        interactions[axis] = Interaction(ispec["held_out"], ispec["in_dist"])
    return Endpoints(_names("endpoints.primary", spec.get("primary") or []), interactions)


@dataclass(frozen=True)
class StatsSettings:
    """``stats``: bootstrap ``resamples``, their ``seed`` and the intervals' ``confidence``."""

    resamples: int = 10_000
    seed: int = 0
    confidence: float = 0.95

    def __post_init__(self) -> None:
        _int("stats.resamples", self.resamples, 100)
        _int("stats.seed", self.seed, 0)
        if not 0.0 < _number("stats.confidence", self.confidence) < 1.0:
            raise ExperimentError(f"stats.confidence must be in (0, 1), got {self.confidence!r}")


@dataclass(frozen=True)
class ExecutorSettings:
    """``executor``: submitit's ``kind`` of executor, at most ``max_parallel`` jobs at a time, each cut off after
    ``timeout_min``; ``slurm``: ``slurm_*`` parameters for ``submitit.AutoExecutor.update_parameters``."""

    kind: str = "local"
    max_parallel: int = 2
    timeout_min: float = 24 * 60
    slurm: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise ExperimentError(f"executor.kind must be one of {EXECUTORS}, got {self.kind!r}")
        _int("executor.max_parallel", self.max_parallel)
        if _number("executor.timeout_min", self.timeout_min) <= 0:
            raise ExperimentError(f"executor.timeout_min must be > 0, got {self.timeout_min!r}")


def _section(cls: type, where: str, spec: Any) -> Any:
    spec = _mapping(where, spec)
    _keys(where, spec, set(cls.__dataclass_fields__))
    return cls(**spec)


# ---- the whole config ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExperimentConfig:
    """A parsed experiment YAML (``path``); its paths are absolute."""

    path: Path
    data: Mapping[str, DataSource]
    reference: Reference
    arms: ArmSettings
    grid: Grid
    eval: EvalSettings
    endpoints: Endpoints
    stats: StatsSettings = StatsSettings()
    executor: ExecutorSettings = ExecutorSettings()

    def __post_init__(self) -> None:
        if not self.data:
            raise ExperimentError(f"{self.path}: data is empty; name at least one shard directory (data: {{default: "
                                  "{shards: ...}}})")
        if isinstance(self.reference, FittedReference) and self.reference.data not in self.data:
            raise ExperimentError(f"reference.data: {self.reference.data!r} is not one of data {sorted(self.data)}")
        for name, variant in self.grid.variants.items():
            if variant.data not in self.data:
                raise ExperimentError(f"grid.variants.{name}.data: {variant.data!r} is not one of data "
                                      f"{sorted(self.data)}")

    def to_dict(self) -> dict[str, Any]:
        """Everything that decides the experiment's results, as JSON (the report job's settings; the executor is
        left out: where jobs run changes no result)."""
        ref = self.reference
        return {
            "config": str(self.path),
            "data": {name: source.to_settings() for name, source in self.data.items()},
            "reference": ({"init": str(ref.init)} if isinstance(ref, AdoptedReference) else
                          {"overlays": [str(p) for p in ref.overlays], "steps": ref.steps, "data": ref.data,
                           "batch_size": ref.batch_size}),
            "arms": {**self.arms.__dict__, "base": str(self.arms.base), "checkpoints": list(self.arms.checkpoints)},
            "grid": {"seeds": list(self.grid.seeds), "aa_seeds": list(self.grid.aa_seeds),
                     "variants": {name: {"overlays": [str(p) for p in v.overlays], "lambdas": list(v.lambdas),
                                         "data": v.data} for name, v in self.grid.variants.items()}},
            "eval": {**self.eval.__dict__, "base": str(self.eval.base), "suites": list(self.eval.suites),
                     "settings": dict(self.eval.settings)},
            "endpoints": {"primary": list(self.endpoints.primary),
                          "interactions": {a: c.__dict__ for a, c in self.endpoints.interactions.items()}},
            "stats": dict(self.stats.__dict__),
        }


def parse_experiment(path: str | Path) -> ExperimentConfig:
    """Read and validate the sections of an experiment YAML (each section's own rules; see the module docstring)."""
    path = Path(path).resolve()
    if not path.is_file():
        raise ExperimentError(f"experiment config {str(path)!r} does not exist; the shipped ones are in "
                              "configs/experiment/")
    raw = yaml.safe_load(path.read_text()) or {}
    if not isinstance(raw, Mapping):
        raise ExperimentError(f"{path}: an experiment config is a YAML mapping")
    _keys(str(path), raw, TOP_LEVEL_KEYS)
    root = path.parent
    data = {str(name): _data_source(root, name, spec) for name, spec in _mapping("data", raw.get("data")).items()}
    if not data:
        raise ExperimentError(f"{path}: data is empty; name at least one shard directory (data: {{default: "
                              "{shards: ...}}})")
    return ExperimentConfig(path, data, _reference(root, raw.get("reference"), data), _arms(root, raw.get("arms")),
                            _grid(root, raw.get("grid"), data), _eval(root, raw.get("eval")),
                            _endpoints(raw.get("endpoints")), _section(StatsSettings, "stats", raw.get("stats")),
                            _section(ExecutorSettings, "executor", raw.get("executor")))
