"""Shared simulator fixtures: one rendering Lift env per test session (env construction costs seconds)."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="session")
def lift_env():
    from scvc_lightning.sim.env import make_env

    env = make_env("Lift", image_size=64, render=True, seed=0)
    yield env
    env.close()


@pytest.fixture
def make_episode():
    """A factory of small synthetic :class:`Episode` objects (random arrays, consistent lengths)."""
    from scvc_lightning.sim.episodes import Episode

    def make(num_steps: int = 5, frames: bool = False) -> Episode:
        rng = np.random.default_rng(0)
        return Episode(task="Lift", language="lift the red cube", kind="demo", index=3, seed=42, noise_std=0.0,
                       discount=0.99, success=True, states=rng.normal(size=(num_steps + 1, 10)),
                       actions=rng.uniform(-1, 1, (num_steps, 7)).astype(np.float32),
                       proprio=rng.normal(size=(num_steps + 1, 8)).astype(np.float32),
                       rewards=np.eye(num_steps, dtype=np.float32)[-1], env_rewards=np.zeros(num_steps, np.float32),
                       successes=np.arange(num_steps + 1) >= num_steps - 1,
                       values=np.linspace(-0.5, 1, num_steps).astype(np.float32),
                       frames=rng.integers(0, 255, (num_steps + 1, 4, 4, 3), dtype=np.uint8) if frames else None)

    return make
