"""The closed-loop evaluation rows of ``scvc bench``: episodes/min in lock-step batches against one episode at a
time, and the one-step checkpoint they (and the LIBERO-Plus rows and :mod:`.eval_profile`) evaluate."""

from __future__ import annotations

import contextlib
import io
import statistics
import tempfile
import time
from pathlib import Path

from scvc_lightning.benchmarks.common import EVAL_BATCH_SIZE, GOAL_EVAL_SPEEDUP, Row, not_measured


def _eval_checkpoint(root: Path, shards: Path | None) -> Path:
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
    """Seconds for ``scvc eval`` of ``episodes`` Lift episodes under the nominal camera."""
    from scvc_lightning.evaluation.bucketed import EvalConfig, evaluate

    config = EvalConfig(tasks=["Lift"], buckets=["nominal"], trials=episodes, max_steps={"Lift": max_steps},
                        workers=workers, batch_size=batch_size)
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        evaluate(config, ckpt, out, show_progress=False)
    return time.perf_counter() - start


def bench_eval(num_workers: int, quick: bool, shards: Path | None, batch_size: int = EVAL_BATCH_SIZE) -> list[Row]:
    """Lock-step batches of ``batch_size`` against one episode at a time, the same episodes side by side.

    One worker: in this process, after a warm-up that loads the policy and builds the envs both arms reuse (the
    steady state of a long evaluation), arms in ABBA order. N workers: spawned processes, start-up included.
    """
    figure = "closed-loop evaluation episodes/min"
    try:
        import scvc_lightning.evaluation.bucketed  # noqa: F401
    except Exception as exc:
        return [not_measured(figure, f"scvc_lightning.evaluation unavailable ({type(exc).__name__}: {exc})")]
    max_steps = 40 if quick else 150
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        try:
            ckpt = _eval_checkpoint(root, shards)
        except Exception as exc:
            return [not_measured(figure, f"no checkpoint ({type(exc).__name__}: {exc})"[:200])]
        runs = iter(range(10 ** 6))

        def timed(**kwargs: int) -> float:
            return _timed_eval(ckpt, root / f"eval{next(runs)}", max_steps=max_steps, **kwargs)

        for n in sorted({1, num_workers}):
            episodes = batch_size * n * (1 if quick else 2)
            try:
                if n == 1:
                    timed(episodes=batch_size, workers=1, batch_size=batch_size)  # warm-up: policy, envs, lanes
                    order = [1, batch_size, batch_size, 1]
                else:
                    order = [1, batch_size]
                seconds: dict[int, list[float]] = {1: [], batch_size: []}
                for b in order:
                    seconds[b].append(timed(episodes=episodes, workers=n, batch_size=b))
            except Exception as exc:
                rows.append(not_measured(f"{figure}, {n} worker(s)", f"{type(exc).__name__}: {exc}"[:200]))
                continue
            one, batched = (episodes / (statistics.mean(seconds[b]) / 60) for b in (1, batch_size))
            how = ("in this process, policy and envs built beforehand, ABBA" if n == 1
                   else f"{n} spawned workers, start-up (imports, checkpoint, envs) included")
            speedup = batched / one
            rows.append(Row(f"{figure}, {n} worker(s), lock-step batch {batch_size} / one at a time",
                            f"{batched:.1f} episodes/min", f"{one:.1f} episodes/min", f"{speedup:.2f}",
                            f">= {GOAL_EVAL_SPEEDUP:g}",
                            f"Lift, nominal camera, the same {episodes} episodes of {max_steps} steps (untrained "
                            f"policy runs to the limit), config-size model, 8 sampler steps per chunk; {how}"
                            + ("" if speedup >= GOAL_EVAL_SPEEDUP else "; GOAL MISSED")))
    return rows
