"""The row type of ``scvc bench``, its goals, the machine facts and the timing helpers every row shares."""

from __future__ import annotations

import datetime as dt
import os
import platform
import statistics
import time
from dataclasses import dataclass
from typing import Any, Callable

import torch

from scvc_lightning.errors import SCVCError

GOAL_STEP_RATIO = 1.03
GOAL_BRANCH_RATIO = 0.9
GOAL_DATA_OVER_CONSUMPTION = 10.0
GOAL_DATA_OVER_RAW = 0.5
GOAL_EVAL_SPEEDUP = 2.0
EVAL_BATCH_SIZE = 8  # the lock-step batch of the evaluation rows (EvalConfig's default)


@dataclass
class Row:
    """One line of the table: the figure, what was measured, what it is compared with, and the goal."""

    figure: str
    measured: str
    reference: str = ""
    ratio: str = ""
    goal: str = ""
    note: str = ""


def not_measured(figure: str, why: str) -> Row:
    return Row(figure, f"not measured: {why}")


class DeviceUnavailable(SCVCError, RuntimeError):
    """``scvc bench --device cuda`` where torch sees no CUDA device; the message says where the rows can run."""


DEVICES = ("cpu", "cuda")


def resolve_device(name: str | None) -> torch.device:
    """The device the rows run on: ``name`` (cpu or cuda), or CUDA when torch sees one and the CPU otherwise.

    ``cuda`` without a CUDA device raises :class:`DeviceUnavailable` (one line: the problem and what to do)."""
    if name is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name not in DEVICES:
        raise ValueError(f"device {name!r}: choose from {', '.join(DEVICES)}")
    if name == "cuda" and not torch.cuda.is_available():
        build = f"CUDA {torch.version.cuda} build" if torch.version.cuda else "a CPU-only build"
        raise DeviceUnavailable(
            f"--device cuda, but torch sees no CUDA device (torch {torch.__version__}, {build}); run it on a machine "
            "with a GPU (scripts/gpu_check.sh runs the GPU rows), or use --device cpu for the CPU rows")
    return torch.device(name)


# ----------------------------------------------------------------------------------------------------------------
# Machine facts and helpers


def machine_facts() -> dict[str, str]:
    load = os.getloadavg()
    facts = {
        "date": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "cpu": f"{os.cpu_count()} cores ({platform.processor() or platform.machine()})",
        "load average at start (1/5/15 min)": f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}",
        "python / torch": f"{platform.python_version()} / {torch.__version__}",
        "torch threads": str(torch.get_num_threads()),
        "device": torch.cuda.get_device_name(0) if torch.cuda.is_available() else "CPU only",
    }
    if torch.cuda.is_available():
        total = torch.cuda.get_device_properties(0).total_memory
        facts["device"] += f" ({total / 2 ** 30:.0f} GiB, CUDA {torch.version.cuda})"
    return facts


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def interleaved_times(fns: dict[str, Callable[[], Any]], num_rounds: int, num_warmup: int,
                      device: torch.device) -> dict[str, list[float]]:
    """Seconds per call of each function. Round ``r`` runs the names rotated by ``r`` and, every other pass of
    rotations, reversed (two arms: AB BA BA AB ...), so each arm takes every position equally often and slow drift
    and position effects cancel."""
    names = list(fns)
    for _ in range(num_warmup):
        for name in names:
            fns[name]()
    _sync(device)
    times: dict[str, list[float]] = {name: [] for name in names}
    for r in range(num_rounds):
        order = names[r % len(names):] + names[:r % len(names)]
        for name in (order[::-1] if (r // len(names)) % 2 else order):
            start = time.perf_counter()
            fns[name]()
            _sync(device)
            times[name].append(time.perf_counter() - start)
    return times


def paired_ratio(numerator: list[float], denominator: list[float]) -> float:
    """Median of the per-round ratios (each round measures both arms back to back)."""
    return statistics.median(a / b for a, b in zip(numerator, denominator))


def ms(seconds: float) -> str:
    """A duration as the table writes it: milliseconds, one decimal."""
    return f"{seconds * 1e3:.1f} ms"


def mib(num_bytes: float) -> str:
    """A memory figure as the table writes it: whole MiB."""
    return f"{num_bytes / 2 ** 20:.0f} MiB"


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    """The batch with every tensor on ``device`` (other entries as they are)."""
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
