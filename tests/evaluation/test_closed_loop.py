"""Closed loop with a known-good action stream: a broken action path (latents -> chunk -> queue -> env) fails.

A scripted Lift episode is recorded; its actions are then replayed through the whole policy path: an oracle
denoiser returns the latent sequence holding the next recorded 16-step chunk, the policy samples it (one Euler step
from pure noise lands exactly on the denoiser's output), reads the chunk back through the normaliser and executes
it open loop through ``run_episode`` at the nominal camera with the recording's seed. Any error in injection,
read-back, normalisation, chunk order or the open-loop queue changes the applied actions and loses the cube.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from scvc_lightning.cameras import NOMINAL
from scvc_lightning.data import schema
from scvc_lightning.evaluation.policy import SCVCPolicy
from scvc_lightning.evaluation.rollout import run_episode
from scvc_lightning.latents import SpaceToDepthCodec, inject
from scvc_lightning.module import SCVCModule

pytestmark = pytest.mark.sim
SEED = 1234
CHUNK = 16


class ChunkOracle(nn.Module):
    """Returns, at the k-th plan, latents whose action frame holds recorded chunk k (normalised, tiled)."""

    def __init__(self, chunks: np.ndarray, normalize, frame_shape, action_frame: int, num_frames: int) -> None:
        super().__init__()
        self.chunks, self.normalize = torch.as_tensor(chunks), normalize
        self.frame_shape, self.action_frame, self.num_frames = frame_shape, action_frame, num_frames
        self.calls = 0
        self.dummy = nn.Parameter(torch.zeros(()))

    def forward(self, x_sigma, sigma, cond):
        chunk = self.chunks[min(self.calls, len(self.chunks) - 1)]
        self.calls += 1
        out = torch.zeros_like(x_sigma)
        normed = self.normalize(schema.ACTIONS, chunk[None].float()).flatten(1)
        out[:, self.action_frame] = inject(normed, self.frame_shape)
        return out


def recorded_lift_episode():
    from scvc_lightning.sim.env import make_env
    from scvc_lightning.sim.episodes import record_episode
    from scvc_lightning.sim.experts import make_expert

    env = make_env("Lift", image_size=32)
    episode = record_episode(env, make_expert("Lift"), kind="demo", index=0, seed=SEED, max_steps=150)
    assert episode.success
    return env, episode


def oracle_policy(episode, chunk: int = CHUNK, transform=lambda a: a) -> SCVCPolicy:
    actions = transform(episode.actions)
    num_chunks = -(-len(actions) // chunk)
    padded = np.concatenate([actions, np.repeat(actions[-1:], num_chunks * chunk - len(actions), 0)])
    chunks = padded.reshape(num_chunks, chunk, 7)
    stats = {schema.ACTIONS: {"min": [-1.0] * 7, "max": [1.0] * 7}, schema.PROPRIO: {"min": [-2.0] * 8, "max": [4.0] * 8},
             schema.PROPRIO_FUTURE: {"min": [-2.0] * 8, "max": [4.0] * 8}, schema.VALUE: {"min": [-1.0], "max": [1.0]}}
    module = SCVCModule(denoiser=nn.Identity(), codec=SpaceToDepthCodec(8), num_sample_steps=1, sampler="euler")
    module.set_normalization(stats)
    module.frame_shape = (192, 4, 4)
    module.vector_shapes = {schema.ACTIONS: (chunk, 7), schema.PROPRIO: (8,), schema.PROPRIO_FUTURE: (8,),
                            schema.VALUE: (1,)}
    action_frame = [f.index for f in module.block_spec.frames if f.source == "action"][0]
    module.denoiser = ChunkOracle(chunks, module.normalizer.normalize, module.frame_shape, action_frame, 7)
    return SCVCPolicy(module.eval())


@pytest.fixture(scope="module")
def lift():
    return recorded_lift_episode()


def test_replaying_the_recorded_chunks_through_the_policy_succeeds(lift):
    env, episode = lift
    policy = oracle_policy(episode)
    result = run_episode(env, policy, camera=NOMINAL, seed=SEED, max_steps=150)
    first_success = int(np.argmax(episode.successes))  # states[i] follows i actions
    assert result.success and result.steps == first_success
    assert result.num_plans == -(-first_success // CHUNK) and policy.module.denoiser.calls == result.num_plans


def test_a_broken_action_path_fails(lift):
    env, episode = lift
    # each chunk executed back to front: the same actions, in the wrong order within the chunk
    reversed_chunks = oracle_policy(episode, transform=lambda a: np.concatenate(
        [c[::-1] for c in np.array_split(a, range(CHUNK, len(a), CHUNK))]))
    assert not run_episode(env, reversed_chunks, camera=NOMINAL, seed=SEED, max_steps=150).success
    # and axes swapped (x <-> y), as a wrong action frame would give
    swapped = oracle_policy(episode, transform=lambda a: a[:, [1, 0, 2, 3, 4, 5, 6]])
    assert not run_episode(env, swapped, camera=NOMINAL, seed=SEED, max_steps=150).success
