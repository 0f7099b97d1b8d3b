"""Pair rows: the chunk padding, the future index clamp, timestep sampling."""

from __future__ import annotations

import numpy as np
import pytest


def test_action_chunk_repeats_last_action_past_the_end():
    from scvc_lightning.sim.pairs import action_chunk

    actions = np.arange(5 * 7, dtype=np.float32).reshape(5, 7)
    np.testing.assert_array_equal(action_chunk(actions, 0, 3), actions[:3])
    chunk = action_chunk(actions, 3, 4)
    np.testing.assert_array_equal(chunk, actions[[3, 4, 4, 4]])
    assert action_chunk(actions, 0, 16).shape == (16, 7)
    with pytest.raises(IndexError):
        action_chunk(actions, 5, 4)


def test_future_timestep_clamps_to_last_state():
    from scvc_lightning.sim.pairs import future_timestep

    assert future_timestep(0, 40) == 16
    assert future_timestep(30, 40) == 40  # the state after the last action
    assert future_timestep(39, 40) == 40


def test_sample_timesteps_distinct_sorted_seeded(make_episode):
    from scvc_lightning.sim.pairs import sample_timesteps

    episode = make_episode(num_steps=30)
    picks = sample_timesteps(episode, 10, seed=1)
    assert picks == sorted(set(picks)) and len(picks) == 10 and 0 <= picks[0] and picks[-1] < 30
    assert picks == sample_timesteps(episode, 10, seed=1) != sample_timesteps(episode, 10, seed=2)
    assert sample_timesteps(episode, 50, seed=1) == list(range(30))


def test_rows_name_split_kind_and_keys(make_episode):
    from scvc_lightning.sim.pairs import episode_rows

    rows = episode_rows(make_episode(num_steps=30), "heldout", [0, 20], chunk=16)
    assert [r["key"] for r in rows] == ["lift-demo-e00003-t0000", "lift-demo-e00003-t0020"]
    assert [r["future_timestep"] for r in rows] == [16, 30]
    assert all(r["split"] == "heldout" and r["camera_perturbed"] is None for r in rows)
    assert all(r["camera_nominal"] == [0.0, 0.0, 100.0, 0.0, 0.0] for r in rows)
