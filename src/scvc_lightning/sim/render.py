"""``scvc render``: scripted episodes -> pair manifest -> WebDataset pair shards (+ ``index.json``).

    scvc render --config configs/render.yaml [--shard-index I --num-shards N] [--workers W] [--latents CONFIG]

Work is cut into shards planned from the config alone, each holding whole episodes, so that any process can build
any shard without the others:

* a training shard j holds demo episodes ``j*E .. j*E+E-1`` (E = ``pairs.episodes_per_shard``) and the rollout
  episodes r with ``r % num_train_shards == j``; a held-out shard holds held-out demo episodes only. Held-out pairs
  therefore come from held-out EPISODES (indices ``num_train .. num_train+num_heldout-1``), never from a training
  episode;
* shard j goes to ``--shard-index`` ``j % --num-shards`` (a cluster job array), and within one process to a pool
  of ``--workers`` spawned processes, each with its own env and MuJoCo GL context.

Building a shard: record its episodes (``.npz`` under ``work_dir/episodes``; skipped if present), pick timesteps,
plan the perturbed cameras (:func:`plan_cameras`, the one seam to the protocol's camera samplers, guarded by the
leak check), write the shard's manifest rows (``work_dir/manifest/<shard>.jsonl``) BEFORE rendering, render,
then write the tar atomically and add it to ``index.json``. A killed run resumes: shards already in the index are
skipped, a shard on disk but not indexed (killed between the two steps) is rebuilt identically, temporary files
are never read. Everything is seeded from ``seed`` and the episode/shard identity, so any partition of the work
yields the same bytes. Once every planned shard is indexed, the manifest parts are merged into
``<output_dir>/manifest.jsonl`` (input to ``scvc protocol check``).
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import sys
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from scvc_lightning.seeding import derive_seed
from scvc_lightning.cameras import CameraParams
from scvc_lightning.data import schema
from scvc_lightning.errors import SCVCError
from scvc_lightning.runs import canonical, check_settings, first_difference, write_atomic

CameraSource = Callable[[str, int, int], list[CameraParams]]  # (split, num, seed) -> perturbed cameras


class RenderConfigError(SCVCError, ValueError):
    """A render config that cannot be used; the message names the key, the value and the fix."""


# ----------------------------------------------------------------------------------------------------------------
# Config


@dataclass(frozen=True)
class RenderOptions:
    """Offscreen settings (see :class:`scvc_lightning.sim.env.RenderSettings`); ``wrist`` adds eye-in-hand images.

    ``image_size`` is the size of the stored images, the model's. The image convention
    (:class:`scvc_lightning.data.conventions.ImageConvention`; Cosmos Policy's in ``configs/cosmos/render_libero.
    yaml``) is four more settings, each null by default (the render is the stored image): ``orientation``
    (``upright``, Cosmos Policy's vertical flip of the GL read-out, or ``libero``; null: the env's own),
    ``source_size`` (render at this size, then resize to ``image_size``; Cosmos Policy: 256 to 224) and
    ``jpeg_quality`` (a JPEG round trip of every render before the resize; Cosmos Policy's files: 95).
    ``proprio``: how the proprio of every state is read, ``scvc`` (default, 8-d) or ``cosmos_policy`` (the
    release's 9-d ``robot_states``; :data:`scvc_lightning.sim.hdf5_demos.PROPRIO_LAYOUTS`).
    """

    image_size: int = 64
    msaa: bool = False
    reflections: bool = False
    wrist: bool = False
    orientation: str | None = None
    source_size: int | None = None
    jpeg_quality: int | None = None
    proprio: str = "scvc"

    @property
    def convention(self) -> Any:
        """The :class:`~scvc_lightning.data.conventions.ImageConvention` of these settings (no crop)."""
        from scvc_lightning.data.conventions import ImageConvention

        return ImageConvention(self.orientation, self.source_size, self.jpeg_quality)


_CONVENTION_DEFAULTS = {"orientation": None, "source_size": None, "jpeg_quality": None, "proprio": "scvc"}


@dataclass(frozen=True)
class EpisodeOptions:
    """How many episodes per task and how they run.

    ``num_train`` / ``num_heldout``: clean-expert demo episodes whose pairs go to the train / held-out split.
    ``num_rollout``: noisy-expert episodes (``rollout_noise_std`` per arm action dim), single-view train rows.
    ``demo_noise_std``: execution noise of the demo episodes (DART): the robot applies the expert's action plus
    seeded noise of this std per arm dim, and the expert's own action is the recorded label, so the demos cover the
    states a policy's small errors lead to, with the expert's recovery. 0 (default) records clean demos.
    """

    num_train: int = 36
    num_heldout: int = 6
    num_rollout: int = 8
    rollout_noise_std: float = 0.2
    demo_noise_std: float = 0.0
    max_steps: int = 300
    num_hold_steps: int = 5


@dataclass(frozen=True)
class PairOptions:
    """``chunk``: K. ``per_episode`` / ``rollout_per_episode``: timesteps drawn per demo / rollout episode."""

    chunk: int = 16
    per_episode: int = 20
    rollout_per_episode: int = 10
    episodes_per_shard: int = 6


@dataclass(frozen=True)
class CameraOptions:
    """Where perturbed cameras come from.

    ``carve``: a carve-spec YAML path (or ``default`` for the packaged one); training rows get
    ``sample_training_cameras``, held-out rows ``sample_heldout_cameras(..., which=heldout_which)``, and every
    training row is leak-checked. ``explicit``: ``{train: [[5 numbers], ...], heldout: [...]}`` lists to draw from
    instead (tests, custom studies); the carve, when also given, still guards the training rows.
    ``train_families`` / ``train_max_offset``: narrow the training cameras within the carve (only these
    perturbation families; ``{field: d}`` keeps ``|value - nominal| <= d``), e.g. a mild-camera training set
    (configs/lift/render_dart_mild.yaml); held-out rows and the evaluation buckets are unchanged.
    """

    carve: str | None = "configs/protocol/carve.yaml"
    jitter: float = 0.5
    heldout_which: str = "heldout"
    explicit: Mapping[str, Sequence[Sequence[float]]] | None = None
    train_families: Sequence[str] | None = None
    train_max_offset: Mapping[str, float] | None = None


@dataclass(frozen=True)
class RenderConfig:
    seed: int = 0
    tasks: tuple[str, ...] = ("Lift",)
    output_dir: str = "shards"
    work_dir: str = "outputs/render"
    render: RenderOptions = field(default_factory=RenderOptions)
    episodes: EpisodeOptions = field(default_factory=EpisodeOptions)
    pairs: PairOptions = field(default_factory=PairOptions)
    cameras: CameraOptions = field(default_factory=CameraOptions)
    # LIBERO demonstration HDF5 files (docs/liberoplus.md), in LIBERO's or the LIBERO-Cosmos-Policy layout
    # (sim/hdf5_demos.py), glob patterns allowed (expanded, sorted): when given, the episodes are their demos (in
    # file order: the first episodes.num_train train, the next num_heldout held out) and the tasks are their base tasks,
    # rendered in the LIBERO-Plus environments (liberoplus extra) instead of scripted robosuite episodes. Rollout
    # rows (episodes.num_rollout) come from the LIBERO scripted expert with noise, recorded here as for Lift.
    libero_demos: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["tasks"] = list(self.tasks)
        out["libero_demos"] = list(self.libero_demos)
        return out

    def fingerprint(self) -> dict[str, Any]:
        """Everything that determines the bytes of the shards (paths excluded)."""
        out = self.to_dict()
        out.pop("output_dir")
        out.pop("work_dir")
        for key in ("train_families", "train_max_offset"):  # unset: as before these options existed
            if out["cameras"][key] is None:
                out["cameras"].pop(key)
        for key, default in _CONVENTION_DEFAULTS.items():  # the same: shards rendered before keep resuming
            if out["render"][key] == default:
                out["render"].pop(key)
        return out


_SECTIONS = {"render": RenderOptions, "episodes": EpisodeOptions, "pairs": PairOptions, "cameras": CameraOptions}


def _build(cls: type, data: Any, where: str) -> Any:
    if data is None:
        return cls()
    if not isinstance(data, Mapping):
        raise RenderConfigError(f"{where} must be a mapping of {[f.name for f in fields(cls)]}, got {data!r}")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise RenderConfigError(f"{where}: unknown key(s) {unknown}; known keys are {sorted(known)}")
    kwargs = {}
    for name, value in data.items():
        if name in _SECTIONS and cls is RenderConfig:
            kwargs[name] = _build(_SECTIONS[name], value, f"{where}.{name}" if where else name)
        elif name in ("tasks", "libero_demos"):
            kwargs[name] = tuple(value) if isinstance(value, (list, tuple)) else (value,)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def _validate(config: RenderConfig) -> None:
    from scvc_lightning.sim.env import TASKS

    def positive_int(where: str, value: Any, minimum: int = 1) -> None:
        if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
            raise RenderConfigError(f"{where} must be an integer >= {minimum}, got {value!r}")

    if config.libero_demos:
        _validate_libero(config)
    elif not config.tasks:
        raise RenderConfigError("tasks is empty; list at least one of " + ", ".join(sorted(TASKS)))
    for task in config.tasks if not config.libero_demos else ():
        if task not in TASKS:
            raise RenderConfigError(f"tasks: unknown task {task!r}; supported tasks are {sorted(TASKS)}")
    positive_int("seed", config.seed, 0)
    positive_int("render.image_size", config.render.image_size, 8)
    _validate_convention(config.render)
    e, p, c = config.episodes, config.pairs, config.cameras
    positive_int("episodes.num_train", e.num_train, 0)
    positive_int("episodes.num_heldout", e.num_heldout, 0)
    positive_int("episodes.num_rollout", e.num_rollout, 0)
    positive_int("episodes.max_steps", e.max_steps)
    positive_int("episodes.num_hold_steps", e.num_hold_steps)
    if e.num_train == 0 and e.num_heldout == 0:
        raise RenderConfigError("episodes.num_train and episodes.num_heldout are both 0: nothing to render")
    if e.num_rollout > 0 and e.num_train == 0:
        raise RenderConfigError("episodes.num_rollout > 0 needs episodes.num_train > 0 (rollout rows ride in the "
                                "training shards)")
    if not (isinstance(e.rollout_noise_std, (int, float)) and e.rollout_noise_std >= 0):
        raise RenderConfigError(f"episodes.rollout_noise_std must be >= 0, got {e.rollout_noise_std!r}")
    if not (isinstance(e.demo_noise_std, (int, float)) and e.demo_noise_std >= 0):
        raise RenderConfigError(f"episodes.demo_noise_std must be >= 0, got {e.demo_noise_std!r}")
    for name in ("chunk", "per_episode", "rollout_per_episode", "episodes_per_shard"):
        positive_int(f"pairs.{name}", getattr(p, name))
    if c.carve is None and c.explicit is None:
        raise RenderConfigError("cameras: give cameras.carve (a carve spec YAML, e.g. configs/protocol/carve.yaml, "
                                "or 'default') or cameras.explicit camera lists")
    if c.heldout_which not in ("heldout", "all"):
        raise RenderConfigError(f"cameras.heldout_which must be 'heldout' or 'all', got {c.heldout_which!r}")
    if c.explicit is not None and (c.train_families is not None or c.train_max_offset is not None):
        raise RenderConfigError("cameras.train_families / cameras.train_max_offset narrow the carve's sampler and "
                                "do not apply to cameras.explicit lists; remove them or the explicit lists")
    if c.train_families is not None:
        protocol = _import_protocol()
        try:  # the render samples from the packaged official marginal
            protocol.sampler.select_families(protocol.OfficialMarginal.default(), c.train_families)
        except protocol.MarginalError as exc:
            raise RenderConfigError(f"cameras.train_{exc}") from None
    if c.train_max_offset is not None:
        try:
            _import_protocol().sampler.check_max_offset(c.train_max_offset)
        except ValueError as exc:
            raise RenderConfigError(f"cameras.train_{exc}") from None
    if c.explicit is not None:
        for split in c.explicit:
            if split not in (schema.SPLIT_TRAIN, schema.SPLIT_HELDOUT):
                raise RenderConfigError(f"cameras.explicit: unknown split {split!r}; use 'train' and 'heldout'")
        needed = [schema.SPLIT_TRAIN] * (e.num_train > 0) + [schema.SPLIT_HELDOUT] * (e.num_heldout > 0)
        for split in needed:
            if not c.explicit.get(split):
                raise RenderConfigError(f"cameras.explicit.{split} is empty but {split} episodes are configured")
            for camera in c.explicit[split]:
                try:
                    CameraParams.from_sequence(camera)
                except (TypeError, ValueError) as exc:
                    raise RenderConfigError(f"cameras.explicit.{split}: {exc}") from None


def _validate_convention(render: RenderOptions) -> None:
    from scvc_lightning.data.conventions import ImageConventionError
    from scvc_lightning.sim.hdf5_demos import PROPRIO_LAYOUTS

    try:
        convention = render.convention
    except ImageConventionError as exc:
        raise RenderConfigError(f"render: {exc}") from None
    if convention.source_size is not None and convention.source_size < render.image_size:
        raise RenderConfigError(f"render.source_size={convention.source_size} is smaller than render.image_size="
                                f"{render.image_size}; the source is the larger render that is resized down "
                                "(Cosmos Policy: 256 to 224)")
    if render.proprio not in PROPRIO_LAYOUTS:
        raise RenderConfigError(f"render.proprio={render.proprio!r}; use one of {PROPRIO_LAYOUTS}")


def _validate_libero(config: RenderConfig) -> None:
    from scvc_lightning.sim.hdf5_demos import DemoFileError, read_demo_file
    from scvc_lightning.sim.liberoplus.tasks import NotACameraTaskError, UnknownTaskError, resolve_task

    e = config.episodes
    for path in config.libero_demos:
        try:
            demo_file = read_demo_file(path)
            resolve_task(demo_file.task)
        except (DemoFileError, UnknownTaskError, NotACameraTaskError) as exc:
            raise RenderConfigError(f"libero_demos: {exc}") from None
        if e.num_train + e.num_heldout > demo_file.num_demos:
            raise RenderConfigError(f"libero_demos: {path} has {demo_file.num_demos} demos, fewer than "
                                    f"episodes.num_train + episodes.num_heldout = {e.num_train + e.num_heldout}")


def expand_demo_paths(paths: Sequence[str]) -> tuple[str, ...]:
    """``libero_demos`` with every glob pattern (``*``, ``?``, ``[``) replaced by its matches, sorted; a pattern
    that matches nothing is refused by name."""
    import glob

    out: list[str] = []
    for entry in paths:
        if not any(c in str(entry) for c in "*?["):
            out.append(str(entry))
            continue
        matches = sorted(glob.glob(str(entry)))
        if not matches:
            raise RenderConfigError(f"libero_demos: the pattern {entry!r} matches no file; download the "
                                    "demonstrations there (docs/cosmos.md) or list the files")
        out += matches
    return tuple(out)


def _libero_tasks(config: RenderConfig) -> RenderConfig:
    """The config with ``tasks`` set to the base tasks of its ``libero_demos`` files (one file per task)."""
    from scvc_lightning.sim.hdf5_demos import DemoFileError, read_demo_file

    config = replace(config, libero_demos=expand_demo_paths(config.libero_demos))
    try:
        tasks = [read_demo_file(p).task for p in config.libero_demos]
    except DemoFileError as exc:
        raise RenderConfigError(f"libero_demos: {exc}") from None
    if len(set(tasks)) != len(tasks):
        raise RenderConfigError(f"libero_demos: two files record the same task ({tasks}); give one file per task")
    if config.tasks and config.tasks not in (("Lift",), tuple(tasks)):
        raise RenderConfigError(f"tasks {list(config.tasks)} and libero_demos disagree: with libero_demos the tasks "
                                f"are the files' tasks {tasks}; drop tasks from the config")
    return replace(config, tasks=tuple(tasks))


def load_config(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> RenderConfig:
    """Parse a render YAML (None: all defaults), apply top-level ``overrides`` and validate."""
    import yaml

    data: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise RenderConfigError(f"render config {str(path)!r} does not exist; the shipped one is "
                                    "configs/render.yaml")
        loaded = yaml.safe_load(path.read_text())
        if loaded is not None and not isinstance(loaded, Mapping):
            raise RenderConfigError(f"{path}: a render config is a YAML mapping, got {type(loaded).__name__}")
        data = dict(loaded or {})
    data.update({k: v for k, v in (overrides or {}).items() if v is not None})
    config = _build(RenderConfig, data, "")
    if config.libero_demos:
        config = _libero_tasks(config)
    _validate(config)
    return config


# ----------------------------------------------------------------------------------------------------------------
# Cameras: the seam to scvc_lightning.protocol


def _import_protocol():
    try:
        import scvc_lightning.protocol as protocol
    except ImportError as exc:
        raise RenderConfigError(f"cameras.carve needs scvc_lightning.protocol, which failed to import ({exc}); "
                                "give cameras.explicit camera lists instead") from None
    return protocol


def load_carve(carve: str):
    protocol = _import_protocol()
    return protocol.CarveSpec.default() if carve == "default" else protocol.CarveSpec.from_yaml(carve)


def sample_cameras(kind: str, n: int, seed: int, carve: Any = None, jitter: float = 0.5,
                   heldout_which: str = "heldout", train_families: Sequence[str] | None = None,
                   train_max_offset: Mapping[str, float] | None = None) -> list[CameraParams]:
    """``n`` perturbed cameras for ``kind`` "train" or "heldout" rows, from the protocol's samplers.

    ``carve``: a :class:`~scvc_lightning.protocol.CarveSpec` (default: the packaged paper carve).
    """
    protocol = _import_protocol()
    carve = protocol.CarveSpec.default() if carve is None else carve
    if kind == schema.SPLIT_TRAIN:
        return protocol.sample_training_cameras(carve, n, seed, jitter=jitter, families=train_families,
                                                max_offset=train_max_offset)
    if kind == schema.SPLIT_HELDOUT:
        return protocol.sample_heldout_cameras(carve, n, seed, which=heldout_which)
    raise ValueError(f"camera kind must be 'train' or 'heldout', got {kind!r}")


def explicit_camera_source(lists: Mapping[str, Sequence[Sequence[float]]]) -> CameraSource:
    """A source drawing uniformly (seeded) from fixed per-split camera lists."""
    cameras = {split: [CameraParams.from_sequence(c) for c in values] for split, values in lists.items()}

    def source(split: str, num: int, seed: int) -> list[CameraParams]:
        pool = cameras.get(split)
        if not pool:
            raise RenderConfigError(f"cameras.explicit.{split} is empty; list at least one camera")
        picks = np.random.default_rng(seed).integers(len(pool), size=num)
        return [pool[i] for i in picks]

    return source


def camera_source(config: RenderConfig) -> CameraSource:
    """The camera source a config names (explicit lists win over the carve's samplers)."""
    c = config.cameras
    if c.explicit is not None:
        return explicit_camera_source(c.explicit)
    carve = load_carve(c.carve)

    def source(split: str, num: int, seed: int) -> list[CameraParams]:
        return sample_cameras(split, num, seed, carve=carve, jitter=c.jitter, heldout_which=c.heldout_which,
                              train_families=c.train_families, train_max_offset=c.train_max_offset)

    return source


def plan_cameras(config: RenderConfig, rows: list[dict[str, Any]],
                 source: CameraSource | None = None) -> list[dict[str, Any]]:
    """Fill ``camera_perturbed`` of the demo rows (rollout rows keep None) and leak-check the training rows.

    Cameras are drawn per (task, kind, episode, split) group with a seed derived from the config seed and that
    identity, so a row's camera does not depend on which other rows are planned with it. ``source`` overrides the
    config's camera source (the injection point for tests and other samplers).
    """
    source = camera_source(config) if source is None else source
    groups: dict[tuple, list[int]] = {}
    for i, row in enumerate(rows):
        if row["kind"] == schema.KIND_DEMO:
            groups.setdefault((row["task"], row["kind"], row["episode"], row["split"]), []).append(i)
    out = [dict(row) for row in rows]
    for (task, kind, episode, split), members in groups.items():
        seed = derived_seed(config.seed, task, kind, episode, "cameras")
        cameras = source(split, len(members), seed)
        if len(cameras) != len(members):
            raise RenderConfigError(f"the camera source returned {len(cameras)} cameras for {len(members)} rows")
        for i, camera in zip(members, cameras):
            out[i]["camera_perturbed"] = CameraParams.from_sequence(
                camera.as_list() if isinstance(camera, CameraParams) else camera).as_list()
    if config.cameras.carve is not None:
        _import_protocol().assert_no_leak(load_carve(config.cameras.carve), out)
    return out


# ----------------------------------------------------------------------------------------------------------------
# Shard plan


def derived_seed(seed: int, task: str, kind: str, index: int, purpose: str) -> int:
    return derive_seed(seed, task, kind, index, purpose)


@dataclass(frozen=True)
class ShardPlan:
    """One shard: its file name, split and the (kind, episode index) it is built from."""

    name: str
    task: str
    split: str
    episodes: tuple[tuple[str, int], ...]


def plan_shards(config: RenderConfig) -> list[ShardPlan]:
    """Every shard of the dataset, in a fixed order (the module docstring gives the layout)."""
    e, per_shard = config.episodes, config.pairs.episodes_per_shard
    plans = []
    for task in config.tasks:
        num_train_shards = math.ceil(e.num_train / per_shard)
        for j in range(num_train_shards):
            demos = [(schema.KIND_DEMO, i) for i in range(j * per_shard, min((j + 1) * per_shard, e.num_train))]
            rollouts = [(schema.KIND_ROLLOUT, r) for r in range(e.num_rollout) if r % num_train_shards == j]
            plans.append(ShardPlan(f"{task.lower()}-train-{j:04d}.tar", task, schema.SPLIT_TRAIN,
                                   tuple(demos + rollouts)))
        for j in range(math.ceil(e.num_heldout / per_shard)):
            first = e.num_train + j * per_shard
            demos = [(schema.KIND_DEMO, i) for i in range(first, min(first + per_shard, e.num_train + e.num_heldout))]
            plans.append(ShardPlan(f"{task.lower()}-heldout-{j:04d}.tar", task, schema.SPLIT_HELDOUT, tuple(demos)))
    return plans


def assigned_shards(plans: Sequence[ShardPlan], shard_index: int, num_shards: int) -> list[ShardPlan]:
    """The shards array task ``shard_index`` of ``num_shards`` builds: every ``num_shards``-th, from its index."""
    if num_shards < 1 or not 0 <= shard_index < num_shards:
        raise RenderConfigError(f"--shard-index must be in [0, --num-shards) and --num-shards >= 1, got "
                                f"{shard_index} and {num_shards}")
    return [p for j, p in enumerate(plans) if j % num_shards == shard_index]


# ----------------------------------------------------------------------------------------------------------------
# Building one shard (runs in a worker process)

_ENVS: dict[tuple, Any] = {}


def _env_for(config: RenderConfig, task: str):
    from scvc_lightning.sim.env import make_env

    r = config.render
    size = r.convention.render_size(r.image_size)  # the convention's source size, else the stored size
    key = (task, size, r.msaa, r.reflections, r.orientation)
    if key not in _ENVS and config.libero_demos:
        from scvc_lightning.sim.liberoplus.env import make_liberoplus_env

        _ENVS[key] = make_liberoplus_env(task, image_size=size, msaa=r.msaa, reflections=r.reflections,
                                         seed=config.seed)
    if key not in _ENVS:
        _ENVS[key] = make_env(task, image_size=size, render=True, msaa=r.msaa, reflections=r.reflections,
                              horizon=config.episodes.max_steps + 10, seed=config.seed)
    if r.orientation is not None:
        _ENVS[key].orientation = r.orientation  # sim.env.render reads it at every render
    return _ENVS[key]


def _expert_for(config: RenderConfig, task: str):
    """The scripted expert of ``task``: the LIBERO pick-and-place expert on LIBERO scenes (``libero_demos``, whose
    env :func:`_env_for` builds the same way), the robosuite task's otherwise."""
    if config.libero_demos:
        from scvc_lightning.sim.liberoplus.experts import LiberoPickPlaceExpert

        return LiberoPickPlaceExpert()
    from scvc_lightning.sim.experts import make_expert

    return make_expert(task)


def episode_path(config: RenderConfig, task: str, kind: str, index: int) -> Path:
    from scvc_lightning.sim.episodes import episode_filename

    return Path(config.work_dir) / "episodes" / episode_filename(task, kind, index)


def ensure_episode(config: RenderConfig, task: str, kind: str, index: int):
    """Load the episode file, recording (and atomically saving) it first if it is not there yet."""
    from scvc_lightning.sim.episodes import episode_seed, load_episode, record_episode, save_episode
    from scvc_lightning.sim.experts import NoisyExpert

    path = episode_path(config, task, kind, index)
    if path.is_file():
        return load_episode(path)
    env = _env_for(config, task)
    if config.libero_demos and kind != schema.KIND_ROLLOUT:  # rollouts: the LIBERO expert, live, as for Lift
        from scvc_lightning.sim.hdf5_demos import demo_episode, read_demo_file

        demo_file = next(f for f in map(read_demo_file, config.libero_demos) if f.task == task)
        episode = demo_episode(env, demo_file, index, proprio_layout=config.render.proprio)
        save_episode(path, episode)
        return episode
    rollout = kind == schema.KIND_ROLLOUT
    noise = config.episodes.rollout_noise_std if rollout else config.episodes.demo_noise_std
    expert = _expert_for(config, task)
    if noise > 0:
        expert = NoisyExpert(expert, noise_std=noise, seed=derived_seed(config.seed, task, kind, index, "noise"),
                             labels="executed" if rollout else "intended")
    episode = record_episode(env, expert, kind=kind, index=index, seed=episode_seed(config.seed, task, kind, index),
                             max_steps=config.episodes.max_steps, num_hold_steps=config.episodes.num_hold_steps,
                             noise_std=noise)
    if config.render.proprio != "scvc":
        episode = with_proprio(env, episode, config.render.proprio)
    save_episode(path, episode)
    return episode


def with_proprio(env: Any, episode: Any, layout: str) -> Any:
    """``episode`` with its proprio re-read in ``layout`` from each of its recorded states (restored in ``env``)."""
    from scvc_lightning.sim.env import restore_state
    from scvc_lightning.sim.hdf5_demos import proprio_reader

    read = proprio_reader(layout)
    rows = []
    for state in episode.states:
        restore_state(env, state)
        rows.append(read(env))
    return replace(episode, proprio=np.stack(rows).astype(np.float32))


def shard_rows(config: RenderConfig, plan: ShardPlan, source: CameraSource | None = None):
    """(episodes by (kind, index), manifest rows with cameras) of one shard."""
    from scvc_lightning.sim.pairs import episode_rows, sample_timesteps

    episodes, rows = {}, []
    for kind, index in plan.episodes:
        episode = ensure_episode(config, plan.task, kind, index)
        episodes[(kind, index)] = episode
        num = config.pairs.per_episode if kind == schema.KIND_DEMO else config.pairs.rollout_per_episode
        timesteps = sample_timesteps(episode, num, derived_seed(config.seed, plan.task, kind, index, "timesteps"))
        rows += episode_rows(episode, plan.split, timesteps, config.pairs.chunk)
    return episodes, plan_cameras(config, rows, source)


def manifest_part_path(config: RenderConfig, plan: ShardPlan) -> Path:
    return Path(config.work_dir) / "manifest" / f"{Path(plan.name).stem}.jsonl"


def _rows_jsonl(rows: Sequence[Mapping[str, Any]], shard: str) -> str:
    return "".join(json.dumps({**row, "shard": shard}, sort_keys=True) + "\n" for row in rows)


def _indexed_names(output_dir: Path) -> set[str]:
    from scvc_lightning.data.shards import INDEX_NAME, load_index

    if not (output_dir / INDEX_NAME).is_file():
        return set()
    index = load_index(output_dir)
    return {e["name"] for e in index.entries() if (output_dir / e["name"]).is_file()}


def build_shard(config: RenderConfig, plan: ShardPlan, source: CameraSource | None = None,
                progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Build one shard end to end (module docstring); returns a small summary. Skips an indexed shard."""
    from scvc_lightning.data.samples import map_images
    from scvc_lightning.data.shards import update_index, write_shard_atomic
    from scvc_lightning.sim.pairs import render_pair

    output_dir = Path(config.output_dir)
    path = output_dir / plan.name
    if plan.name in _indexed_names(output_dir):
        return {"name": plan.name, "skipped": True, "num_samples": 0, "seconds": 0.0}
    start = time.perf_counter()
    episodes, rows = shard_rows(config, plan, source)
    write_atomic(manifest_part_path(config, plan), _rows_jsonl(rows, plan.name))
    env = _env_for(config, plan.task)
    convention, size = config.render.convention, config.render.image_size
    samples = []
    for row in rows:
        episode = episodes[(row["kind"], row["episode"])]
        sample = render_pair(env, episode, row, wrist=config.render.wrist, chunk=config.pairs.chunk)
        if not convention.is_identity:  # JPEG and resize each render (it is already in the convention's orientation)
            sample = map_images(sample, lambda image: convention.prepare(image, size))
        samples.append(sample)
        if progress is not None:
            progress(1)
    # a shard on disk but missing from the index was cut off before indexing; its rebuild is identical
    entry = write_shard_atomic(path, samples, plan.split, overwrite=path.exists())
    update_index(output_dir, entry)
    return {"name": plan.name, "skipped": False, "num_samples": len(samples), "num_bytes": entry["num_bytes"],
            "seconds": time.perf_counter() - start,
            "kinds": dict(Counter(r["kind"] for r in rows)),
            "episode_success": {f"{k}-{i}": bool(ep.success) for (k, i), ep in episodes.items()}}


def _worker_build(args: tuple[dict[str, Any], ShardPlan]) -> dict[str, Any]:
    config_dict, plan = args
    return build_shard(_build(RenderConfig, config_dict, ""), plan)


# ----------------------------------------------------------------------------------------------------------------
# Orchestration


def _check_fingerprint(config: RenderConfig) -> None:
    """Refuse to resume into an output dir rendered from a different config (it would mix two datasets)."""
    path = Path(config.output_dir) / "render_config.json"
    current = config.fingerprint()

    def refuse(stored: dict[str, Any]) -> RenderConfigError:
        return RenderConfigError(f"{path} was written by a different render config "
                                 f"({first_difference(stored, canonical(current))}); delete {config.output_dir} "
                                 f"(and {config.work_dir}) or choose another output_dir / work_dir")

    check_settings(path, current, refuse)


def merge_manifest(config: RenderConfig, plans: Sequence[ShardPlan], source: CameraSource | None = None) -> Path:
    """Concatenate the per-shard manifest parts (re-planning a missing part) into ``output_dir/manifest.jsonl``."""
    parts = []
    for plan in plans:
        part = manifest_part_path(config, plan)
        if not part.is_file():
            _, rows = shard_rows(config, plan, source)
            write_atomic(part, _rows_jsonl(rows, plan.name))
        parts.append(part.read_text())
    out = Path(config.output_dir) / "manifest.jsonl"
    write_atomic(out, "".join(parts))
    return out


def render_dataset(config: RenderConfig, *, shard_index: int = 0, num_shards: int = 1, workers: int = 1,
                   max_shards: int | None = None, source: CameraSource | None = None,
                   show_progress: bool = True) -> dict[str, Any]:
    """Build this process's shards (``max_shards`` caps how many are built in this call, e.g. for a time-boxed
    run; the rest are built by the next call). ``source`` injects a camera source (only with ``workers == 1``:
    spawned workers rebuild the source from the config)."""
    from tqdm import tqdm

    if workers < 1:
        raise RenderConfigError(f"--workers must be >= 1, got {workers}")
    if source is not None and workers > 1:
        raise RenderConfigError("an injected camera source needs workers=1 (spawned workers rebuild it from the "
                                "config); put the cameras in cameras.explicit instead")
    _check_fingerprint(config)
    plans = plan_shards(config)
    mine = assigned_shards(plans, shard_index, num_shards)
    done = _indexed_names(Path(config.output_dir))
    todo = [p for p in mine if p.name not in done]
    if max_shards is not None:
        todo = todo[:max_shards]
    p = config.pairs
    estimate = sum(p.per_episode if k == schema.KIND_DEMO else p.rollout_per_episode
                   for plan in todo for k, _ in plan.episodes)
    start = time.perf_counter()
    results = []
    with tqdm(total=estimate, unit="pair", desc="scvc render", disable=not show_progress, file=sys.stderr) as bar:
        if workers == 1 or len(todo) <= 1:
            for plan in todo:
                results.append(build_shard(config, plan, source, progress=bar.update))
        else:
            context = mp.get_context("spawn")
            with context.Pool(min(workers, len(todo))) as pool:
                for result in pool.imap_unordered(_worker_build, [(config.to_dict(), plan) for plan in todo]):
                    results.append(result)
                    bar.update(result["num_samples"])
    seconds = time.perf_counter() - start
    built = [r for r in results if not r["skipped"]]
    num_pairs = sum(r["num_samples"] for r in built)
    summary = {
        "num_planned_shards": len(plans), "num_assigned": len(mine), "num_built": len(built),
        "num_already_done": len(mine) - len(todo), "num_pairs": num_pairs, "seconds": seconds,
        "pairs_per_second": num_pairs / seconds if seconds > 0 and num_pairs else 0.0,
        "kinds": dict(sum((Counter(r["kinds"]) for r in built), Counter())),
        "episode_success_rate": _success_rate(built),
    }
    if _indexed_names(Path(config.output_dir)) >= {plan.name for plan in plans}:
        summary["manifest"] = str(merge_manifest(config, plans, source))
    return summary


def _success_rate(results: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    by_kind: dict[str, list[bool]] = {}
    for r in results:
        for name, ok in r["episode_success"].items():
            by_kind.setdefault(name.split("-")[0], []).append(ok)
    return {kind: float(np.mean(v)) for kind, v in by_kind.items()}
