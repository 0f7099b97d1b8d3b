"""Selective Cross-View Consistency (SCVC) for world action models, on PyTorch Lightning.

Public API: :class:`BlockSpec`, :class:`SelectiveConsistency` (and its functional twin
:func:`selective_consistency_loss`), :class:`SCVCModule`, :class:`PairDataModule`. Imports are lazy so that the
pure maths does not pull in Lightning or the simulator.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "BlockSpec": "scvc_lightning.blocks",
    "Frame": "scvc_lightning.blocks",
    "FrameRole": "scvc_lightning.blocks",
    "SelectiveConsistency": "scvc_lightning.consistency",
    "selective_consistency_loss": "scvc_lightning.consistency",
    "SCVCModule": "scvc_lightning.module",
    "PairDataModule": "scvc_lightning.data.datamodule",
    "CameraParams": "scvc_lightning.cameras",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'scvc_lightning' has no attribute {name!r}")
