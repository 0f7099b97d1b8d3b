"""The closed-loop evaluation rows of ``scvc bench``: episodes/min in lock-step batches against one episode at a
time, and the one-step checkpoint they (and the LIBERO-Plus rows and :mod:`.eval_profile`) evaluate."""

from __future__ import annotations

import contextlib
import io
import statistics
import tempfile
import time
from pathlib import Path

import torch

from scvc_lightning.benchmarks.common import (EVAL_BATCH_SIZE, GOAL_EVAL_SPEEDUP, Row, interleaved_times,
                                             not_measured, paired_ratio)


def eval_checkpoint(root: Path, shards: Path | None) -> Path:
    """A 1-step ``scvc fit`` of configs/method.yaml sizes (the policy's cost does not depend on training)."""
    from scvc_lightning.fitting import launch_fit

    if shards is None or not (shards / "index.json").is_file():
        raise FileNotFoundError("needs the shipped shards (--shards) to build a checkpoint with their shapes")
    cfg = {"seed_everything": 0,
           "trainer": {"accelerator": "cpu", "max_steps": 1, "logger": False, "enable_progress_bar": False,
                       "default_root_dir": str(root),  # LightningCLI writes its config.yaml there
                       "enable_model_summary": False, "limit_val_batches": 0, "num_sanity_val_steps": 0,
                       "callbacks": [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                                      "init_args": {"dirpath": str(root / "ckpt"), "filename": "bench"}}]},
           "model": {"lambda_cv": 2.0,
                     "optimizer": {"class_path": "torch.optim.AdamW", "init_args": {"lr": 3e-4}}},
           "data": {"shards": str(shards), "batch_size": 4, "num_workers": 0}}
    launch_fit([], overlay=cfg, overlay_path=root / "fit.yaml", quiet=True)
    return root / "ckpt" / "bench.ckpt"


def _timed_eval(ckpt: Path, out: Path, *, episodes: int, max_steps: int, workers: int, batch_size: int) -> float:
    """Seconds for ``scvc eval`` of ``episodes`` Lift episodes under the nominal camera; one at a time with
    robosuite's own step (the evaluation before issue 14), in lock-step batches with the lean step (the default)."""
    from scvc_lightning.evaluation.config import EvalConfig
    from scvc_lightning.evaluation.driver import evaluate

    config = EvalConfig(tasks=["Lift"], buckets=["nominal"], trials=episodes, max_steps={"Lift": max_steps},
                        workers=workers, batch_size=batch_size, env_step="robosuite" if batch_size == 1 else "lean")
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        evaluate(config, ckpt, out, show_progress=False)
    return time.perf_counter() - start


def bench_env_step(quick: bool) -> list[Row]:
    """robosuite's ``env.step`` against the lean step the lock-step lanes use, the same actions from the same state
    (the two give the same state bit for bit, ``tests/sim/test_lean_step.py``), interleaved rounds."""
    figure = "Lift env step (OSC_POSE, 25 physics substeps), lean / robosuite's env.step"
    try:
        import numpy as np

        from scvc_lightning.sim.env import make_env

        envs = {name: make_env("Lift", 64, render=False) for name in ("robosuite", "lean")}
    except Exception as exc:
        return [not_measured(figure, f"{type(exc).__name__}: {exc}"[:200])]
    actions = np.random.default_rng(0).uniform(-1.0, 1.0, (40, 7))

    def episode(name: str) -> None:
        env = envs[name]
        env.reset(1)
        step = env.step if name == "robosuite" else env.lean_step
        for action in actions:
            step(action)

    times = interleaved_times({name: (lambda n=name: episode(n)) for name in envs}, 6 if quick else 12, 1,
                              torch.device("cpu"))
    per_step = {name: statistics.median(t) / len(actions) for name, t in times.items()}
    states = [np.concatenate([env.sim.data.qpos, env.sim.data.qvel, env.sim.data.ctrl]) for env in envs.values()]
    if not np.array_equal(*states):
        return [not_measured(figure, "the two steps ended in different states; run tests/sim/test_lean_step.py")]
    return [Row(figure, f"{per_step['lean'] * 1e3:.2f} ms / step", f"{per_step['robosuite'] * 1e3:.2f} ms / step",
                f"{paired_ratio(times['lean'], times['robosuite']):.2f}", "",
                f"{len(actions)} random actions from a reset, one process, {len(times['lean'])} interleaved rounds; "
                "both end in the same MuJoCo state (checked here; after every step in tests/sim/test_lean_step.py)")]


def bench_eval(num_workers: int, quick: bool, shards: Path | None, batch_size: int = EVAL_BATCH_SIZE) -> list[Row]:
    """Lock-step batches of ``batch_size`` (lean-stepped lanes) against one episode at a time (robosuite's step,
    the path before batching), the same episodes side by side, as ``scvc eval`` runs them.

    Each arm runs ``E`` and then ``2 E`` episodes, and its rate is ``E / (T(2E) - T(E))``: what both runs pay once
    (loading the policy, writing the summary; with spawned workers also their imports and env construction)
    cancels, leaving the steady state of a long evaluation; that fixed cost is reported beside it. One worker: in
    this process, after a warm-up of both arms (it builds the envs they reuse), two rounds in ABBA order. N workers:
    spawned processes, one round (two without ``quick``).
    """
    figure = "closed-loop evaluation episodes/min"
    try:
        import scvc_lightning.evaluation.driver  # noqa: F401
    except Exception as exc:
        return [not_measured(figure, f"scvc_lightning.evaluation unavailable ({type(exc).__name__}: {exc})")]
    max_steps = 40 if quick else 150
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        try:
            ckpt = eval_checkpoint(root, shards)
        except Exception as exc:
            return [not_measured(figure, f"no checkpoint ({type(exc).__name__}: {exc})"[:200])]
        runs = iter(range(10 ** 6))

        def timed(**kwargs: int) -> float:
            return _timed_eval(ckpt, root / f"eval{next(runs)}", max_steps=max_steps, **kwargs)

        for n in sorted({1, num_workers}):
            episodes = batch_size * n * (1 if quick and n > 1 else 2)  # in-process runs are short: two batches
            arms = (1, batch_size)
            try:
                if n == 1:  # envs, lanes and the sampler's first call at each batch shape happen once per process
                    for b in arms:
                        timed(episodes=batch_size, workers=1, batch_size=b)
                seconds: dict[tuple[int, int], list[float]] = {(b, e): [] for b in arms for e in (1, 2)}
                order = [(1, 1), (batch_size, 1), (batch_size, 2), (1, 2)]
                for r in range(2 if n == 1 or not quick else 1):
                    for b, e in (order if r % 2 == 0 else order[::-1]):
                        seconds[b, e].append(timed(episodes=e * episodes, workers=n, batch_size=b))
                mean = {key: statistics.mean(value) for key, value in seconds.items()}
                marginal = {b: mean[b, 2] - mean[b, 1] for b in arms}
                if min(marginal.values()) <= 0:
                    raise RuntimeError(f"the {2 * episodes}-episode runs were not slower than the {episodes}-episode "
                                       f"ones ({mean}); the machine is too noisy to measure")
            except Exception as exc:
                rows.append(not_measured(f"{figure}, {n} worker(s)", f"{type(exc).__name__}: {exc}"[:200]))
                continue
            batched, one = (episodes / (marginal[b] / 60) for b in (batch_size, 1))
            fixed = " / ".join(f"{mean[b, 1] - marginal[b]:.1f} s" for b in (batch_size, 1))
            how = ("in this process, envs built beforehand" if n == 1 else f"{n} spawned workers")
            speedup = batched / one
            rows.append(Row(f"{figure}, {n} worker(s), lock-step batch {batch_size} / one at a time",
                            f"{batched:.1f} episodes/min", f"{one:.1f} episodes/min", f"{speedup:.2f}",
                            f">= {GOAL_EVAL_SPEEDUP:g}",
                            f"Lift, nominal camera, episodes of {max_steps} steps (untrained policy runs to the "
                            f"limit), config-size model, 8 sampler steps per chunk; lanes lean-stepped, one at a "
                            f"time robosuite's env.step; {how}; rate from the extra {episodes} episodes of "
                            f"{2 * episodes}-episode runs over {episodes}-episode ones, so fixed costs cancel "
                            f"(fixed cost per run, batched / one at a time: {fixed})"
                            + ("" if speedup >= GOAL_EVAL_SPEEDUP else "; GOAL MISSED")))
    return rows
