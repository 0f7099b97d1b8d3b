"""Seeds derived from named parts, stable across processes and machines (no Python ``hash`` of strings)."""

from __future__ import annotations

import zlib

import numpy as np


def derive_seed(*parts: int | str) -> int:
    """A 32-bit seed from integers and strings (strings enter through crc32), via numpy's SeedSequence."""
    entropy = [zlib.crc32(p.encode()) if isinstance(p, str) else int(p) for p in parts]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])
