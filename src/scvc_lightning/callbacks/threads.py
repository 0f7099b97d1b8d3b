"""TorchThreads: torch's intra-op (and inter-op) thread counts of a fit, as one config line.

A process setting rather than a model's, so a callback: it applies them in ``setup``, which every process of a run
executes (each DDP rank; DataLoader workers keep torch's one thread). Measured on 2 idle CPU cores (issue 27,
``python -m scvc_lightning.benchmarks.step_options``): the reference fit with one loader worker runs its step in
2 threads about 1.4x faster than in 1, and ``OMP_WAIT_POLICY=PASSIVE`` takes the gain back; with two fits side by
side on those 2 cores, 1 thread each (the experiment engine's setting when it runs jobs in parallel).
"""

from __future__ import annotations

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback
from typing_extensions import override


class TorchThreads(Callback):
    """Set ``torch.set_num_threads(num_threads)`` (and the inter-op count) when the run sets up.

    Args:
        num_threads: intra-op threads; None leaves torch's default (the machine's cores, or ``OMP_NUM_THREADS``).
        num_interop_threads: inter-op threads; None leaves torch's default. torch accepts it once per process,
            before any inter-op work, so a later different value is refused by torch with its own message.
    """

    def __init__(self, num_threads: int | None = None, num_interop_threads: int | None = None) -> None:
        for name, value in (("num_threads", num_threads), ("num_interop_threads", num_interop_threads)):
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ValueError(f"TorchThreads: {name} must be an integer >= 1 or null, got {value!r}")
        self.num_threads, self.num_interop_threads = num_threads, num_interop_threads

    @override
    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if self.num_threads is not None:
            torch.set_num_threads(self.num_threads)
        if self.num_interop_threads is not None and torch.get_num_interop_threads() != self.num_interop_threads:
            torch.set_num_interop_threads(self.num_interop_threads)
