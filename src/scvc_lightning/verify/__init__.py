"""Runnable checks of the paper's claims (``scvc verify``).

- :mod:`~scvc_lightning.verify.shrinkage`: tier 1, exact minimisers of the package objective (Proposition 2).
- :mod:`~scvc_lightning.verify.trained_shrinkage`: tier 2, a trained own-view network against
  1 / (1 + 2 lambda (1 - rho)).
- :mod:`~scvc_lightning.verify.noise_pairing`: Proposition 3, independent vs shared noise draws.
- :mod:`~scvc_lightning.verify.action_frame`: Assumption 1, actions as base-frame end-effector deltas.
- :mod:`~scvc_lightning.verify.laws`: the laws and the measured-vs-predicted cell.

The verifiers' tensors have a few thousand elements, so they run on one intra-op thread (:func:`single_thread`):
extra threads only add synchronisation, which on a loaded 2-core machine costs about 10x (measured: tier 1 in
0.6 s on one thread, 8-10 s on two).
"""

from __future__ import annotations

import contextlib
from typing import Iterator

import torch


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """Set ``torch.set_num_threads(1)`` for the block and restore the previous count after it."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)
