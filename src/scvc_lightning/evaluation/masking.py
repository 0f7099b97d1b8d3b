"""The masking audit of paper Sec. VI-B ("What camera-track numbers measure: the wrist audit").

One camera stream is blanked before the policy sees it: ``scene`` (the third-person ``agentview`` the camera
benchmark perturbs) or ``wrist`` (the eye-in-hand camera). The fill is

* ``black``: every pixel 0;
* ``gray``: every pixel :data:`GRAY_LEVEL` (128, the mid-level of uint8);
* ``noise``: independent uniform integers in [0, 255] per pixel and channel, drawn from a seeded generator, so a
  masked rollout is as reproducible as an unmasked one (the evaluator reseeds it from the episode seed).

The paper's argument rests on the scene-mask direction: a policy that still succeeds without the scene view did
not need it. The audit's records and summary always name the mask and the fill.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from scvc_lightning.evaluation.policy import Observation

MaskTarget = Literal["scene", "wrist"]
Fill = Literal["black", "gray", "noise"]
MASK_TARGETS: tuple[str, ...] = ("scene", "wrist")
FILLS: tuple[str, ...] = ("black", "gray", "noise")
GRAY_LEVEL = 128


def fill_image(shape: tuple[int, ...], fill: str, rng: np.random.Generator | None = None) -> np.ndarray:
    """A uint8 image of ``shape`` (H, W, 3) filled as ``fill``; ``noise`` needs ``rng``."""
    if fill == "black":
        return np.zeros(shape, dtype=np.uint8)
    if fill == "gray":
        return np.full(shape, GRAY_LEVEL, dtype=np.uint8)
    if fill == "noise":
        if rng is None:
            raise ValueError("fill='noise' needs a seeded numpy Generator (rng=np.random.default_rng(seed))")
        return rng.integers(0, 256, size=shape, dtype=np.uint8)
    raise ValueError(f"fill must be one of {FILLS}, got {fill!r}")


@dataclass(frozen=True)
class MaskSpec:
    """Which stream to blank (``target``; None = no mask) and with what (``fill``)."""

    target: str | None = None
    fill: str = "black"

    def __post_init__(self) -> None:
        if self.target is not None and self.target not in MASK_TARGETS:
            raise ValueError(f"mask must be one of {MASK_TARGETS} (or none), got {self.target!r}")
        if self.fill not in FILLS:
            raise ValueError(f"fill must be one of {FILLS}, got {self.fill!r}")

    @property
    def active(self) -> bool:
        return self.target is not None

    def describe(self) -> str:
        return "none" if self.target is None else f"{self.target} ({self.fill})"

    def extras(self) -> dict[str, str | None]:
        """What the episode records carry: ``{"mask": "none"|"scene"|"wrist", "fill": None|fill}``."""
        return {"mask": self.target or "none", "fill": self.fill if self.active else None}


class ObservationMask:
    """Applies a :class:`MaskSpec` to observations; ``reset(seed)`` reseeds the noise of one episode."""

    def __init__(self, spec: MaskSpec) -> None:
        self.spec = spec
        self._rng = np.random.default_rng(0)

    def reset(self, seed: int) -> None:
        # a stream of its own, independent of the policy's sampler noise seeded from the same episode seed
        self._rng = np.random.default_rng([int(seed), zlib.crc32(b"mask-noise")])

    def __call__(self, obs: Observation) -> Observation:
        """``obs`` with the target stream replaced (a new Observation; the input is not modified)."""
        if not self.spec.active:
            return obs
        if self.spec.target == "scene":
            return replace(obs, scene=fill_image(obs.scene.shape, self.spec.fill, self._rng))
        if obs.wrist is None:
            raise ValueError("mask='wrist' but the observation has no wrist image: the policy's layout does not "
                             "see the wrist camera (use a wrist-enabled checkpoint, block_spec cosmos_wrist)")
        return replace(obs, wrist=fill_image(obs.wrist.shape, self.spec.fill, self._rng))
