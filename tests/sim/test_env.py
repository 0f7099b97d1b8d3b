"""The env wrapper: camera placement, upright renders, bitwise re-rendering, proprio, the GL error."""

from __future__ import annotations

import ctypes.util
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from scvc_lightning.cameras import NOMINAL, CameraParams, perturbed_pose, quat_to_matrix

pytestmark = pytest.mark.sim

CAMERAS = [
    NOMINAL,
    CameraParams(azimuth=30.0, elevation=15.0),
    CameraParams(azimuth=-62.0),
    CameraParams(scale=175.0),
    CameraParams(endpoint_yaw=10.0, endpoint_pitch=-6.0),
]


@pytest.mark.parametrize("params", CAMERAS, ids=str)
def test_agentview_placement_matches_perturbed_pose(lift_env, params):
    from scvc_lightning.sim.env import set_agentview

    p0, q0 = lift_env.canonical_agentview
    expected_pos, expected_quat = perturbed_pose(p0, q0, params)
    set_agentview(lift_env, CameraParams(azimuth=45.0))  # a previous placement must not compound
    set_agentview(lift_env, params)
    cam = lift_env.agentview_id
    np.testing.assert_array_equal(lift_env.sim.model.cam_pos[cam], expected_pos)
    np.testing.assert_array_equal(lift_env.sim.model.cam_quat[cam], expected_quat)
    # after the forward pass MuJoCo's own world pose of the camera agrees (the world-fixed camera)
    np.testing.assert_allclose(lift_env.sim.data.cam_xpos[cam], expected_pos, atol=1e-12)
    np.testing.assert_allclose(lift_env.sim.data.cam_xmat[cam].reshape(3, 3), quat_to_matrix(expected_quat),
                               atol=1e-9)


def test_canonical_pose_is_robosuite_lift_agentview(lift_env):
    # robosuite 1.4 table arena: <camera name="agentview" pos="0.5 0 1.35" quat="0.653 0.271 0.271 0.653">
    p0, q0 = lift_env.canonical_agentview
    np.testing.assert_allclose(p0, [0.5, 0.0, 1.35])
    np.testing.assert_allclose(q0, [0.65309797, 0.27104066, 0.27104066, 0.65309797], atol=1e-7)


def _red_centroid(image: np.ndarray) -> tuple[float, float]:
    img = image.astype(int)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    rows, cols = np.nonzero((r > 1.8 * g) & (r > 1.8 * b) & (r - g > 20))
    assert rows.size >= 5, "the red cube is not visible in the render"
    return rows.mean() + 0.5, cols.mean() + 0.5  # pixel centres


def _project(env, point: np.ndarray, size: int) -> tuple[float, float]:
    """Pinhole projection with MuJoCo's camera convention (looks along -z, +y up), row 0 at the TOP."""
    cam = env.agentview_id
    rot = env.sim.data.cam_xmat[cam].reshape(3, 3)
    local = rot.T @ (point - env.sim.data.cam_xpos[cam])
    focal = (size / 2) / math.tan(math.radians(env.sim.model.cam_fovy[cam]) / 2)
    return size / 2 - focal * local[1] / -local[2], size / 2 + focal * local[0] / -local[2]


@pytest.mark.parametrize("params", [NOMINAL, CameraParams(endpoint_pitch=10.0), CameraParams(endpoint_yaw=10.0),
                                    CameraParams(azimuth=30.0, elevation=15.0)], ids=str)
def test_render_is_upright_and_where_the_camera_model_says(lift_env, params):
    from scvc_lightning.sim.env import render, set_agentview

    lift_env.reset(3)
    set_agentview(lift_env, params)
    image = render(lift_env)
    assert image.shape == (64, 64, 3) and image.dtype == np.uint8
    cube = np.array(lift_env.sim.data.body_xpos[lift_env.raw.cube_body_id])
    row, col = _project(lift_env, cube, 64)
    seen_row, seen_col = _red_centroid(image)
    assert abs(seen_row - row) < 1.0 and abs(seen_col - col) < 1.0
    if abs(row - 32) > 5:  # the un-flipped OpenGL buffer would put the cube at the mirrored row
        flipped_row, _ = _red_centroid(image[::-1])
        assert abs(flipped_row - row) > 4.0


def test_upper_image_is_background_lower_is_table(lift_env):
    from scvc_lightning.sim.env import render, set_agentview

    lift_env.reset(0)
    set_agentview(lift_env, NOMINAL)
    image = render(lift_env).astype(float)
    # the white table fills the bottom of an upright agentview; the top shows the far floor and walls
    assert image[-8:].mean() > 200 > image[:4].mean()


def test_restored_state_rerenders_bitwise(lift_env):
    from scvc_lightning.sim.env import render, restore_state, set_agentview
    from scvc_lightning.sim.episodes import record_episode
    from scvc_lightning.sim.experts import make_expert

    set_agentview(lift_env, NOMINAL)
    episode = record_episode(lift_env, make_expert("Lift"), kind="demo", index=0, seed=11, max_steps=60,
                             record_frames=True)
    assert episode.frames.shape == (episode.num_steps + 1, 64, 64, 3)
    lift_env.reset(99)  # move far away from the recorded states first
    for t in (0, episode.num_steps // 2, episode.num_steps):
        restore_state(lift_env, episode.states[t])
        np.testing.assert_array_equal(render(lift_env), episode.frames[t])
    assert not np.array_equal(episode.frames[0], episode.frames[-1])  # the frames do show motion


def test_restore_state_rejects_another_tasks_state(lift_env):
    from scvc_lightning.sim.env import restore_state

    with pytest.raises(ValueError, match="another task"):
        restore_state(lift_env, np.zeros(3))


def test_proprio_matches_robosuite_observables(lift_env):
    from robosuite.utils.transform_utils import quat2axisangle

    from scvc_lightning.sim.env import proprio

    lift_env.reset(5)
    for _ in range(5):
        lift_env.step(np.array([0.5, -0.3, 0.2, 0.1, 0.0, 0.2, 1.0]))
    lift_env.sim.forward()
    obs = lift_env.raw._get_observations(force_update=True)
    q = proprio(lift_env)
    assert q.shape == (8,) and q.dtype == np.float32
    np.testing.assert_allclose(q[:3], obs["robot0_eef_pos"], atol=1e-6)
    np.testing.assert_allclose(q[3:6], quat2axisangle(obs["robot0_eef_quat"].copy()), atol=1e-5)
    np.testing.assert_allclose(q[6:], obs["robot0_gripper_qpos"], atol=1e-6)


def test_wrist_camera_renders_and_ignores_agentview_moves(lift_env):
    from scvc_lightning.sim.env import WRIST, render, set_agentview

    lift_env.reset(0)
    set_agentview(lift_env, NOMINAL)
    wrist_nominal = render(lift_env, WRIST)
    set_agentview(lift_env, CameraParams(azimuth=40.0))
    np.testing.assert_array_equal(render(lift_env, WRIST), wrist_nominal)
    assert wrist_nominal.std() > 5  # not a blank frame


def _robosuite_default_render_context(env) -> None:
    """The reference construction: robosuite's own offscreen context (its defaults, as it builds it at reset),
    then rebuilt with our framebuffer size and sample count (what make_env did before building it once)."""
    import mujoco
    from robosuite.utils.binding_utils import MjRenderContextOffscreen

    context = MjRenderContextOffscreen(env.sim, device_id=env.raw.render_gpu_device_id)
    context.vopt.geomgroup[0] = 1 if env.raw.render_collision_mesh else 0
    context.vopt.geomgroup[1] = 1 if env.raw.render_visual_mesh else 0
    model = env.sim.model
    model.vis.quality.offsamples = 0
    model.vis.global_.offwidth = model.vis.global_.offheight = env.settings.image_size
    context.con.free()
    context._set_mujoco_context_and_buffers()
    context.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    env.render_enabled = True


@pytest.mark.slow
def test_render_context_built_once_renders_like_robosuites_default(lift_env):
    """make_env builds one render context at our settings; the images equal those of robosuite's default context
    rebuilt at those settings, bit for bit, and stay right when several envs (several tasks) share a process."""
    from scvc_lightning.sim.env import WRIST, make_env, render, set_agentview

    reference = make_env("Lift", image_size=64, render=False, seed=0)
    _robosuite_default_render_context(reference)
    other_task = make_env("Stack", image_size=64, seed=0)  # built last: its GL context is the current one
    actions = np.random.default_rng(4).uniform(-1, 1, size=(30, 7))
    frames = []
    for env in (lift_env, reference, lift_env):
        env.reset(3)
        set_agentview(env, CameraParams(azimuth=25.0, elevation=10.0))
        images = []
        for t, action in enumerate(actions):
            env.step(action)
            if t % 10 == 0:
                env.sim.forward()
                images += [render(env), render(env, WRIST), render(other_task)]
        frames.append(np.stack(images))
    np.testing.assert_array_equal(frames[0], frames[1])
    np.testing.assert_array_equal(frames[0], frames[2])
    assert not np.array_equal(frames[0][0], frames[0][2])  # the Stack scene is another image
    reference.close()
    other_task.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", ["Lift", "Stack", "PickPlaceCan"])
def test_a_renderer_draws_a_blind_env_as_it_would_draw_itself(task):
    """render_with(renderer, env) equals env's own render bit for bit, for its state and its camera."""
    from scvc_lightning.sim.env import WRIST, make_env, render, render_with, set_agentview

    renderer, seeing, blind = (make_env(task, image_size=32, render=r, seed=0) for r in (True, True, False))
    actions = np.random.default_rng(5).uniform(-1, 1, size=(12, 7))
    for env in (seeing, blind):
        env.reset(8)
        set_agentview(env, CameraParams(azimuth=-40.0, scale=120.0))
        for action in actions:
            env.step(action)
        env.sim.forward()
    renderer.reset(1)  # another state and the nominal camera: none of it may show
    for camera in ("agentview", WRIST):
        own = render(seeing, camera)
        np.testing.assert_array_equal(render_with(renderer, blind, camera), own)
        np.testing.assert_array_equal(render_with(renderer, seeing, camera), own)
    assert not np.array_equal(render(renderer), render(seeing))  # the renderer's own view is untouched
    with pytest.raises(RuntimeError, match="built with render=False"):
        render(blind)
    other = make_env("Lift" if task != "Lift" else "Stack", image_size=32, render=False)
    with pytest.raises(ValueError, match="draws envs of its own task and render settings only"):
        render_with(renderer, other)
    for env in (renderer, seeing, blind, other):
        env.close()


@pytest.mark.skipif(ctypes.util.find_library("OSMesa") is not None,
                    reason="libOSMesa is installed here, so MUJOCO_GL=osmesa is not a broken backend")
def test_broken_gl_backend_gives_one_clear_error(tmp_path):
    env = {**os.environ, "MUJOCO_GL": "osmesa"}
    env.pop("PYOPENGL_PLATFORM", None)
    code = ("from scvc_lightning.sim.env import make_env\n"
            "from scvc_lightning.sim.backend import RenderBackendError\n"
            "try:\n    make_env('Lift')\nexcept RenderBackendError as e:\n    print('CAUGHT', e)\n")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert "CAUGHT" in out.stdout, out.stderr[-2000:]
    assert "MUJOCO_GL='osmesa'" in out.stdout and "libosmesa6" in out.stdout and "libegl1" in out.stdout
    config = tmp_path / "render.yaml"
    config.write_text(f"output_dir: {tmp_path / 'shards'}\nwork_dir: {tmp_path / 'work'}\ncameras: {{carve: default}}\n")
    cli = subprocess.run([sys.executable, "-m", "scvc_lightning.cli", "render", "--config", str(config),
                          "--no-progress"], env=env, capture_output=True, text=True, timeout=120)
    assert cli.returncode == 2
    assert "MUJOCO_GL" in cli.stderr and "Traceback" not in cli.stderr, cli.stderr[-2000:]
