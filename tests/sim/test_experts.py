"""Scripted experts: seeded success, base-frame actions, reproducible noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def blind_envs():
    from scvc_lightning.sim.env import make_env

    envs = {task: make_env(task, render=False) for task in ("Lift", "Stack", "PickPlaceCan")}
    yield envs
    for env in envs.values():
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("task,num_episodes", [("Lift", 5), ("Stack", 4), ("PickPlaceCan", 3)])
def test_expert_succeeds_on_seeded_episodes(blind_envs, task, num_episodes):
    from scvc_lightning.sim.episodes import episode_seed, record_episode
    from scvc_lightning.sim.experts import make_expert

    env = blind_envs[task]
    successes = [
        record_episode(env, make_expert(task), kind="demo", index=i, seed=episode_seed(0, task, "demo", i),
                       max_steps=250).success
        for i in range(num_episodes)
    ]
    # the >= 90% bar, on a handful of seeds: every one of them must succeed
    assert all(successes), f"{task}: {successes}"


def test_position_actions_move_the_gripper_along_base_frame_axes(blind_envs):
    """OSC_POSE deltas are base-frame displacements (method-notes: ~1 cm per unit per step, ~86 x identity)."""
    from scvc_lightning.sim.servo import base_rotation, eef_pose

    env = blind_envs["Lift"]
    np.testing.assert_allclose(base_rotation(env), np.eye(3), atol=1e-9)
    for axis in range(3):
        env.reset(1)
        start, _ = eef_pose(env)
        action = np.zeros(7)
        action[axis] = 0.5
        for _ in range(10):
            env.step(action)
        moved = eef_pose(env)[0] - start
        assert moved[axis] > 0.03  # ~0.5 cm per step once the controller is moving
        assert np.linalg.norm(np.delete(moved, axis)) < 0.25 * moved[axis]


def test_grasp_yaw_offset_is_smallest_aligning_turn():
    from scvc_lightning.sim.experts import grasp_yaw_offset

    quarter = math.pi / 2
    assert grasp_yaw_offset(0.3, 0.1) == pytest.approx(0.2)
    assert grasp_yaw_offset(0.1 + quarter, 0.1) == pytest.approx(0.0, abs=1e-12)  # a cube face a quarter turn on
    assert grasp_yaw_offset(1.2, 0.0) == pytest.approx(1.2 - quarter)  # turn back rather than 69 degrees forward
    for obj in np.linspace(-3, 3, 13):
        off = grasp_yaw_offset(obj, 0.4)
        assert -quarter / 2 <= off <= quarter / 2
        assert math.isclose(math.remainder(obj - 0.4 - off, quarter), 0.0, abs_tol=1e-9)


def test_noisy_expert_is_reproducible_and_noisy(blind_envs):
    from scvc_lightning.sim.experts import NoisyExpert, make_expert

    env = blind_envs["Lift"]

    def actions(expert, num=5):
        env.reset(2)
        expert.reset(env)
        out = []
        for _ in range(num):
            a = expert.act(env)
            out.append(a)
            env.step(a)
        return np.array(out)

    clean = actions(make_expert("Lift"))
    first = actions(NoisyExpert(make_expert("Lift"), noise_std=0.3, seed=7))
    again = actions(NoisyExpert(make_expert("Lift"), noise_std=0.3, seed=7))
    other = actions(NoisyExpert(make_expert("Lift"), noise_std=0.3, seed=8))
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
    assert np.abs(first[:, :6] - clean[:, :6]).max() > 0.05
    np.testing.assert_array_equal(first[:, 6], clean[:, 6])  # the gripper command stays clean
    assert np.all(np.abs(first) <= 1.0)
    with pytest.raises(ValueError, match="noise_std"):
        NoisyExpert(make_expert("Lift"), noise_std=-1.0)


def test_make_expert_names_the_libero_expert_for_other_tasks():
    from scvc_lightning.sim.experts import make_expert

    with pytest.raises(ValueError, match="LiberoPickPlaceExpert"):
        make_expert("pick_up_the_alphabet_soup_and_place_it_in_the_basket")
