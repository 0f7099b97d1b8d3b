"""The settings of a closed-loop evaluation (paper Sec. V-C) that every benchmark shares, and their checks.

:class:`EvalConfig` is the robosuite benchmark's config (``configs/eval.yaml``) and the base of every other
benchmark's: a benchmark's config subclasses it with its own fields only (``LiberoEvalConfig`` adds ``suites``,
``base_tasks``, ``tuples_per`` and ``num_wait_steps``) and names itself in ``benchmark``.
:func:`scvc_lightning.evaluation.driver.load_eval_config` picks the class from the ``benchmark`` key of a YAML.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, ClassVar, Mapping

import yaml

from scvc_lightning.cameras import NOMINAL_BUCKET
from scvc_lightning.data.conventions import ImageConvention, ImageConventionError
from scvc_lightning.errors import SCVCError
from scvc_lightning.evaluation.masking import FILLS, MASK_TARGETS, MaskSpec
from scvc_lightning.evaluation.policy import PROPRIO_LAYOUT_CHOICES as PROPRIO_LAYOUTS

# How episodes step their envs: "lean" is SimEnv.lean_step (robosuite's OSC_POSE step without its per-substep
# bookkeeping, the same MuJoCo state bit for bit, sim/lean_step.py); "robosuite" is robosuite's own env.step.
ENV_STEPS = ("lean", "robosuite")
INIT_STATES = ("shared", "per_cell")  # initial states shared by every camera of a task, or drawn per cell
ALL_BUCKETS = "all"  # ``buckets: all``: the nominal camera and every bucket of the carve spec
# keys added with Cosmos Policy's conventions (issue 26) and their defaults, which change nothing
CONVENTION_DEFAULTS: dict[str, Any] = {"text_cache": None, "image_orientation": None, "image_source_size": None,
                                       "jpeg_quality": None, "center_crop": None, "proprio_layout": "scvc"}


class EvalConfigError(SCVCError, ValueError):
    """A config value that cannot run; the message names the key, the value and the fix."""


class EvalPlanError(SCVCError, ValueError):
    """An evaluation that cannot be planned as asked; the message names the setting and the fix."""


@dataclass
class EvalConfig:
    """``configs/eval.yaml``. Defaults follow the paper's pre-registered primary comparison (Sec. V-C).

    benchmark: which benchmark runs the cells (``scvc_lightning.evaluation.driver.BENCHMARKS``); ``robosuite``
        (this class) or ``liberoplus`` (``LiberoEvalConfig``).
    tasks: robosuite tasks (``scvc_lightning.sim.env.TASKS``); a benchmark may give it its own meaning.
    buckets: ``nominal`` and/or bucket names of the carve spec, or ``all`` (nominal and every bucket); the paper's
        primary endpoints are ``c2_azimuth/interp`` and ``c2_azimuth/extrap``.
    tuples_per_bucket: official camera tuples per bucket, spread over its range; null = every official tuple.
    official_tasks: LIBERO-Plus's ``task_classification.json`` (or a text list of camera task names) that the
        buckets draw their camera tuples from; null = the packaged copy of the benchmark's file.
    carve: carve spec YAML; null = the packaged default (``configs/protocol/carve.yaml``).
    trials: episodes per (task, camera) cell; 10 as in the paper's bucketed comparisons (LIBERO-Plus itself
        asks for 1 per variant: say which protocol produced a number).
    seed: base seed of the initial states (paired across cameras and checkpoints).
    init_states: ``shared`` (default: trial k of a task starts from the same state under every camera) or
        ``per_cell`` (each (task, camera) cell draws its own initial states, the same in both arms and for every
        checkpoint; :mod:`scvc_lightning.evaluation.rollout`). Shared states make the cells of a bucket
        correlated, which the hierarchical intervals of ``scvc experiment`` take into account either way.
    max_steps: step limit (20 Hz control steps) per entry of :meth:`step_limit_keys` (robosuite: per task; the
        scripted experts need ~34 (Lift) to ~150 steps).
    num_execute_steps: actions of each chunk executed open loop before replanning; null = the whole chunk (16).
    num_sample_steps: sampler steps per chunk; null = the checkpoint's ``num_sample_steps``.
    chunk_size: K of the action chunk; null (default) reads it from the checkpoint, and a value that disagrees
        with the checkpoint's K is refused (it would execute rows past the trained chunk, or repeat them).
    weights: ``ema`` (the checkpoint's state_dict; the EMA average when the run used EMAWeightAveraging) or
        ``current`` (the raw weights).
    mask / fill: the masking audit (Sec. VI-B): blank ``scene`` or ``wrist`` with ``black``, ``gray``, ``noise``.
    msaa / reflections: render settings; keep the training renders' (both off by default, ``scvc render``).
    workers: evaluation processes; threads_per_worker: torch threads in each.
    batch_size: episodes each worker runs in lock-step, one env each, with one batched sampler call per replanning
        step; 1 runs them one at a time. The results are those of one at a time up to the batched sampler's float
        rounding, which closed loop changed 1 episode of 100 of the competent Lift policy (docs/results.md).
        Default 8: on 2 CPU cores the sampler's cost per chunk and row stops falling from about 4 rows on
        (``python -m scvc_lightning.benchmarks.eval_profile``), and 8 leaves room for episodes that end early.
        A lane's env has no render context of its own (about 90 MiB on CPU); a GPU can take larger batches.
    videos: how many episodes get a GIF + PNG strip under ``OUT/videos`` (trial 0 of each camera first).
    env_step: ``lean`` (default): envs step with ``SimEnv.lean_step``, robosuite's OSC_POSE step without its
        per-substep bookkeeping, the same MuJoCo state bit for bit in about a third of the time
        (``scvc_lightning.sim.lean_step``); ``robosuite``: robosuite's own ``env.step``, for an env the lean step
        refuses. The results are the same either way.
    image_size: null (default) renders at the checkpoint's training image size; a stated size must be that size
        (another is refused, naming both).
    allow_mismatch: run a checkpoint whose training does not fit the evaluation (another benchmark's scenes,
        another image size) instead of refusing it; the mismatch is still warned about and recorded.
    text_cache: an instruction embedding cache written by ``scvc embed``; the policy looks up each task's
        instruction in it (what a Cosmos checkpoint cross-attends to) and an instruction it lacks is refused,
        naming the ``scvc embed`` command that adds it. null: instructions as text only.
    image_orientation, image_source_size, jpeg_quality, center_crop: the image convention the checkpoint was
        trained with (:class:`scvc_lightning.data.conventions.ImageConvention`; all null: the render is the
        image). Cosmos Policy's: ``upright`` (its vertical flip), 256 (rendered at 256 px and resized to the
        checkpoint's 224), 95, and for its released checkpoint (trained with random crops) ``center_crop: 0.9``.
    proprio_layout: how proprio is read from the env: ``scvc`` (default, the package's 8-d state) or
        ``cosmos_policy`` (the release's 9-d ``robot_states``: gripper qpos, eef position, eef quaternion x-y-z-w).
    """

    BENCHMARK: ClassVar[str] = "robosuite"
    STEP_LIMIT_KEY: ClassVar[str] = "tasks"  # ``max_steps`` is indexed by this key's entries (:meth:`step_limit_keys`)
    # settings that do not change any episode's result: excluded from the resume fingerprint (image_size must equal
    # the checkpoint's, so it changes nothing either)
    NON_RESULT_KEYS: ClassVar[tuple[str, ...]] = ("workers", "threads_per_worker", "batch_size", "videos",
                                                  "env_step", "image_size", "allow_mismatch")

    benchmark: str = "robosuite"
    tasks: list[str] | None = field(default_factory=lambda: ["Lift"])
    buckets: list[str] | str = field(default_factory=lambda: [NOMINAL_BUCKET, "c2_azimuth/interp",
                                                               "c2_azimuth/extrap"])
    tuples_per_bucket: int | None = 5
    official_tasks: str | None = None
    carve: str | None = None
    trials: int = 10
    seed: int = 0
    init_states: str = "shared"
    max_steps: dict[str, int] = field(default_factory=lambda: {"Lift": 150, "Stack": 300, "PickPlaceCan": 300})
    num_execute_steps: int | None = None
    num_sample_steps: int | None = None
    chunk_size: int | None = None
    weights: str = "ema"
    mask: str | None = None
    fill: str = "black"
    msaa: bool = False
    reflections: bool = False
    workers: int = 1
    threads_per_worker: int = 1
    batch_size: int = 8
    videos: int = 0
    env_step: str = "lean"
    image_size: int | None = None
    allow_mismatch: bool = False
    text_cache: str | None = None
    image_orientation: str | None = None
    image_source_size: int | None = None
    jpeg_quality: int | None = None
    center_crop: float | None = None
    proprio_layout: str = "scvc"

    def __post_init__(self) -> None:
        self.check(self.need)

    def need(self, ok: bool, key: str, fix: str) -> None:
        """Raise :class:`EvalConfigError` naming ``key``, its value and ``fix`` unless ``ok``."""
        if not ok:
            raise EvalConfigError(f"eval config: {key}={getattr(self, key)!r} is invalid; {fix}")

    def check(self, need: Callable[[bool, str, str], None]) -> None:
        """The checks every benchmark shares; a benchmark's config extends this with its own fields' checks."""
        need(self.benchmark == self.BENCHMARK, "benchmark",
             f"{type(self).__name__} runs benchmark {self.BENCHMARK!r}; load the YAML with "
             "scvc_lightning.evaluation.driver.load_eval_config, which picks the class its benchmark names")
        need(self.tasks is None or (isinstance(self.tasks, list) and bool(self.tasks)), "tasks",
             "list at least one task, e.g. [Lift]")
        need(self.buckets == ALL_BUCKETS or (isinstance(self.buckets, list) and bool(self.buckets)), "buckets",
             f"list e.g. [nominal, c2_azimuth/extrap] or use {ALL_BUCKETS!r}")
        need(self.tuples_per_bucket is None or self.tuples_per_bucket >= 1, "tuples_per_bucket", "use >= 1 or null")
        need(isinstance(self.trials, int) and self.trials >= 1, "trials", "use >= 1")
        need(self.init_states in INIT_STATES, "init_states", f"use one of {INIT_STATES}")
        need(isinstance(self.max_steps, dict) and all(isinstance(v, int) and v >= 1 for v in self.max_steps.values()),
             "max_steps", "map each entry to a positive step limit, e.g. {Lift: 150}")
        missing = [k for k in self.step_limit_keys() if k not in self.max_steps]
        need(not missing, "max_steps", f"add a step limit for {missing}")
        need(self.chunk_size is None or self.chunk_size >= 1, "chunk_size", "use >= 1 or null (the checkpoint's K)")
        need(self.num_execute_steps is None or (self.num_execute_steps >= 1 and (
            self.chunk_size is None or self.num_execute_steps <= self.chunk_size)), "num_execute_steps",
             f"use 1..chunk_size ({self.chunk_size or 'the checkpoint K'}) or null")
        need(self.num_sample_steps is None or self.num_sample_steps >= 1, "num_sample_steps", "use >= 1 or null")
        need(self.weights in ("ema", "current"), "weights", "use 'ema' or 'current'")
        need(self.mask is None or self.mask in MASK_TARGETS, "mask", f"use one of {MASK_TARGETS} or null")
        need(self.fill in FILLS, "fill", f"use one of {FILLS}")
        need(self.workers >= 1, "workers", "use >= 1")
        need(self.threads_per_worker >= 1, "threads_per_worker", "use >= 1")
        need(self.env_step in ENV_STEPS, "env_step", f"use one of {ENV_STEPS} (the same results; lean is faster)")
        need(isinstance(self.batch_size, int) and self.batch_size >= 1, "batch_size", "use >= 1 (1: one at a time)")
        need(self.videos >= 0, "videos", "use >= 0")
        need(self.image_size is None or (isinstance(self.image_size, int) and self.image_size >= 8), "image_size",
             "use null (the checkpoint's) or its training image size in px")
        need(self.text_cache is None or isinstance(self.text_cache, str), "text_cache",
             "give the path of an scvc embed cache (.safetensors) or null")
        need(self.proprio_layout in PROPRIO_LAYOUTS, "proprio_layout", f"use one of {PROPRIO_LAYOUTS}")
        try:
            ImageConvention(self.image_orientation, self.image_source_size, self.jpeg_quality, self.center_crop)
        except ImageConventionError as exc:
            raise EvalConfigError(f"eval config: {exc}") from None

    def step_limit_keys(self) -> list[str]:
        """What ``max_steps`` is indexed by: the entries of :attr:`STEP_LIMIT_KEY` (robosuite: the tasks)."""
        return list(getattr(self, self.STEP_LIMIT_KEY) or [])

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "<dict>") -> "EvalConfig":
        """``cls(**data)``, refusing keys the class does not have (named, with the keys it has)."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise EvalConfigError(f"{source}: unknown key(s) {unknown}; the {cls.BENCHMARK} eval config keys are "
                                  f"{sorted(known)}")
        return cls(**dict(data))

    @classmethod
    def from_yaml(cls, path: str | Path) -> "EvalConfig":
        return cls.from_dict(read_eval_yaml(path), str(path))

    def to_dict(self) -> dict[str, Any]:
        """The settings; the keys of :data:`CONVENTION_DEFAULTS` only when they differ from their defaults, so a run
        directory written before they existed is the same evaluation (its fingerprint has not changed)."""
        out = dataclasses.asdict(self)
        for key, default in CONVENTION_DEFAULTS.items():
            if out.get(key, default) == default:
                out.pop(key, None)
        return out

    @property
    def mask_spec(self) -> MaskSpec:
        return MaskSpec(self.mask, self.fill)

    @property
    def image_convention(self) -> ImageConvention:
        """The checkpoint's image convention from ``image_orientation``, ``image_source_size``, ``jpeg_quality``
        and ``center_crop``."""
        return ImageConvention(self.image_orientation, self.image_source_size, self.jpeg_quality, self.center_crop)


def read_eval_yaml(path: str | Path) -> dict[str, Any]:
    """The mapping of an eval YAML, or an error naming what is wrong with the file."""
    path = Path(path)
    if not path.is_file():
        raise EvalConfigError(f"eval config {str(path)!r} does not exist (the shipped ones are configs/eval.yaml "
                              "and configs/eval_liberoplus.yaml)")
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise EvalConfigError(f"{path}: expected a mapping of eval settings, got {type(data).__name__}")
    return data


@dataclass(frozen=True)
class WorkerSettings:
    """What a (spawned) worker needs to rebuild its policy and its benchmark's evaluator; plain data, picklable."""

    config: EvalConfig
    ckpt: str
    video_dir: str | None = None


def carve_spec(config: EvalConfig) -> Any:
    """The carve spec the config's buckets come from (the packaged default when ``carve`` is null)."""
    from scvc_lightning.protocol import CarveSpec

    return CarveSpec.from_yaml(config.carve) if config.carve is not None else CarveSpec.default()


def requested_buckets(config: EvalConfig) -> list[str]:
    """The config's buckets in order, ``all`` spelled out (nominal, then every bucket of the carve spec)."""
    if config.buckets == ALL_BUCKETS:
        return [NOMINAL_BUCKET, *carve_spec(config).bucket_names]
    names = list(config.buckets)
    if len(set(names)) != len(names):
        raise EvalPlanError(f"buckets lists a bucket twice: {names}")
    return names
