"""Record scripted-expert episodes as one ``.npz`` per episode: states, actions, proprio, rewards and values.

Per step t = 0 .. T-1 the recorder runs ``sim.forward()``, stores the flattened state s_t and proprio q_t, asks the
expert for a_t and steps the env. The state after the last action, s_T, is stored too, so arrays over states have
T + 1 rows and arrays over actions T rows. States are taken after a forward pass because that is what makes
"restore s_t, render" bitwise equal to the frame the live episode would have shown (method-notes).

An episode ends ``num_hold_steps`` control steps after the task's success predicate first holds (episode
success: it still holds at the end), or after ``max_steps`` actions (failure).

Value (Monte-Carlo, discount gamma = 0.99). The reward is sparse and terminal: r_{T-1} = 1 for a successful
episode, every other r_t = 0, so the discounted return from state s_t (t < T) is
``G_t = sum_k gamma^(k - t) r_k = gamma^(T - 1 - t) * success`` in [0, 1], and the stored value is the affine
rescaling ``V_t = 2 G_t - 1`` in [-1, 1]: -1 on every state of a failed episode, rising to +1 on the last state
before a success. The env's own per-step reward (robosuite's sparse reward; its scale differs between tasks) is
kept as ``env_rewards`` for reference.
"""

from __future__ import annotations

import io
import zlib
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from scvc_lightning.runs import write_atomic
from scvc_lightning.sim.env import AGENTVIEW, SimEnv, get_state, proprio, render
from scvc_lightning.sim.experts import Expert

DISCOUNT = 0.99
KINDS = ("demo", "rollout")


@dataclass(frozen=True)
class Episode:
    """One recorded episode. T = ``num_steps`` actions; arrays over states have T + 1 rows."""

    task: str
    language: str
    kind: str  # "demo" (expert-labelled: clean, or DART with execution noise) or "rollout" (noisy expert)
    index: int  # episode number within (task, kind)
    seed: int  # env reset seed
    noise_std: float  # execution noise on the arm actions (0 for clean demos)
    discount: float
    success: bool
    states: np.ndarray  # float64 (T + 1, 1 + nq + nv), after sim.forward()
    actions: np.ndarray  # float32 (T, 7)
    proprio: np.ndarray  # float32 (T + 1, 8)
    rewards: np.ndarray  # float32 (T,), sparse terminal reward used for the value
    env_rewards: np.ndarray  # float32 (T,), robosuite's reward
    successes: np.ndarray  # bool (T + 1,), success predicate at each state
    values: np.ndarray  # float32 (T,), rescaled Monte-Carlo value of s_0 .. s_{T-1}
    frames: np.ndarray | None = None  # uint8 (T + 1, H, W, 3), optional nominal agentview renders
    executed_actions: np.ndarray | None = None  # float32 (T, 7): what the robot applied, when it differs (DART)

    @property
    def num_steps(self) -> int:
        return int(self.actions.shape[0])


def monte_carlo_returns(rewards: np.ndarray, discount: float = DISCOUNT) -> np.ndarray:
    """G_t = sum_{k >= t} discount^(k - t) r_k for each t, float64 (T,)."""
    returns = np.zeros(len(rewards), dtype=np.float64)
    running = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        running = float(rewards[t]) + discount * running
        returns[t] = running
    return returns


def rescale_value(returns: np.ndarray) -> np.ndarray:
    """Map returns in [0, 1] (sparse terminal reward 1) affinely onto [-1, 1]: V = 2 G - 1."""
    returns = np.asarray(returns, dtype=np.float64)
    if returns.size and (returns.min() < 0.0 or returns.max() > 1.0 + 1e-12):
        raise ValueError(f"returns must lie in [0, 1] for the terminal-reward rescaling, got range "
                         f"[{returns.min()}, {returns.max()}]")
    return 2.0 * returns - 1.0


def episode_seed(base_seed: int, task: str, kind: str, index: int) -> int:
    """A reset seed that differs for every (base seed, task, kind, episode index) and never changes between runs."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    entropy = [int(base_seed), zlib.crc32(task.encode()), KINDS.index(kind), int(index)]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def record_episode(
    env: SimEnv,
    expert: Expert,
    *,
    kind: str,
    index: int,
    seed: int,
    max_steps: int = 300,
    num_hold_steps: int = 5,
    noise_std: float = 0.0,
    record_frames: bool = False,
) -> Episode:
    """Reset ``env`` with ``seed`` and run ``expert`` until success has held ``num_hold_steps`` steps or
    ``max_steps`` actions (module docstring). ``record_frames`` also renders the nominal agentview at every state
    (after the same forward pass as the state), for checks of the restore-and-render path."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if max_steps < 1 or num_hold_steps < 1:
        raise ValueError(f"max_steps and num_hold_steps must be >= 1, got {max_steps} and {num_hold_steps}")
    env.reset(seed)
    expert.reset(env)
    states, props, actions, env_rewards, successes, frames, executed = [], [], [], [], [], [], []

    def observe() -> None:
        env.sim.forward()
        states.append(get_state(env))
        props.append(proprio(env))
        successes.append(env.success())
        if record_frames:
            frames.append(render(env, AGENTVIEW))

    observe()
    held = 0
    while len(actions) < max_steps and held < num_hold_steps:
        action = np.asarray(expert.act(env), dtype=np.float64)
        reward, _ = env.step(action)
        # robosuite clips internally; store what was applied, or the expert's own action (DART labels)
        label = expert.intended if getattr(expert, "labels", "executed") == "intended" else action
        actions.append(np.clip(label, -1.0, 1.0))
        executed.append(np.clip(action, -1.0, 1.0))
        env_rewards.append(reward)
        observe()
        # an expert that knows when it has let go (the LIBERO experts) ends its episode only after that: "in the
        # basket" already holds while the object hangs in the hand
        held = held + 1 if successes[-1] and getattr(expert, "released", True) else 0
    success = held >= num_hold_steps
    rewards = np.zeros(len(actions), dtype=np.float64)
    rewards[-1] = 1.0 if success else 0.0
    values = rescale_value(monte_carlo_returns(rewards, DISCOUNT))
    return Episode(
        task=env.task, language=env.language, kind=kind, index=int(index), seed=int(seed),
        noise_std=float(noise_std), discount=DISCOUNT, success=bool(success),
        states=np.stack(states), actions=np.stack(actions).astype(np.float32),
        proprio=np.stack(props).astype(np.float32), rewards=rewards.astype(np.float32),
        env_rewards=np.asarray(env_rewards, dtype=np.float32), successes=np.asarray(successes, dtype=bool),
        values=values.astype(np.float32), frames=np.stack(frames) if record_frames else None,
        executed_actions=np.stack(executed).astype(np.float32),
    )


def episode_filename(task: str, kind: str, index: int) -> str:
    return f"{task}_{kind}_{index:05d}.npz"


def save_episode(path: Path, episode: Episode) -> None:
    """Write ``episode`` to ``path`` atomically (:func:`~scvc_lightning.runs.write_atomic`)."""
    path = Path(path)
    arrays = {}
    for f in fields(Episode):
        value = getattr(episode, f.name)
        if value is None:
            continue
        arrays[f.name] = np.asarray(value)  # str -> '<U' arrays, loadable without pickle
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    write_atomic(path, buf.getvalue())


def load_episode(path: Path) -> Episode:
    """Read an episode written by :func:`save_episode` (``allow_pickle=False``), checking array lengths agree."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            raw = {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise ValueError(f"episode file {path} cannot be read ({exc}); delete it and re-run `scvc render` to "
                         "record it again") from None
    required = [f.name for f in fields(Episode) if f.name not in ("frames", "executed_actions")]
    missing = [k for k in required if k not in raw]
    if missing:
        raise ValueError(f"episode file {path} lacks {missing}; delete it and re-run `scvc render`")
    scalars = {"task": str, "language": str, "kind": str, "index": int, "seed": int, "noise_std": float,
               "discount": float, "success": bool}
    kwargs = {k: cast(raw[k][()]) for k, cast in scalars.items()}
    kwargs.update({k: raw[k] for k in raw if k not in scalars})
    episode = Episode(**kwargs)
    num_steps = episode.num_steps
    for name, rows in (("states", num_steps + 1), ("proprio", num_steps + 1), ("successes", num_steps + 1),
                       ("rewards", num_steps), ("env_rewards", num_steps), ("values", num_steps)):
        if len(getattr(episode, name)) != rows:
            raise ValueError(f"episode file {path}: {name} has {len(getattr(episode, name))} rows, expected {rows} "
                             f"for {num_steps} actions; delete it and re-run `scvc render`")
    return episode
