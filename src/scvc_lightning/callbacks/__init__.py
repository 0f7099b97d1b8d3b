"""Lightning callbacks: the held-out covariant guard, the bucketed closed-loop evaluation, a warm-up EMA, a
step-counting progress bar and torch's thread counts.

``BucketedEval`` loads the simulator lazily, so importing this package does not import robosuite.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "CovariantGuard": "scvc_lightning.callbacks.covariant_guard",
    "BucketedEval": "scvc_lightning.callbacks.bucketed_eval",
    "WarmupEMA": "scvc_lightning.callbacks.ema",
    "StepProgressBar": "scvc_lightning.callbacks.progress",
    "TorchThreads": "scvc_lightning.callbacks.threads",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'scvc_lightning.callbacks' has no attribute {name!r}")
