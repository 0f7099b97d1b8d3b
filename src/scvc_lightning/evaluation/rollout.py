"""The episode contract of closed-loop evaluation (paper Sec. V-C): one episode, lock-step batches, records.

This module knows no benchmark: a benchmark (:mod:`scvc_lightning.evaluation.robosuite`,
:mod:`scvc_lightning.evaluation.liberoplus`) plans its cells and builds its envs, and runs each episode through
:func:`run_episode` or, several at once, :func:`run_episodes`.

Seeds. Trial ``k`` of task ``t`` is seeded by ``episode_seed(base_seed, t, k)``: the seed does not depend on the
camera or on the checkpoint, so every camera and both arms of a comparison see the same initial states (paired,
and the pairing is checked by ``scvc compare``). With ``init_states="per_cell"`` the seed also depends on the
camera, ``episode_seed(base_seed, t, k, camera)``: each cell draws its own initial states, still the same in both
arms and for every checkpoint, so the cells of a bucket are independent samples of the state distribution.

Episode contract (:func:`run_episode`): start the episode (by default: reset the env with the seed and place
``agentview`` at the cell's camera; a benchmark may start it its own way, e.g. LIBERO's initial state and wait,
and an episode already solved at its start takes no step), reset the policy and the mask with the seed; then per
control step: when the policy's queue is empty, run ``sim.forward()``, render the scene (and the wrist when the
layout uses it), mask one stream if asked and plan a chunk; step the env with the next queued action. The episode
ends at the first step after which the task's success predicate holds (success) or after ``max_steps`` steps
(failure); ``steps`` counts env steps taken. Everything random is seeded from the episode seed, so an episode is a
function of (checkpoint, cell).

Lock-step batches (:func:`run_episodes`, what a worker runs with ``batch_size > 1``): the episodes of a batch each
follow the contract above in their own env, and at every control step the ones that need a plan are planned in
one batched sampler call, as vectorised environments do in LeRobot's evaluation; an episode leaves the batch when
it ends. Per-row noise generators make each episode's chunks those of the one-at-a-time run up to float rounding.
Envs step with ``SimEnv.lean_step`` by default (``env_step="lean"``: robosuite's step without its bookkeeping, the
same state bit for bit, :mod:`scvc_lightning.sim.lean_step`); ``env_step="robosuite"`` takes robosuite's own step.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from scvc_lightning.cameras import CameraParams
from scvc_lightning.evaluation.config import ENV_STEPS, EvalPlanError, WorkerSettings
from scvc_lightning.evaluation.masking import MaskSpec, ObservationMask
from scvc_lightning.evaluation.policy import Observation, PolicyLane, SCVCPolicy
from scvc_lightning.evaluation.records import EpisodeRecord, make_task_id
from scvc_lightning.seeding import derive_seed

_EVAL_STREAM = "scvc-eval-initial-state"  # keeps evaluation seeds apart from training-episode seeds
VIDEO_SCALE = 4  # nearest-neighbour upscaling of the small renders in videos


def episode_seed(base_seed: int, env_task: str, trial: int, camera: CameraParams | None = None) -> int:
    """The env reset seed of trial ``trial`` of ``env_task``: the same for every checkpoint, and for every camera
    unless ``camera`` is given (initial states per cell)."""
    if trial < 0:
        raise ValueError(f"trial must be >= 0, got {trial}")
    if camera is None:
        return derive_seed(base_seed, env_task, trial, _EVAL_STREAM)
    return derive_seed(base_seed, env_task, trial, _EVAL_STREAM, "camera", make_task_id(env_task, camera))


def select_tuples(cameras: Sequence[CameraParams], num: int | None) -> list[CameraParams]:
    """``num`` cameras spread evenly over the sorted list: the midpoint of each of ``num`` equal strata
    (index ``floor((i + 1/2) n / num)``), so a small subset still spans the bucket's range. None or
    ``num >= n``: all of them."""
    cameras = sorted(cameras, key=CameraParams.as_list)
    n = len(cameras)
    if num is None or num >= n:
        return cameras
    if num < 1:
        raise EvalPlanError(f"tuples_per_bucket must be >= 1 or null (all), got {num}")
    return [cameras[int((i + 0.5) * n / num)] for i in range(num)]


def video_cells(cells: Sequence[Any], num_videos: int) -> set[tuple[str, int]]:
    """The cells that get a video: the first ``num_videos`` taken trial-major (trial 0 of every camera first)."""
    order = sorted(range(len(cells)), key=lambda i: (cells[i].trial, i))
    return {cells[i].key for i in order[: max(0, num_videos)]}


# ----------------------------------------------------------------------------------------------------------------
# One episode


def observe(env: Any, with_wrist: bool, renderer: Any | None = None, proprio_layout: str = "scvc") -> Observation:
    """The policy's view of the env now: forward first, so the render shows the current state exactly.

    ``renderer``: another env of the task whose render context draws this one (``sim.env.render_with``), for envs
    built without one; None renders with the env's own. ``proprio_layout``: how the proprio vector is read
    (:data:`scvc_lightning.sim.hdf5_demos.PROPRIO_LAYOUTS`). The observation records the env's render orientation,
    which the policy's image convention converts from."""
    from scvc_lightning.sim.env import AGENTVIEW, WRIST, render, render_with
    from scvc_lightning.sim.hdf5_demos import proprio_reader

    read_proprio = proprio_reader(proprio_layout)
    env.sim.forward()

    def draw(camera: str) -> np.ndarray:
        return render(env, camera) if renderer is None else render_with(renderer, env, camera)

    return Observation(scene=draw(AGENTVIEW), proprio=read_proprio(env), language=env.language,
                       wrist=draw(WRIST) if with_wrist else None, orientation=getattr(env, "orientation", None))


def layout_of(policy: Any) -> str:
    """The proprio layout a policy reads (``scvc`` for a policy that does not say)."""
    return getattr(policy, "proprio_layout", "scvc")


@dataclass
class EpisodeResult:
    success: bool
    steps: int
    num_plans: int
    frames: list[np.ndarray] = field(default_factory=list)  # uint8 (H, 2W, 3) video frames, when recorded
    actions: list[np.ndarray] = field(default_factory=list)  # float64 (A,) per step: the actions taken


def video_frame(seen: np.ndarray, predicted: np.ndarray | None) -> np.ndarray:
    """The view the policy saw beside the future scene it predicted at its last plan (black before any)."""
    right = np.zeros_like(seen) if predicted is None else predicted
    if right.shape != seen.shape:  # an image convention renders at another size than the model predicts
        from scvc_lightning.data.conventions import resize

        right = resize(np.ascontiguousarray(right), seen.shape[0])
    frame = np.concatenate([seen, right], axis=1)  # (H, 2W, 3)
    return frame.repeat(VIDEO_SCALE, axis=0).repeat(VIDEO_SCALE, axis=1)


def env_stepper(env: Any, env_step: str) -> Callable[[np.ndarray], tuple[float, bool]]:
    """``env``'s step function for ``env_step`` (one of :data:`ENV_STEPS`)."""
    if env_step not in ENV_STEPS:
        raise EvalPlanError(f"env_step={env_step!r}; use one of {ENV_STEPS}")
    return env.lean_step if env_step == "lean" else env.step


def run_episode(env: Any, policy: SCVCPolicy, *, camera: CameraParams, seed: int, max_steps: int,
                mask: ObservationMask | None = None, record_video: bool = False, env_step: str = "lean",
                start: Callable[[], bool] | None = None) -> EpisodeResult:
    """One closed-loop episode under ``camera`` (contract in the module docstring). ``start``: None resets the env
    with the seed and places agentview at ``camera``; a callable starts the episode its own way and returns
    whether the task is already solved (then the episode takes no step)."""
    from scvc_lightning.sim.env import set_agentview

    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    step = env_stepper(env, env_step)
    if start is None:
        env.reset(seed)
        set_agentview(env, camera)
        success = False
    else:
        success = bool(start())
    policy.reset(seed)
    mask = mask or ObservationMask(MaskSpec())
    mask.reset(seed)
    frames: list[np.ndarray] = []
    actions: list[np.ndarray] = []
    plans_before, steps = policy.num_plans, 0
    while steps < max_steps and not success:
        if policy.needs_observation or record_video:
            seen = mask(observe(env, policy.needs_wrist, proprio_layout=layout_of(policy)))
            if policy.needs_observation:
                policy.plan(seen)
            if record_video:
                frames.append(video_frame(seen.scene, policy.last_plan.future_scene))
        actions.append(policy.next_action())
        _, success = step(actions[-1])
        steps += 1
    if record_video:
        predicted = policy.last_plan.future_scene if policy.last_plan is not None else None
        frames.append(video_frame(mask(observe(env, policy.needs_wrist, proprio_layout=layout_of(policy))).scene,
                                  predicted))
    return EpisodeResult(success=success, steps=steps, num_plans=policy.num_plans - plans_before, frames=frames,
                         actions=actions)


@dataclass
class EpisodeSpec:
    """One episode of a lock-step batch: where it runs and what it records (the arguments of :func:`run_episode`)."""

    env: Any
    camera: CameraParams
    seed: int
    max_steps: int
    mask: ObservationMask
    record_video: bool = False
    renderer: Any | None = None  # an env of the same task that renders this one (None: the env renders itself)
    env_step: str = "lean"  # one of ENV_STEPS
    # how the episode starts: None resets the env with the seed and places agentview at the camera; a callable
    # starts it its own way and returns whether the task is already solved (LIBERO's initial state and wait)
    start: Callable[[], bool] | None = None


@dataclass
class _Running:
    spec: EpisodeSpec
    lane: PolicyLane
    index: int
    step: Callable[[np.ndarray], tuple[float, bool]]
    steps: int = 0
    success: bool = False
    frames: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)


def run_episodes(policy: SCVCPolicy, specs: Sequence[EpisodeSpec],
                 on_done: Callable[[int, EpisodeResult], None] | None = None) -> list[EpisodeResult]:
    """Several closed-loop episodes in lock-step, each exactly as :func:`run_episode` runs it alone.

    Every episode has its own env (one per spec, none shared; it may borrow a renderer's context, see
    :func:`observe`), mask and policy lane (queue and sampler noise seeded with its episode seed). At each control
    step the episodes whose queues are empty are observed and planned in ONE batched sampler call
    (:meth:`SCVCPolicy.plan_batch`); then every running episode takes one env step. An episode starts with its
    spec's ``start`` when it has one (LIBERO-Plus: initial state and wait; already solved, it takes no step). An
    episode leaves the batch at its first success or after its ``max_steps``, and ``on_done(i, result)`` is called
    right then (so per-episode records are written as episodes finish). Per episode the order of observe, plan,
    video frame and step is that of :func:`run_episode`, so the results equal the one-at-a-time results except for
    float rounding in the batched sampler (:meth:`SCVCPolicy.plan_batch`), which moves the simulated state by as
    little and can flip a pixel of a later render now and then; closed loop, a trained policy can carry that into
    another outcome (1 episode of 100 on the competent Lift policy, docs/results.md).
    Returns the results in the order of ``specs``.
    """
    from scvc_lightning.sim.env import set_agentview

    if len({id(s.env) for s in specs}) != len(specs):
        raise ValueError("run_episodes needs one env per episode; the same env appears twice in specs")
    results: list[EpisodeResult | None] = [None] * len(specs)

    def finish(r: _Running) -> None:
        if r.spec.record_video:
            last = r.spec.mask(observe(r.spec.env, policy.needs_wrist, r.spec.renderer, layout_of(policy))).scene
            predicted = r.lane.last_plan.future_scene if r.lane.last_plan is not None else None
            r.frames.append(video_frame(last, predicted))
        results[r.index] = EpisodeResult(success=r.success, steps=r.steps, num_plans=r.lane.num_plans,
                                         frames=r.frames, actions=r.actions)
        if on_done is not None:
            on_done(r.index, results[r.index])

    running = []
    for index, spec in enumerate(specs):
        if spec.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {spec.max_steps}")
        if spec.start is None:
            spec.env.reset(spec.seed)
            set_agentview(spec.env, spec.camera)
            solved = False
        else:
            solved = bool(spec.start())
        spec.mask.reset(spec.seed)
        r = _Running(spec, policy.lane(spec.seed), index, step=env_stepper(spec.env, spec.env_step))
        if solved:  # solved before its first step: it takes none
            r.success = True
            finish(r)
        else:
            running.append(r)
    while running:
        seen: dict[int, Any] = {}
        for r in running:
            if r.lane.needs_observation or r.spec.record_video:
                seen[r.index] = r.spec.mask(observe(r.spec.env, policy.needs_wrist, r.spec.renderer,
                                                    layout_of(policy)))
        planning = [r for r in running if r.lane.needs_observation]
        if planning:
            plans = policy.plan_batch([seen[r.index] for r in planning], [r.lane.generator for r in planning])
            for r, plan in zip(planning, plans):
                r.lane.take(plan)
        still_running = []
        for r in running:
            if r.spec.record_video:
                r.frames.append(video_frame(seen[r.index].scene, r.lane.last_plan.future_scene))
            r.actions.append(r.lane.next_action())
            _, r.success = r.step(r.actions[-1])
            r.steps += 1
            if r.success or r.steps >= r.spec.max_steps:
                finish(r)
            else:
                still_running.append(r)
        running = still_running
    return results  # type: ignore[return-value]


def run_to_records(policy: SCVCPolicy, specs: Sequence[EpisodeSpec],
                   finish: Callable[[int, EpisodeResult], tuple[EpisodeRecord, list[str]]],
                   on_done: Callable[[EpisodeRecord, list[str]], None] | None = None
                   ) -> list[tuple[EpisodeRecord, list[str]]]:
    """:func:`run_episodes`, each result turned into (record, videos) by ``finish(i, result)`` as its episode ends,
    and handed to ``on_done(record, videos)`` then; returns them in the order of ``specs``."""
    done: list[tuple[EpisodeRecord, list[str]] | None] = [None] * len(specs)

    def finished(index: int, result: EpisodeResult) -> None:
        done[index] = finish(index, result)
        if on_done is not None:
            on_done(*done[index])

    run_episodes(policy, specs, on_done=finished)
    return done  # type: ignore[return-value]


def write_video(stem: Path, frames: Sequence[np.ndarray], fps: int = 20) -> list[Path]:
    """``stem.gif`` (every step, animated) and ``stem.png`` (a strip of at most 16 evenly spaced frames)."""
    from PIL import Image

    if not frames:
        raise ValueError("no frames to write")
    stem.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    gif = stem.with_suffix(".gif")
    images[0].save(gif, save_all=True, append_images=images[1:], duration=max(1, 1000 // fps), loop=0)
    picks = sorted({int(i) for i in np.linspace(0, len(frames) - 1, min(16, len(frames)))})
    strip = np.concatenate([frames[i] for i in picks], axis=1)
    png = stem.with_suffix(".png")
    Image.fromarray(strip).save(png)
    return [gif, png]


def finish_episode(cell: Any, env_task: str, result: EpisodeResult, video_dir: str | Path | None,
                   extras: dict[str, Any]) -> tuple[EpisodeRecord, list[str]]:
    """An episode's record (``extras`` plus its number of plans) and, with a ``video_dir``, its GIF and strip.

    ``cell`` is any evaluation cell (:class:`~scvc_lightning.evaluation.benchmark.Cell`); ``env_task`` is the
    simulator task it ran."""
    videos: list[str] = []
    if video_dir is not None:
        stem = Path(video_dir) / f"{cell.task_id}_trial{cell.trial:03d}"
        videos = [str(p) for p in write_video(stem, result.frames)]
    record = EpisodeRecord(task_id=cell.task_id, env_task=env_task, camera=cell.camera.as_list(), bucket=cell.bucket,
                           trial=cell.trial, seed=cell.seed, success=result.success, steps=result.steps,
                           extras={**extras, "num_plans": result.num_plans})
    return record, videos


def policy_options(config: Any) -> dict[str, Any]:
    """The :class:`SCVCPolicy` keyword arguments an eval config sets (sampling, text cache, image convention,
    proprio layout): the same for ``scvc eval``'s workers and for ``BucketedEval``."""
    return {"num_execute_steps": config.num_execute_steps, "num_sample_steps": config.num_sample_steps,
            "chunk_size": config.chunk_size, "text_cache": config.text_cache,
            "image_convention": config.image_convention, "proprio_layout": config.proprio_layout}


def load_policy(settings: WorkerSettings) -> SCVCPolicy:
    """The policy a worker evaluates: the checkpoint's weights with the config's sampling settings."""
    config = settings.config
    return SCVCPolicy.from_checkpoint(settings.ckpt, weights=config.weights, **policy_options(config))


def check_policy(policy: SCVCPolicy, mask: MaskSpec) -> None:
    """Refuse a policy the simulators cannot evaluate as asked: a wrist audit of a scene-only layout, or
    non-square images."""
    if mask.target == "wrist" and not policy.needs_wrist:
        raise EvalPlanError("mask='wrist' but this checkpoint's layout never sees the wrist camera "
                            f"(block spec frames: {[f.name for f in policy.module.block_spec.frames]}); "
                            "the wrist audit needs a wrist-enabled (cosmos_wrist) checkpoint")
    height, width = policy.image_size
    if height != width:
        raise EvalPlanError(f"the checkpoint's images are {height}x{width}; the simulator renders square images")
