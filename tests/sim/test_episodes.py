"""Episodes: the Monte-Carlo value against its closed form, the file format, atomic and resumable writing."""

from __future__ import annotations

import numpy as np
import pytest


def test_monte_carlo_returns_match_closed_form():
    from scvc_lightning.sim.episodes import monte_carlo_returns

    rewards = np.array([0.0, 1.0, 0.0, 2.0])
    gamma = 0.9
    expected = [gamma * 1 + gamma**3 * 2, 1 + gamma**2 * 2, gamma * 2, 2.0]
    np.testing.assert_allclose(monte_carlo_returns(rewards, gamma), expected)


@pytest.mark.parametrize("success", [True, False])
def test_terminal_reward_value_is_rescaled_discounted_success(success):
    from scvc_lightning.sim.episodes import DISCOUNT, monte_carlo_returns, rescale_value

    num_steps = 40
    rewards = np.zeros(num_steps)
    rewards[-1] = float(success)
    values = rescale_value(monte_carlo_returns(rewards, DISCOUNT))
    t = np.arange(num_steps)
    np.testing.assert_allclose(values, 2 * DISCOUNT ** (num_steps - 1 - t) * success - 1)
    assert values.min() >= -1 and values.max() <= 1
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        rescale_value(np.array([1.5]))


def test_episode_seeds_differ_and_are_stable():
    from scvc_lightning.sim.episodes import episode_seed

    seeds = {episode_seed(0, task, kind, i) for task in ("Lift", "Stack") for kind in ("demo", "rollout")
             for i in range(20)}
    assert len(seeds) == 80
    assert episode_seed(0, "Lift", "demo", 3) == episode_seed(0, "Lift", "demo", 3)
    with pytest.raises(ValueError, match="kind"):
        episode_seed(0, "Lift", "play", 0)


@pytest.mark.parametrize("frames", [False, True])
def test_episode_round_trips_without_pickle(tmp_path, frames, make_episode):
    from scvc_lightning.sim.episodes import load_episode, save_episode

    episode = make_episode(frames=frames)
    path = tmp_path / "ep.npz"
    save_episode(path, episode)
    assert [p.name for p in tmp_path.iterdir()] == ["ep.npz"]  # the temporary file is gone
    with np.load(path, allow_pickle=False) as raw:
        assert raw["task"].dtype.kind == "U"
    loaded = load_episode(path)
    for name in ("task", "language", "kind", "index", "seed", "noise_std", "discount", "success"):
        assert getattr(loaded, name) == getattr(episode, name)
        assert type(getattr(loaded, name)) is type(getattr(episode, name))
    for name in ("states", "actions", "proprio", "rewards", "env_rewards", "successes", "values"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(episode, name))
    assert (loaded.frames is None) == (not frames)


def test_inconsistent_or_corrupt_episode_file_is_refused(tmp_path, make_episode):
    from dataclasses import replace

    from scvc_lightning.sim.episodes import load_episode, save_episode

    bad = replace(make_episode(), values=np.zeros(2, np.float32))
    save_episode(tmp_path / "bad.npz", bad)
    with pytest.raises(ValueError, match="values has 2 rows"):
        load_episode(tmp_path / "bad.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="delete it"):
        load_episode(tmp_path / "junk.npz")
