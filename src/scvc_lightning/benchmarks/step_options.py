"""The fit step's speed options side by side: each option's step time against the plain step in one run.

Usage: ``python -m scvc_lightning.benchmarks.step_options [--config ...] [--rounds 2] [--steps 60] [--compile]``.

Every option is one config line (or one environment variable for the process's threads), and each run is a real
``scvc fit`` of the same configs on the same shards through :func:`~scvc_lightning.benchmarks.fit_profile.
profile_fit`, in a process of its own (thread settings are per process), the options in ABBA order over
``--rounds`` rounds so that a drift of the machine's load falls on every option alike. Reported: the median wall
time per step without validation, and its ratio to the plain step's (below 1: faster). What each option computes is
checked against the plain step in ``tests/test_step_equivalence.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import yaml


@dataclass(frozen=True)
class StepOption:
    """One variant of the step: extra config (an overlay merged after the configs) and environment."""

    name: str
    overlay: dict = field(default_factory=dict)
    env: dict = field(default_factory=dict)
    line: str = ""  # the config line (or variable) a user sets


PLAIN = StepOption("plain: 1 torch thread, AdamW single-tensor, eager", env={"OMP_NUM_THREADS": "1"})
OPTIONS = (
    StepOption("2 torch threads", env={"OMP_NUM_THREADS": "2"},
               line="callbacks: scvc_lightning.callbacks.TorchThreads {num_threads: 2} (or OMP_NUM_THREADS=2)"),
    StepOption("2 torch threads, OMP_WAIT_POLICY=PASSIVE", env={"OMP_NUM_THREADS": "2", "OMP_WAIT_POLICY": "PASSIVE"},
               line="OMP_WAIT_POLICY=PASSIVE"),
    StepOption("AdamW foreach", {"model": {"optimizer": {"init_args": {"foreach": True}}}}, {"OMP_NUM_THREADS": "1"},
               "model.optimizer.init_args.foreach: true"),
    StepOption("AdamW fused", {"model": {"optimizer": {"init_args": {"fused": True}}}}, {"OMP_NUM_THREADS": "1"},
               "model.optimizer.init_args.fused: true"),
)
COMPILE = StepOption("torch.compile of the denoiser (inductor)", {"model": {"compile": "inductor"}},
                     {"OMP_NUM_THREADS": "1"}, "model.compile: inductor")


def time_option(option: StepOption, configs: list[str], shards: str, steps: int, tmp: Path) -> float:
    """Seconds per step (median of the timed steps' mean, validation excluded) of one fit with ``option``."""
    overlay = tmp / f"overlay-{abs(hash(option.name))}.yaml"
    overlay.write_text(yaml.safe_dump(option.overlay))
    out = tmp / "profile.json"
    args = [sys.executable, "-m", "scvc_lightning.benchmarks.fit_profile", *sum((["--config", c] for c in configs),
            []), "--config", str(overlay), "--shards", shards, "--steps", str(steps), "--json", str(out)]
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
    done = subprocess.run(args, env={**env, **option.env}, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{option.name}: the fit failed (exit {done.returncode}): {done.stderr[-2000:]}")
    return float(json.loads(out.read_text())["step_s"])


def compare(configs: list[str], shards: str, options: tuple[StepOption, ...], steps: int = 60,
            rounds: int = 2) -> list[tuple[StepOption, float, float]]:
    """(option, median s/step, ratio to the plain step) for the plain step and each option, ABBA over rounds."""
    variants = (PLAIN, *options)
    times: dict[str, list[float]] = {v.name: [] for v in variants}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            for option in (variants if r % 2 == 0 else variants[::-1]):
                times[option.name].append(time_option(option, configs, shards, steps, Path(tmp)))
    base = statistics.median(times[PLAIN.name])
    return [(v, statistics.median(times[v.name]), statistics.median(times[v.name]) / base) for v in variants]


def report(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(prog="python -m scvc_lightning.benchmarks.step_options",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", action="append", default=None,
                        help="fit configs in order (default: configs/method.yaml configs/lift/reference.yaml)")
    parser.add_argument("--shards", default="shards")
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--compile", action="store_true", help="also time model.compile: inductor (slow to build)")
    args = parser.parse_args(argv)
    configs = args.config or ["configs/method.yaml", "configs/lift/reference.yaml"]
    options = OPTIONS + ((COMPILE,) if args.compile else ())
    rows = compare(configs, args.shards, options, args.steps, args.rounds)
    lines = [f"fit step of {' + '.join(configs)} on {args.shards}, {args.steps} steps a run, {args.rounds} rounds "
             "(ABBA), median ms a step without validation", "",
             "| option | config line | ms / step | ratio to plain |", "|---|---|---:|---:|"]
    lines += [f"| {o.name} | {o.line or '-'} | {1e3 * s:.1f} | {r:.2f} |" for o, s, r in rows]
    return "\n".join(lines)


if __name__ == "__main__":
    print(report())
