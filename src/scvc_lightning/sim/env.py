"""A small wrapper around one robosuite 1.4 manipulation env: state, cameras, renders and proprio.

This package is the only one that imports robosuite or MuJoCo. The env is a Panda arm with the ``OSC_POSE``
controller (delta end-effector pose in the robot base frame, 20 Hz), no camera observations (we render ourselves,
after ``sim.forward()``, which makes a restored state re-render bitwise; method-notes "Simulation facts") and
``hard_reset=False`` so that the MuJoCo model, its offscreen context and the cached canonical camera survive
``reset``.

Rendering cost on CPU (Mesa llvmpipe) is a fixed per-frame cost; MSAA and table reflections roughly halve the
frame rate each, so both default to off (:class:`RenderSettings`).
"""

from __future__ import annotations

import atexit
import contextlib
import math
import weakref
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from scvc_lightning.cameras import CameraParams, perturbed_pose
from scvc_lightning.sim.backend import import_robosuite

AGENTVIEW = "agentview"
WRIST = "robot0_eye_in_hand"
PROPRIO_DIM = 8  # eef position (3), eef axis-angle (3), gripper finger qpos (2)

# Supported tasks: robosuite env name -> language instruction given to the policy.
TASKS: dict[str, str] = {
    "Lift": "lift the red cube",
    "Stack": "stack the red cube on top of the green cube",
    "PickPlaceCan": "pick up the can and place it in its bin",
}


@dataclass(frozen=True)
class RenderSettings:
    """Offscreen render settings; defaults measured for throughput on CPU (method-notes, ~70 vs ~25 frames/s).

    ``image_size``: square side in pixels. ``msaa``: multisample anti-aliasing (MuJoCo ``offsamples`` 4 vs 0).
    ``reflections``: reflective materials (the metal table legs, the floor) rendered with a mirror pass.
    """

    image_size: int = 64
    msaa: bool = False
    reflections: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.image_size, int) or not 8 <= self.image_size <= 2048:
            raise ValueError(f"RenderSettings.image_size must be an int in [8, 2048], got {self.image_size!r}")


@dataclass(eq=False)
class SimEnv:
    """A robosuite env plus what this package caches about it.

    ``canonical_agentview``: the task's own agentview (position (3,), quaternion (4,) w-x-y-z) read from the model
    at construction; every :func:`set_agentview` starts from it, so cameras never compound.
    """

    task: str
    raw: Any  # robosuite.environments.ManipulationEnv
    settings: RenderSettings
    render_enabled: bool
    canonical_agentview: tuple[np.ndarray, np.ndarray]
    agentview_id: int
    orientation: str = "upright"  # or "libero": rotated 180 degrees from the GL read-out (see render)
    _lean: Any = field(default=None, init=False, repr=False)  # the LeanStepper, built at the first lean_step

    @property
    def sim(self) -> Any:
        return self.raw.sim

    @property
    def language(self) -> str:
        return TASKS[self.task]

    def reset(self, seed: int) -> None:
        """Reset to the seeded initial state of this task (object placement and robot joint noise)."""
        with seeded_global_numpy(seed):
            self.raw.reset()
        self.sim.forward()

    def step(self, action: np.ndarray) -> tuple[float, bool]:
        """Apply one 7-d OSC_POSE action (clipped to [-1, 1] by robosuite); returns (reward, success)."""
        _, reward, _, _ = self.raw.step(_osc_action(action))
        return float(reward), bool(self.raw._check_success())

    def lean_step(self, action: np.ndarray) -> tuple[float, bool]:
        """:meth:`step` without robosuite's per-substep bookkeeping: the same state bit for bit, in about a third
        of the time (:mod:`scvc_lightning.sim.lean_step`); what evaluation steps its envs with by default."""
        action = _osc_action(action)
        if self._lean is None:
            from scvc_lightning.sim.lean_step import LeanStepper

            self._lean = LeanStepper(self.raw)
        return self._lean.step(action)

    def success(self) -> bool:
        return bool(self.raw._check_success())

    def close(self) -> None:
        """Free the GL context first (idempotent), then the MuJoCo sim."""
        context = getattr(self.raw.sim, "_render_context_offscreen", None) if self.raw.sim is not None else None
        if context is not None:
            context.con.free()
            context.gl_ctx.free()
        if self.raw.sim is not None:
            self.raw.close()


def _osc_action(action: np.ndarray) -> np.ndarray:
    action = np.asarray(action, dtype=np.float64)
    if action.shape != (7,):
        raise ValueError(f"actions are 7-d OSC_POSE deltas (dx, dy, dz, dax, day, daz, gripper), got {action.shape}")
    return action


_LIVE_ENVS: "weakref.WeakSet[SimEnv]" = weakref.WeakSet()
_EXIT_HOOK_REGISTERED = False


def _close_live_envs() -> None:
    # robosuite terminates the EGL display at exit before garbage collection frees the contexts, which then
    # print EGL_NOT_INITIALIZED tracebacks; atexit runs hooks last-in first-out, so this one runs before it.
    for env in list(_LIVE_ENVS):
        with contextlib.suppress(Exception):
            env.close()


def track_live_env(env: SimEnv) -> None:
    """Close ``env`` at interpreter exit, before robosuite terminates the EGL display (call it once the env's
    render context exists, so that the exit hook is registered after robosuite's own and runs before it)."""
    global _EXIT_HOOK_REGISTERED
    _LIVE_ENVS.add(env)
    if not _EXIT_HOOK_REGISTERED:
        atexit.register(_close_live_envs)
        _EXIT_HOOK_REGISTERED = True


@contextlib.contextmanager
def seeded_global_numpy(seed: int) -> Iterator[None]:
    """Run the block with the global numpy RNG seeded by ``seed``, then restore its previous state."""
    # robosuite 1.4 draws placements and joint noise from the global numpy RNG; seed it, then give it back.
    saved = np.random.get_state()
    np.random.seed(int(seed) % 2**32)
    try:
        yield
    finally:
        np.random.set_state(saved)


def make_env(
    task: str,
    image_size: int = 64,
    render: bool = True,
    msaa: bool = False,
    reflections: bool = False,
    horizon: int = 500,
    seed: int = 0,
) -> SimEnv:
    """Build a Panda + OSC_POSE env for ``task`` (one of :data:`TASKS`), reset with ``seed``.

    ``render=False`` builds no GL context (for recording episodes only). ``horizon`` bounds ``env.step`` calls;
    ``ignore_done`` is on, so the caller decides when an episode ends.
    """
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; supported tasks are {sorted(TASKS)}")
    settings = RenderSettings(image_size=image_size, msaa=msaa, reflections=reflections)
    suite = import_robosuite(probe=render)
    from robosuite.controllers import load_controller_config

    controller = load_controller_config(default_controller="OSC_POSE")
    with seeded_global_numpy(seed):
        raw = suite.make(
            task,
            robots="Panda",
            controller_configs=controller,
            has_renderer=False,
            has_offscreen_renderer=False,  # the render context is built once, at our settings, below
            use_camera_obs=False,
            use_object_obs=True,
            reward_shaping=False,
            control_freq=20,
            horizon=horizon,
            ignore_done=True,
            hard_reset=False,
        )
    model = raw.sim.model
    cam_id = model.camera_name2id(AGENTVIEW)
    if int(model.cam_bodyid[cam_id]) != 0:
        raise RuntimeError(f"{task}: the {AGENTVIEW} camera is attached to body {model.cam_bodyid[cam_id]}, "
                           "not the world; writing cam_pos/cam_quat would not place it in world coordinates")
    canonical = (np.array(model.cam_pos[cam_id], dtype=np.float64), np.array(model.cam_quat[cam_id], dtype=np.float64))
    env = SimEnv(task=task, raw=raw, settings=settings, render_enabled=render,
                 canonical_agentview=canonical, agentview_id=cam_id)
    if render:
        _apply_render_settings(env)
        track_live_env(env)
    env.reset(seed)
    return env


def _apply_render_settings(env: SimEnv) -> None:
    """Build the offscreen render context at our settings, as robosuite would build its own at reset.

    The MSAA sample count and the framebuffer size are baked into the MjrContext, so they are set in the model
    first; a framebuffer the size of the image avoids clearing robosuite's default 640x480 buffer every frame.
    Building the context once (instead of robosuite's default and then a rebuilt one) saves about a second per env
    on CPU (Mesa llvmpipe), where uploading the model's meshes and textures is most of the construction time.
    """
    import mujoco
    from robosuite.utils.binding_utils import MjRenderContextOffscreen

    raw, model = env.raw, env.sim.model
    model.vis.quality.offsamples = 4 if env.settings.msaa else 0
    model.vis.global_.offwidth = env.settings.image_size
    model.vis.global_.offheight = env.settings.image_size
    context = MjRenderContextOffscreen(env.sim, device_id=raw.render_gpu_device_id)  # registers with env.sim
    # what robosuite's _reset_internal sets on its context (and sets again at every reset, now that it has one)
    raw.has_offscreen_renderer = True
    context.vopt.geomgroup[0] = 1 if raw.render_collision_mesh else 0
    context.vopt.geomgroup[1] = 1 if raw.render_visual_mesh else 0
    context.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 1 if env.settings.reflections else 0


def get_state(env: SimEnv) -> np.ndarray:
    """The flattened MuJoCo state [time, qpos, qvel] (float64, (1 + nq + nv,)), robosuite's own layout."""
    return np.asarray(env.sim.get_state().flatten(), dtype=np.float64).copy()


def restore_state(env: SimEnv, state: np.ndarray) -> None:
    """Load a flattened state and run ``sim.forward()`` so positions, cameras and contacts match it.

    The controller's internal goal is not part of the state: it is for re-rendering, not for resuming control.
    """
    state = np.asarray(state, dtype=np.float64)
    expected = 1 + env.sim.model.nq + env.sim.model.nv
    if state.shape != (expected,):
        raise ValueError(f"{env.task}: a flattened state has shape ({expected},) = 1 + nq + nv, got {state.shape}; "
                         "was it recorded from another task?")
    env.sim.set_state_from_flattened(state)
    env.sim.forward()


def set_agentview(env: SimEnv, params: CameraParams) -> tuple[np.ndarray, np.ndarray]:
    """Place ``agentview`` at ``perturbed_pose(p0, q0, params)`` from the task's canonical pose; then forward.

    The pose lives in the model, not the state (camera-geometry.md), so it persists across
    :func:`restore_state`. Returns the (position, quaternion) written.
    """
    p0, q0 = env.canonical_agentview
    position, quaternion = perturbed_pose(p0, q0, params)
    model = env.sim.model
    model.cam_pos[env.agentview_id] = position
    model.cam_quat[env.agentview_id] = quaternion
    env.sim.forward()
    return position, quaternion


def render(env: SimEnv, camera: str = AGENTVIEW) -> np.ndarray:
    """Render ``camera`` at the configured size as uint8 (H, W, 3) in the env's ``orientation``.

    MuJoCo reads pixels with the OpenGL origin at the bottom-left, so rows come bottom-up; this is the one place
    in the package that flips them. ``"upright"``: rows flipped (row 0 is the top of the image). ``"libero"``: rows
    and columns flipped, the 180-degree rotation of the read-out that LIBERO's evaluation applies to every camera
    (``obs["agentview_image"][::-1, ::-1]``) and that LIBERO-trained policies expect.
    """
    if not env.render_enabled:
        raise RuntimeError(f"{env.task}: this env was built with render=False; build it with make_env(..., render=True)")
    size = env.settings.image_size
    # robosuite renders with whichever GL context is current; with several envs in one process (evaluation lanes,
    # several tasks per worker) that is the last one built, and another env's context draws the wrong scene.
    env.sim._render_context_offscreen.gl_ctx.make_current()
    image = env.sim.render(width=size, height=size, camera_name=camera)
    return np.ascontiguousarray(image[::-1, ::-1] if env.orientation == "libero" else image[::-1])


def render_with(renderer: SimEnv, env: SimEnv, camera: str = AGENTVIEW) -> np.ndarray:
    """``render(env, camera)`` drawn by ``renderer``'s render context, so that ``env`` needs none (``render=False``).

    ``renderer`` is an env of the same task at the same render settings: its context holds the same meshes and
    textures, and the scene is built from ``env``'s own model and data (its state, its agentview pose), so the image
    is bit for bit the one ``env`` would render with a context of its own (``tests/sim/test_env.py``). A render
    context costs about 0.6 s and 200 MiB on CPU (Mesa llvmpipe), so the envs of evaluation lanes share one.
    """
    if (renderer.task, renderer.settings, renderer.orientation) != (env.task, env.settings, env.orientation):
        raise ValueError(f"render_with: the renderer is {renderer.task} at {renderer.settings} "
                         f"({renderer.orientation}), the env {env.task} at {env.settings} ({env.orientation}); a "
                         "renderer draws envs of its own task and render settings only")
    if not renderer.render_enabled:
        raise RuntimeError(f"{renderer.task}: the renderer was built with render=False; build it with render=True")
    context = renderer.sim._render_context_offscreen
    own = context.model, context.data
    context.model, context.data = env.sim.model, env.sim.data  # what robosuite's context builds its scene from
    try:
        return render(renderer, camera)
    finally:
        context.model, context.data = own


def quat_xyzw_to_axis_angle(quat: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) of an (x, y, z, w) quaternion, robosuite's convention (angle 2 acos(w), no sign flip).

    This matches the proprio of LIBERO and Cosmos Policy (robosuite ``quat2axisangle`` on ``eef_quat``).
    """
    q = np.asarray(quat, dtype=np.float64)
    w = min(max(float(q[3]), -1.0), 1.0)
    den = math.sqrt(1.0 - w * w)
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return q[:3] * 2.0 * math.acos(w) / den


def proprio(env: SimEnv) -> np.ndarray:
    """float32 (8,): eef position (world, m), eef orientation as axis-angle, the two gripper finger qpos."""
    robot = env.raw.robots[0]
    data = env.sim.data
    eef_pos = np.array(data.site_xpos[robot.eef_site_id], dtype=np.float64)
    wxyz = np.array(data.get_body_xquat(robot.robot_model.eef_name), dtype=np.float64)
    axis_angle = quat_xyzw_to_axis_angle(np.concatenate([wxyz[1:], wxyz[:1]]))
    gripper = np.array([data.qpos[i] for i in robot._ref_gripper_joint_pos_indexes], dtype=np.float64)
    return np.concatenate([eef_pos, axis_angle, gripper]).astype(np.float32)
