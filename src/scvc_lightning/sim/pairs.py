"""Same-state pairs from a recorded episode: which timesteps, and the renders of one pair (paper Sec. III).

A pair row names an episode, a timestep t and its future t' = min(t + K, T) (K = 16, clamped to the last recorded
state). Rendering it restores s_t and s_t' and renders each under the nominal and the perturbed ``agentview``
(4 renders; +2 eye-in-hand renders when the wrist view is on, which a third-person camera move leaves unchanged).
The action chunk is a_t .. a_{t+K-1}; past the end of the episode the last action a_{T-1} is repeated, the
convention that keeps every chunk (K, A) while saying "keep doing what ended the episode". Rollout rows (noisy
expert) are rendered under the nominal camera only.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from scvc_lightning.cameras import NOMINAL, CameraParams
from scvc_lightning.data import schema
from scvc_lightning.data.samples import encode_sample
from scvc_lightning.sim.env import AGENTVIEW, WRIST, SimEnv, render, restore_state, set_agentview
from scvc_lightning.sim.episodes import Episode

CHUNK = 16  # K, the Cosmos Policy action chunk (paper Sec. III)


def sample_key(task: str, kind: str, episode: int, timestep: int) -> str:
    """A WebDataset key (no '.' or '/'), unique per (task, kind, episode, timestep)."""
    return f"{task.lower()}-{kind}-e{episode:05d}-t{timestep:04d}"


def sample_timesteps(episode: Episode, num: int, seed: int) -> list[int]:
    """``num`` distinct timesteps in [0, T - 1], uniform without replacement, sorted; all T when T <= num."""
    num_steps = episode.num_steps
    if num < 1:
        raise ValueError(f"pairs per episode must be >= 1, got {num}")
    if num >= num_steps:
        return list(range(num_steps))
    rng = np.random.default_rng(seed)
    return sorted(int(t) for t in rng.choice(num_steps, size=num, replace=False))


def future_timestep(t: int, num_steps: int, chunk: int = CHUNK) -> int:
    return min(t + chunk, num_steps)


def action_chunk(actions: np.ndarray, t: int, chunk: int = CHUNK) -> np.ndarray:
    """a_t .. a_{t+K-1} as (K, A), repeating the last action past the end of the episode."""
    num_steps = actions.shape[0]
    if not 0 <= t < num_steps:
        raise IndexError(f"timestep {t} outside the episode's actions [0, {num_steps - 1}]")
    index = np.minimum(np.arange(t, t + chunk), num_steps - 1)
    return np.asarray(actions[index], dtype=np.float32)


def episode_rows(episode: Episode, split: str, timesteps: list[int], chunk: int = CHUNK) -> list[dict[str, Any]]:
    """Manifest rows (JSON-able, cameras not yet planned) for ``timesteps`` of ``episode``."""
    return [
        {
            "key": sample_key(episode.task, episode.kind, episode.index, t),
            "task": episode.task,
            "language": episode.language,
            "kind": episode.kind,
            "split": split,
            "episode": episode.index,
            "timestep": int(t),
            "future_timestep": future_timestep(t, episode.num_steps, chunk),
            "camera_nominal": list(NOMINAL.as_list()),
            "camera_perturbed": None,
        }
        for t in timesteps
    ]


def render_pair(env: SimEnv, episode: Episode, row: Mapping[str, Any], *, wrist: bool = False,
                chunk: int = CHUNK) -> dict[str, bytes]:
    """Render and encode the sample of one manifest row (members as in :mod:`scvc_lightning.data.schema`)."""
    if episode.task != env.task:
        raise ValueError(f"row {row['key']}: episode of task {episode.task!r} given an env of task {env.task!r}")
    t, t_future = int(row["timestep"]), int(row["future_timestep"])
    perturbed = None if row["camera_perturbed"] is None else CameraParams.from_sequence(row["camera_perturbed"])
    is_demo = row["kind"] == schema.KIND_DEMO
    if is_demo != (perturbed is not None):
        raise ValueError(f"row {row['key']}: demo rows need a perturbed camera and rollout rows must have none")
    images: dict[str, np.ndarray] = {}
    for when, index in (("current", t), ("future", t_future)):
        restore_state(env, episode.states[index])
        set_agentview(env, NOMINAL)
        images[f"nominal_{when}"] = render(env, AGENTVIEW)
        if wrist:
            images[f"wrist_{when}"] = render(env, WRIST)
        if perturbed is not None:
            set_agentview(env, perturbed)
            images[f"perturbed_{when}"] = render(env, AGENTVIEW)
    meta = {
        "task": row["task"], "language": row["language"], "episode": int(row["episode"]), "timestep": t,
        "future_timestep": t_future, "kind": row["kind"], "split": row["split"],
        "camera_nominal": list(row["camera_nominal"]),
        "camera_perturbed": None if perturbed is None else perturbed.as_list(),
    }
    return encode_sample(
        row["key"],
        proprio=episode.proprio[t],
        proprio_future=episode.proprio[t_future],
        actions=action_chunk(episode.actions, t, chunk),
        value=float(episode.values[t]),
        meta=meta,
        **images,
    )
