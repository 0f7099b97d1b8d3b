"""The LIBERO-Plus rows of ``scvc bench``: episodes per minute, and the raw env step rates.

Measured in one run on the same machine: the raw rates are robosuite's ``env.step`` and ``SimEnv.lean_step`` of
one built camera task with zero actions (no rendering, no policy); the episode rate is ``scvc eval`` on official
camera tasks with a config-size checkpoint, including env construction (seconds per task), the init state,
LIBERO's 10 wait steps, renders and the policy: one worker one at a time with robosuite's step (the evaluation
before issue 14) and with the lean step, one worker in lock-step batches of the tasks, and N workers; the later
rows are compared with the first. Needs the liberoplus extra; without it the rows say "not measured" and why.
"""

from __future__ import annotations

import contextlib
import io
import tempfile
import time
from pathlib import Path

TASKS = ["put_the_bowl_on_top_of_the_cabinet_view_0_0_100_10_6_initstate_0",
         "put_the_bowl_on_top_of_the_cabinet_view_61_0_100_0_0_initstate_0"]  # official camera tasks (a test checks)


def bench_liberoplus(num_workers: int, quick: bool, shards: Path | None) -> list:
    from scvc_lightning.benchmarks.common import Row, not_measured
    from scvc_lightning.benchmarks.evaluation import eval_checkpoint

    figure = "LIBERO-Plus evaluation episodes/min"
    try:
        import numpy as np

        from scvc_lightning.evaluation.driver import evaluate
        from scvc_lightning.evaluation.liberoplus import LiberoEvalConfig
        from scvc_lightning.sim.liberoplus import ensure_liberoplus, make_liberoplus_env

        ensure_liberoplus()
    except Exception as exc:
        return [not_measured(figure, f"liberoplus extra unavailable ({type(exc).__name__}: {exc})"[:200])]
    num_steps = 100 if quick else 400
    env = make_liberoplus_env(TASKS[0], image_size=64)
    seconds = {"robosuite": 0.0, "lean": 0.0}
    try:
        for name in ("robosuite", "lean", "lean", "robosuite"):  # ABBA, each from the initial state
            env.set_init_state(0)
            step = env.step if name == "robosuite" else env.lean_step
            start = time.perf_counter()
            for _ in range(num_steps // 2):
                step(np.zeros(7))
            seconds[name] += time.perf_counter() - start
    finally:
        env.close()
    raw_rate, lean_rate = (2 * (num_steps // 2) / seconds[name] for name in ("robosuite", "lean"))
    rows = [Row("LIBERO-Plus raw env steps/s, lean step / robosuite's env.step", f"{lean_rate:.1f} steps/s",
                f"{raw_rate:.1f} steps/s", f"{raw_rate / lean_rate:.2f}",
                note=f"{TASKS[0]}, {num_steps} zero actions per arm (ABBA), no rendering, no policy; the ratio "
                     "is of times per step; the same MuJoCo state (tests/sim/liberoplus)")]
    max_steps = 20 if quick else 60
    with tempfile.TemporaryDirectory() as tmp:
        try:
            ckpt = eval_checkpoint(Path(tmp), shards)
        except Exception as exc:
            return rows + [not_measured(figure, f"no checkpoint ({type(exc).__name__}: {exc})"[:200])]
        trials = 2 if quick else 4
        episodes = trials * len(TASKS)
        what = (f"{len(TASKS)} camera tasks x {trials} init states, {max_steps} policy steps + 10 wait steps each "
                "(untrained policy), incl. the policy load and env construction per task and worker")
        # (workers, batch_size, env_step): the evaluation before issue 14 first, then what changed, then N workers
        arms = [(1, 1, "robosuite"), (1, 1, "lean"), (1, len(TASKS), "lean")]
        arms += [(num_workers, 1, "lean")] if num_workers > 1 else []
        rates = {}
        for n, batch, env_step in arms:
            config = LiberoEvalConfig(tasks=TASKS, trials=trials, max_steps={s: max_steps for s in
                                                                             LiberoEvalConfig().suites},
                                      workers=n, batch_size=batch, env_step=env_step)
            start = time.perf_counter()
            try:
                with contextlib.redirect_stdout(io.StringIO()):
                    evaluate(config, ckpt, Path(tmp) / f"eval{n}_{batch}_{env_step}", show_progress=False)
            except Exception as exc:
                rows.append(not_measured(f"{figure}, {n} worker(s)", f"{type(exc).__name__}: {exc}"[:200]))
                continue
            rates[n, batch, env_step] = episodes / ((time.perf_counter() - start) / 60)
        before = rates.get((1, 1, "robosuite"))
        for (n, batch, env_step), rate in rates.items():
            how = "one at a time" if batch == 1 else f"lock-step batch of {batch} tasks"
            label = f"{figure}, {n} worker(s), {how}, {'lean step' if env_step == 'lean' else 'robosuite step'}"
            rows.append(Row(label, f"{rate:.1f} episodes/min", *(
                ("", "") if before is None or (n, batch, env_step) == (1, 1, "robosuite")
                else (f"{before:.1f} episodes/min", f"{rate / before:.2f}")), note=what))
    return rows
