"""The adapter's scene and image are the benchmark's own evaluation build, at the benchmark's render settings.

The reference is built exactly as LIBERO's (and LIBERO-Plus's) evaluation builds a task: ``OffScreenRenderEnv`` with
its defaults (hard resets, 128 px cameras, its own MSAA and reflections), ``env.seed(0)``, then per trial
``env.reset()`` and ``env.set_init_state(init_states[k])``. Nothing is copied from the adapter into it. Compared:
every fixture's pose, the whole simulator state, the agentview pose and the agentview image (the benchmark's
observation is in the GL read-out orientation; the adapter's in LIBERO's, rotated 180 degrees).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from liberoplus_testing import ONE_PER_SUITE

pytestmark = [pytest.mark.sim, pytest.mark.slow]

# One camera task per suite; libero_spatial's has the drawer cabinet and the stove whose placement the adapter got
# wrong before it took the benchmark's fixture poses (2.2 mm and 6.8 mm, 7.9% of the agentview pixels).
TASKS = {
    "libero_spatial": "pick_up_the_black_bowl_in_the_top_drawer_of_the_wooden_cabinet_and_place_it_on_the_plate"
                      "_view_64_0_100_0_0_initstate_0",
    "libero_object": ONE_PER_SUITE["libero_object"],
    "libero_goal": ONE_PER_SUITE["libero_goal"],
    "libero_10": ONE_PER_SUITE["libero_10"],  # turn on the stove: a stove and a moka pot
}


@pytest.fixture(scope="module")
def fresh_cache(tmp_path_factory):
    """An empty fixture-pose cache: the poses are computed from the benchmark's resets in this test."""
    from scvc_lightning.sim.liberoplus import fixtures

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SCVC_CACHE_DIR", str(tmp_path_factory.mktemp("scvc_cache")))
        fixtures._MEMORY.clear()
        yield
        fixtures._MEMORY.clear()


def _benchmark_trials(name: str, trials: int):
    """What the benchmark's own evaluation has in trials 0..trials-1: fixture poses, state, camera, image."""
    from liberoplus.liberoplus.envs import OffScreenRenderEnv

    from scvc_lightning.sim.liberoplus.env import load_init_states
    from scvc_lightning.sim.liberoplus.installation import ensure_liberoplus
    from scvc_lightning.sim.liberoplus.tasks import resolve_task

    paths = ensure_liberoplus()
    task = resolve_task(name)
    init_states = load_init_states(paths.init_states / task.suite / f"{task.base_task}.pruned_init")
    env = OffScreenRenderEnv(bddl_file_name=str(paths.bddl_files / task.suite / f"{name}.bddl"))
    out = []
    try:
        env.seed(0)
        for k in range(trials):
            # the benchmark renders into whichever GL context is current (robosuite never makes its own current)
            env.sim._render_context_offscreen.gl_ctx.make_current()
            env.reset()
            env.sim._render_context_offscreen.gl_ctx.make_current()
            obs = env.set_init_state(init_states[k])
            raw, model = env.env, env.sim.model
            poses = {f: (model.body_pos[model.body_name2id(o.root_body)].copy(),
                         model.body_quat[model.body_name2id(o.root_body)].copy()) for f, o in raw.fixtures_dict.items()}
            cam = model.camera_name2id("agentview")
            out.append({"fixtures": poses, "state": env.sim.get_state().flatten().copy(),
                        "camera": (model.cam_pos[cam].copy(), model.cam_quat[cam].copy()),
                        "image": obs["agentview_image"].copy(), "size": obs["agentview_image"].shape[0]})
    finally:
        context = env.sim._render_context_offscreen
        context.con.free()
        context.gl_ctx.free()
        env.close()
    return out


@pytest.mark.parametrize("suite", sorted(TASKS))
def test_the_adapters_scene_and_image_are_the_benchmarks(suite, liberoplus_paths, fresh_cache):
    from scvc_lightning.evaluation.rollout import observe
    from scvc_lightning.sim.liberoplus.env import make_liberoplus_env

    name = TASKS[suite]
    trials = 2 if suite == "libero_spatial" else 1  # trial 1's fixtures stand 10-13 mm from trial 0's there
    reference = _benchmark_trials(name, trials)
    env = make_liberoplus_env(name, image_size=reference[0]["size"], msaa=None, reflections=None)
    env.planned_trials = trials
    try:
        if suite == "libero_spatial":
            assert {"wooden_cabinet_1", "flat_stove_1"} <= set(reference[0]["fixtures"])
        for k, ref in enumerate(reference):
            env.set_init_state(k, num_wait_steps=0)
            model = env.sim.model
            for fixture, (pos, quat) in ref["fixtures"].items():
                body = model.body_name2id(env.raw.fixtures_dict[fixture].root_body)
                np.testing.assert_array_equal(model.body_pos[body], pos, err_msg=f"{suite} trial {k}: {fixture}")
                np.testing.assert_array_equal(model.body_quat[body], quat, err_msg=f"{suite} trial {k}: {fixture}")
            np.testing.assert_array_equal(env.sim.get_state().flatten(), ref["state"])
            cam = model.camera_name2id("agentview")
            np.testing.assert_array_equal(model.cam_pos[cam], ref["camera"][0])
            np.testing.assert_array_equal(model.cam_quat[cam], ref["camera"][1])
            seen = observe(env, with_wrist=False).scene
            differing = float((seen != ref["image"][::-1, ::-1]).any(-1).mean())
            assert differing == 0.0, f"{suite} trial {k}: {100 * differing:.2f}% of the agentview pixels differ"
        if suite == "libero_spatial":
            moved = max(float(np.abs(reference[1]["fixtures"][f][0] - reference[0]["fixtures"][f][0]).max())
                        for f in reference[0]["fixtures"])
            assert moved > 1e-3  # the check of trial 1 can fail: its fixtures stand elsewhere than trial 0's
    finally:
        env.close()


def test_the_fixture_cache_is_the_benchmarks_sequence_from_its_seed(liberoplus_paths, tmp_path, monkeypatch):
    """A trial beyond the cached ones recomputes the whole sequence from seed(0): the cached trials stay the same,
    and they are read back from the file by a new process (the in-memory copy cleared)."""
    from scvc_lightning.sim.liberoplus import fixtures
    from scvc_lightning.sim.liberoplus.tasks import resolve_task

    task = resolve_task(TASKS["libero_goal"])
    bddl = liberoplus_paths.bddl_files / task.suite / f"{task.base_task}.bddl"
    monkeypatch.setenv("SCVC_CACHE_DIR", str(tmp_path))
    fixtures._MEMORY.clear()
    first = [fixtures.fixture_poses(bddl, k, num_trials=2) for k in range(2)]
    assert first[0] != first[1]  # each reset places them anew
    (cached,) = (tmp_path / "liberoplus_fixtures").glob("*.json")
    fixtures._MEMORY.clear()
    assert [fixtures.fixture_poses(bddl, k) for k in range(2)] == first  # from the file
    fixtures._MEMORY.clear()
    longer = fixtures.fixture_poses(bddl, 3)  # recomputed from the seed: max(3 + 1, 2 x 2) trials
    assert [fixtures.fixture_poses(bddl, k) for k in range(2)] == first and longer != first[1]
    assert len(json.loads(cached.read_text())["trials"]) == 4
