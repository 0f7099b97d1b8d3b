"""Where an evaluation episode's time goes: sampler, env steps and observations, one at a time and in lock-step.

Usage: ``python -m scvc_lightning.benchmarks.eval_profile [--ckpt PATH] [--episodes 8] [--max-steps 40] [--batch-size 8]``.
Without ``--ckpt`` it trains the config-size model for one step on the shipped shards (as ``scvc bench`` does).
Runs the same Lift episodes (nominal camera, untrained policy: every episode runs to the limit) in this process in
three arms: one at a time with robosuite's ``env.step`` (the evaluation before issue 14), one at a time with
``SimEnv.lean_step``, and in lock-step batches with the lean step (the default), after a warm-up that builds the
envs; prints milliseconds per episode spent planning, stepping the envs and observing (render + proprio).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import torch

from scvc_lightning.cameras import NOMINAL
from scvc_lightning.evaluation import rollout
from scvc_lightning.evaluation.robosuite import env_for
from scvc_lightning.evaluation.masking import MaskSpec, ObservationMask
from scvc_lightning.evaluation.policy import SCVCPolicy
from scvc_lightning.sim import env as sim_env

SPENT: dict[str, float] = defaultdict(float)


@contextlib.contextmanager
def timing(owner: Any, name: str, label: str):
    """Add the seconds spent in ``owner.name`` to ``SPENT[label]`` while the context is open."""
    original = getattr(owner, name)

    def timed(*args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            SPENT[label] += time.perf_counter() - start

    setattr(owner, name, timed)
    try:
        yield
    finally:
        setattr(owner, name, original)


def run(policy: SCVCPolicy, episodes: int, max_steps: int, batch_size: int, env_step: str = "lean") -> dict[str, float]:
    """Milliseconds per episode by component (and in total) for ``batch_size`` 1 (run_episode) or more, the envs
    stepped with ``env_step`` (``evaluation.config.ENV_STEPS``)."""
    seeds = [rollout.episode_seed(0, "Lift", t) for t in range(episodes)]
    SPENT.clear()
    start = time.perf_counter()
    with timing(SCVCPolicy, "plan", "plan"), timing(SCVCPolicy, "plan_batch", "plan"), \
            timing(sim_env.SimEnv, "step", "env step"), timing(sim_env.SimEnv, "lean_step", "env step"), \
            timing(rollout, "observe", "observe"):
        if batch_size == 1:
            env = env_for("Lift", policy.image_size[0])
            for seed in seeds:
                rollout.run_episode(env, policy, camera=NOMINAL, seed=seed, max_steps=max_steps,
                                    mask=ObservationMask(MaskSpec()), env_step=env_step)
        else:
            renderer = env_for("Lift", policy.image_size[0])
            for first in range(0, episodes, batch_size):
                chunk = seeds[first:first + batch_size]
                rollout.run_episodes(policy, [
                    rollout.EpisodeSpec(env=env_for("Lift", policy.image_size[0], lane=i), camera=NOMINAL,
                                        seed=seed, max_steps=max_steps, mask=ObservationMask(MaskSpec()),
                                        renderer=renderer, env_step=env_step) for i, seed in enumerate(chunk)])
    total = time.perf_counter() - start
    out = {k: 1e3 * v / episodes for k, v in SPENT.items()}
    out["other"] = 1e3 * total / episodes - sum(out.values())
    out["total"] = 1e3 * total / episodes
    return out


def rss_mib() -> float:
    return int(Path(f"/proc/{os.getpid()}/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def liberoplus_construction(image_size: int = 128) -> list[tuple[str, float, float]]:
    """(task, CPU seconds, MiB of resident memory) per LIBERO-Plus env built and rendered once, after a first env
    (once-per-process costs); what each lane of a LIBERO-Plus lock-step batch holds. Empty without the extra."""
    from scvc_lightning.benchmarks.liberoplus import TASKS
    from scvc_lightning.sim.liberoplus import ensure_liberoplus, make_liberoplus_env

    try:
        ensure_liberoplus()
    except Exception:
        return []
    first = make_liberoplus_env(TASKS[0], image_size)
    sim_env.render(first)
    out, envs = [], [first]
    for name in TASKS[1:] + [PICK_SOUP]:
        mem, cpu = rss_mib(), time.process_time()
        envs.append(make_liberoplus_env(name, image_size))
        sim_env.render(envs[-1])
        out.append((name, time.process_time() - cpu, rss_mib() - mem))
    for env in envs:
        env.close()
    return out


PICK_SOUP = "pick_up_the_alphabet_soup_and_place_it_in_the_basket_view_0_0_100_2_350_initstate_0"  # libero_object


def construction(num: int = 3) -> dict[str, tuple[float, float]]:
    """(CPU seconds, MiB of resident memory) per env built, for a rendering env and a lane env (no context)."""

    sim_env.make_env("Lift", 64)  # once-per-process costs first (robosuite's numba cache, imports)
    out = {}
    for name, render in (("rendering env", True), ("lane env (no render context)", False)):
        envs, mem, cpu = [], rss_mib(), time.process_time()
        for _ in range(num):
            envs.append(sim_env.make_env("Lift", 64, render=render))
        out[name] = ((time.process_time() - cpu) / num, (rss_mib() - mem) / num)
    return out


def report(argv: list[str] | None = None) -> str:
    """Parse ``argv`` (``python -m scvc_lightning.benchmarks.eval_profile --help``), measure, and return the report this
    script prints."""
    out: list[str] = []
    parser = argparse.ArgumentParser(prog="eval_profile", description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", type=Path, default=None)
    parser.add_argument("--shards", type=Path, default=Path("shards"))
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--max-steps", type=int, default=40)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=2,
                        help="rounds, arms in alternating order; the median per component is printed")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # scvc eval's default threads_per_worker
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = args.ckpt
        if ckpt is None:
            from scvc_lightning.benchmarks.evaluation import eval_checkpoint

            ckpt = eval_checkpoint(Path(tmp), args.shards)
        policy = SCVCPolicy.from_checkpoint(ckpt)
    arms = {"one at a time, robosuite's env.step": (1, "robosuite"), "one at a time, lean step": (1, "lean"),
            f"lock-step batch {args.batch_size}, lean step": (args.batch_size, "lean")}
    for b, env_step in arms.values():  # warm-up: the rendering env, every lane's env, each batch shape once
        run(policy, args.batch_size, 2, b, env_step)
    measured: dict[str, list[dict[str, float]]] = {name: [] for name in arms}
    for r in range(args.rounds):
        for name in (list(arms) if r % 2 == 0 else list(arms)[::-1]):
            measured[name].append(run(policy, args.episodes, args.max_steps, *arms[name]))
    results = {name: {k: statistics.median(m.get(k, 0.0) for m in runs) for k in runs[0]}
               for name, runs in measured.items()}
    load = os.getloadavg()
    out.append(f"ms per episode: {args.episodes} Lift episodes of {args.max_steps} steps, config-size model, 1 torch "
               f"thread, median of {args.rounds} rounds, arms in alternating order "
               f"(load {load[0]:.2f} / {load[1]:.2f})")
    out.append("| component | " + " | ".join(arms) + " |\n|---|" + "---:|" * len(arms))
    for key in ("plan", "env step", "observe", "other", "total"):
        out.append(f"| {key} | " + " | ".join(f"{results[name].get(key, 0.0):.0f}" for name in arms) + " |")
    first = results[next(iter(arms))]["total"]
    out.append("speed-up over the first column: "
               + ", ".join(f"{first / results[name]['total']:.2f}" for name in arms))
    out.append("\n| env construction (Lift, 64 px) | CPU s per env | MiB per env |\n|---|---:|---:|")
    for name, (cpu, mib) in construction().items():
        out.append(f"| {name} | {cpu:.2f} | {mib:.0f} |")
    built = liberoplus_construction()
    if built:
        out.append("\n| LIBERO-Plus env (128 px, rendered once) | CPU s | MiB |\n|---|---:|---:|")
        for name, cpu, mib in built:
            out.append(f"| {name} | {cpu:.2f} | {mib:.0f} |")
    return "\n".join(out)


if __name__ == "__main__":
    print(report())
