"""The LIBERO-Plus environment adapter: any official camera task (or base task) by name, as a :class:`SimEnv`.

:func:`make_liberoplus_env` builds the task through the benchmark's own ``OffScreenRenderEnv``: its name parsing,
its BDDL problem class, its camera code (which compiles the moved agentview into the model) and its success
predicates. What the adapter changes, and why:

* ``use_camera_obs=False``: the benchmark would render both cameras at every step (most of a step's cost on
  CPU); we render only when the policy looks, after ``sim.forward()`` (the frame then matches the state exactly,
  method-notes "Simulation facts"), through :func:`scvc_lightning.sim.env.render`.
* ``hard_reset=False`` and ``ignore_done=True``: a reset keeps the compiled model (and the render settings), and
  the caller decides when an episode ends. The benchmark's resets are hard, and where they put the scene's
  fixtures depends on it, so the adapter takes the fixture poses of each trial from the benchmark's own reset
  sequence (:mod:`scvc_lightning.sim.liberoplus.fixtures`): the scene of trial ``k`` is the benchmark's, exactly.
* Images come in LIBERO's orientation (``orientation="libero"``: the read-out rotated 180 degrees, as LIBERO's
  evaluation feeds policies and as LIBERO-trained policies expect).

The episode start of LIBERO's evaluation is :meth:`LiberoEnv.set_init_state`: the fixtures where the benchmark's
``env.seed(0)`` and ``k + 1`` resets put them, then the benchmark's own method (load the task's recorded initial
state ``k`` of 50, forward, update its observers), then ``num_wait_steps`` no-op steps (``[0, 0, 0, 0, 0, 0,
-1]``) while the objects settle. Actions are 7-d OSC_POSE deltas in the robot base
frame, 20 Hz, as in LIBERO; proprio is LIBERO's 8-d state (eef position, eef axis-angle, gripper finger qpos),
:func:`scvc_lightning.sim.env.proprio`.

Canonical agentview poses. The benchmark places the agentview from a canonical pose hard-coded per scene type
(problem class) with the transform of :func:`scvc_lightning.cameras.perturbed_pose`; :data:`CANONICAL_AGENTVIEW`
holds those poses, so that :func:`scvc_lightning.sim.env.set_agentview` on a LIBERO env puts the camera exactly
where the benchmark's camera task of the same parameters has it (tests/sim/liberoplus).
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scvc_lightning.errors import SCVCError
from scvc_lightning.sim.env import AGENTVIEW, RenderSettings, SimEnv, seeded_global_numpy, track_live_env
from scvc_lightning.sim.liberoplus.installation import ensure_liberoplus
from scvc_lightning.sim.liberoplus.tasks import BenchmarkTask, resolve_task

DUMMY_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)  # LIBERO's no-op: arm still, gripper open
NUM_WAIT_STEPS = 10  # no-op steps after an initial state, as LIBERO's evaluation scripts take
# Per-suite step limits of the LIBERO evaluation scripts (OpenVLA-OFT, Cosmos Policy), policy steps after the wait.
MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}

_TABLETOP_Q = (0.6380177736282349, 0.3048497438430786, 0.30484986305236816, 0.6380177736282349)
_FLOOR_Q = (0.6182166934013367, 0.3432307541370392, 0.3432314395904541, 0.6182177066802979)
# problem class -> (position, quaternion w-x-y-z) of the agentview before the camera transform (benchmark code)
CANONICAL_AGENTVIEW: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "Libero_Tabletop_Manipulation": ((0.6586131746834771, 0.0, 1.6103500240372423), _TABLETOP_Q),
    "Libero_Kitchen_Tabletop_Manipulation": ((0.6586131746834771, 0.0, 1.6103500240372423), _TABLETOP_Q),
    "Libero_Kitchen_Tabletop_Manipulation_table_marble": ((0.6586131746834771, 0.0, 1.6103500240372423),
                                                          _TABLETOP_Q),
    "Libero_Study_Tabletop_Manipulation": ((0.4586131746834771, 0.0, 1.6103500240372423), _TABLETOP_Q),
    "Libero_Floor_Manipulation": ((0.8965773716836134, 5.216182733499864e-07, 0.65), _FLOOR_Q),
    "Libero_Living_Room_Tabletop_Manipulation": ((0.6065773716836134, 0.0, 0.96), _FLOOR_Q),
    "Libero_Coffee_Table_Manipulation": ((1.5, 0.0, 0.9), (0.56, 0.43, 0.43, 0.56)),
}


class LiberoPlusEnvError(SCVCError, RuntimeError):
    """A LIBERO-Plus task that cannot be used as asked; the message names the problem and the fix."""


def canonical_agentview(raw_env: Any) -> tuple[np.ndarray, np.ndarray]:
    """The canonical agentview pose of a benchmark env's scene type (its problem class or nearest base class)."""
    for cls in type(raw_env).__mro__:
        if cls.__name__ in CANONICAL_AGENTVIEW:
            p, q = CANONICAL_AGENTVIEW[cls.__name__]
            return np.array(p, dtype=np.float64), np.array(q, dtype=np.float64)
    raise LiberoPlusEnvError(f"no canonical agentview is known for the scene type {type(raw_env).__name__}; the "
                             f"camera track uses {sorted(CANONICAL_AGENTVIEW)}")


@dataclass(eq=False)
class LiberoEnv(SimEnv):
    """A LIBERO-Plus task as a :class:`SimEnv` (``task`` is the base task, so recorded states of any camera of
    it load here). ``benchmark_env`` is the benchmark's own wrapper (``OffScreenRenderEnv``)."""

    benchmark_task: BenchmarkTask | None = None
    benchmark_env: Any = None
    instruction: str = ""
    init_states: np.ndarray | None = field(default=None, repr=False)  # float64 (N, 1 + nq + nv)
    base_bddl: Any = None  # the base task's BDDL file: the key of its fixture poses (fixtures.fixture_poses)
    planned_trials: int = 1  # trials whose fixture poses are computed at once (an evaluation sets its count)

    @property
    def language(self) -> str:
        return self.instruction

    @property
    def suite(self) -> str:
        return self.benchmark_task.suite

    @property
    def num_init_states(self) -> int:
        return 0 if self.init_states is None else int(self.init_states.shape[0])

    def reset(self, seed: int) -> None:
        """A seeded reset of the benchmark env (its own object placement sampler), then a forward pass."""
        with seeded_global_numpy(seed):
            self.benchmark_env.reset()
        self.sim.forward()

    def set_init_state(self, index: int, num_wait_steps: int = NUM_WAIT_STEPS, lean_step: bool = True) -> bool:
        """Start an episode as LIBERO's evaluation does: reset, load initial state ``index`` of the benchmark's
        file for this task, then ``num_wait_steps`` no-op steps (with :meth:`lean_step`, or robosuite's own step
        when ``lean_step`` is False: the same state). Returns the success predicate afterwards."""
        if not 0 <= index < self.num_init_states:
            raise LiberoPlusEnvError(f"{self.benchmark_task.name}: initial state {index} does not exist; the "
                                     f"benchmark ships {self.num_init_states} for {self.task} (trials 0.."
                                     f"{self.num_init_states - 1})")
        self.reset(index)
        self.place_fixtures(index)
        self.benchmark_env.set_init_state(self.init_states[index])
        success = self.success()
        step = self.lean_step if lean_step else self.step
        for _ in range(num_wait_steps):
            _, success = step(np.asarray(DUMMY_ACTION))
        return success


    def place_fixtures(self, trial: int) -> None:
        """Put the scene's fixtures where the benchmark's evaluation has them in trial ``trial``."""
        from scvc_lightning.sim.liberoplus.fixtures import fixture_poses, place_fixtures

        if self.raw.fixtures_dict:
            place_fixtures(self.raw, fixture_poses(self.base_bddl, trial, num_trials=self.planned_trials))


def load_init_states(path: str | os.PathLike) -> np.ndarray:
    """A benchmark init-state file (numpy arrays in torch's zip format), loaded without unpickling code."""
    import torch
    from numpy.core.multiarray import _reconstruct

    allowed = [(_reconstruct, "numpy.core.multiarray._reconstruct"), np.ndarray, np.dtype,
               type(np.dtype(np.float64))]
    with torch.serialization.safe_globals(allowed):
        states = torch.load(path, map_location="cpu", weights_only=True)
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or states.shape[0] < 1:
        raise LiberoPlusEnvError(f"{path}: expected initial states of shape (N, 1 + nq + nv), got {states.shape}")
    return states


def make_liberoplus_env(name: str, image_size: int = 128, msaa: bool | None = False,
                        reflections: bool | None = False, seed: int = 0, classification: str | None = None
                        ) -> LiberoEnv:
    """Build the official camera task (or base task) ``name`` with an offscreen renderer at ``image_size``.

    ``msaa`` / ``reflections``: as :class:`~scvc_lightning.sim.env.RenderSettings` (off: the CPU-friendly
    default of this package); ``None`` keeps the benchmark's own setting. Unknown names and tasks of other
    perturbation categories raise the errors of :func:`~scvc_lightning.sim.liberoplus.tasks.resolve_task`.
    """
    task = resolve_task(name, classification)
    settings = RenderSettings(image_size=image_size, msaa=bool(msaa), reflections=bool(reflections))
    paths = ensure_liberoplus()
    from scvc_lightning.sim.backend import import_robosuite

    import_robosuite(probe=True)
    from liberoplus.liberoplus.envs import OffScreenRenderEnv  # noqa: E402  (after ensure_liberoplus)

    bddl = paths.bddl_files / task.suite / f"{task.name}.bddl"  # the wrapper maps a camera name to its base BDDL
    with open(os.devnull, "w") as quiet, seeded_global_numpy(seed), contextlib.redirect_stdout(quiet):
        benchmark_env = OffScreenRenderEnv(bddl_file_name=str(bddl), use_camera_obs=False, camera_heights=image_size,
                                           camera_widths=image_size, hard_reset=False, ignore_done=True,
                                           horizon=100_000)
    raw = benchmark_env.env
    model = raw.sim.model
    cam_id = model.camera_name2id(AGENTVIEW)
    if int(model.cam_bodyid[cam_id]) != 0:
        raise LiberoPlusEnvError(f"{name}: the agentview camera is attached to body {model.cam_bodyid[cam_id]}, not "
                                 "the world; the camera transform places world-fixed cameras only")
    init_path = paths.init_states / task.suite / f"{task.base_task}.pruned_init"
    env = LiberoEnv(task=task.base_task, raw=raw, settings=settings, render_enabled=True,
                    canonical_agentview=canonical_agentview(raw), agentview_id=cam_id, orientation="libero",
                    benchmark_task=task, benchmark_env=benchmark_env,
                    instruction=task.language, init_states=load_init_states(init_path),
                    base_bddl=paths.bddl_files / task.suite / f"{task.base_task}.bddl")
    expected = 1 + model.nq + model.nv
    if env.init_states.shape[1] != expected:
        raise LiberoPlusEnvError(f"{init_path}: states have {env.init_states.shape[1]} values, the env's state has "
                                 f"{expected} (1 + nq + nv); the init file does not belong to this scene")
    _apply_render_settings(env, msaa, reflections)
    track_live_env(env)
    env.reset(seed)
    return env


def _apply_render_settings(env: LiberoEnv, msaa: bool | None, reflections: bool | None) -> None:
    import mujoco

    model = env.sim.model
    context = env.sim._render_context_offscreen
    if msaa is not None:
        model.vis.quality.offsamples = 4 if msaa else 0
    model.vis.global_.offwidth = env.settings.image_size
    model.vis.global_.offheight = env.settings.image_size
    context.con.free()
    context._set_mujoco_context_and_buffers()
    if reflections is not None:
        context.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 1 if reflections else 0
