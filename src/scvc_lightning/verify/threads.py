"""Run the verification's tiny tensor work on one intra-op thread.

The verifiers' tensors have a few thousand elements: extra intra-op threads only add synchronisation, which on a
loaded 2-core machine costs about 10x (measured: tier 1 in 0.6 s on one thread, 8-10 s on two).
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
