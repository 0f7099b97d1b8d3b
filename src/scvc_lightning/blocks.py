"""BlockSpec: which latent frames of a world-action-model sequence are conditioning, invariant or covariant.

Paper Sec. III: the WAM denoises a composite target Y = (Y_I, Y_C). The invariant block Y_I = (action chunk,
future proprio, value) is fixed by a camera change; the covariant block Y_C (future scene image) moves with it.
Conditioning frames are clean inputs, substituted into the network input and into the x0 prediction, and never
supervised. The consistency term of Eq. (1) acts on the invariant block only.

A frame's ``source`` names the batch entry it is built from (see :data:`SOURCES`); its ``role`` decides how the
objective treats it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from enum import Enum
from typing import Any, Iterable, Mapping

import torch

from scvc_lightning import batch_keys as keys


class FrameRole(str, Enum):
    CONDITIONING = "conditioning"
    INVARIANT = "invariant"
    COVARIANT = "covariant"


# source name -> (kind, batch key). "image" sources are per-view images (B, V, 3, H, W) encoded by the frame codec;
# "vector" sources are injected into a frame; "blank" is all zeros.
SOURCES: dict[str, tuple[str, str | None]] = {
    "blank": ("blank", None),
    "proprio": ("vector", keys.PROPRIO),
    "scene": ("image", keys.IMAGE_CURRENT),
    "wrist": ("image", keys.WRIST_CURRENT),
    "action": ("vector", keys.ACTIONS),
    "future_proprio": ("vector", keys.PROPRIO_FUTURE),
    "future_scene": ("image", keys.IMAGE_FUTURE),
    "future_wrist": ("image", keys.WRIST_FUTURE),
    "value": ("vector", keys.VALUE),
}

PAIR_TYPES = ("third_person", "wrist_moves")


@dataclass(frozen=True)
class Frame:
    """One latent frame: its position in the sequence, its role and the batch source it is built from."""

    name: str
    index: int
    role: FrameRole | str
    source: str

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "role", FrameRole(self.role))
        except ValueError:
            raise ValueError(
                f"frame {self.name!r}: role {self.role!r} is not one of {[r.value for r in FrameRole]}"
            ) from None
        if self.source not in SOURCES:
            raise ValueError(f"frame {self.name!r}: source {self.source!r} is not one of {sorted(SOURCES)}")
        if not isinstance(self.index, int) or self.index < 0:
            raise ValueError(f"frame {self.name!r}: index must be a non-negative int, got {self.index!r}")


@dataclass(frozen=True)
class BlockSpec:
    """An ordered set of frames with one role each. Construct directly, from a dict, or with a preset.

    Validation: indices are unique and cover 0..T-1, names are unique, every frame has exactly one role, at least
    one frame is invariant, and blank frames are conditioning.
    """

    frames: tuple[Frame, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        frames = tuple(f if isinstance(f, Frame) else Frame(**dict(f)) for f in self.frames)
        if not frames:
            raise ValueError("BlockSpec needs at least one frame")
        seen_names: dict[str, Frame] = {}
        seen_index: dict[int, Frame] = {}
        for f in frames:
            if f.name in seen_names:
                raise ValueError(f"BlockSpec: frame name {f.name!r} appears twice; names must be unique")
            if f.index in seen_index:
                raise ValueError(
                    f"BlockSpec: frames {seen_index[f.index].name!r} and {f.name!r} share index {f.index}; "
                    "each latent frame has exactly one role"
                )
            seen_names[f.name] = f
            seen_index[f.index] = f
        expected = set(range(len(frames)))
        if set(seen_index) != expected:
            gaps = sorted(expected - set(seen_index))
            extra = [seen_index[i].name for i in sorted(set(seen_index) - expected)]
            raise ValueError(
                f"BlockSpec: indices must cover 0..{len(frames) - 1} without gaps; missing {gaps}, "
                f"out of range: frames {extra}"
            )
        if not any(f.role is FrameRole.INVARIANT for f in frames):
            raise ValueError("BlockSpec: at least one frame must be invariant (the consistency term acts there)")
        for f in frames:
            if f.source == "blank" and f.role is not FrameRole.CONDITIONING:
                raise ValueError(f"frame {f.name!r}: a blank frame carries no target and must be conditioning")
        object.__setattr__(self, "frames", tuple(sorted(frames, key=lambda f: f.index)))

    # ---- construction -------------------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "BlockSpec":
        if "frames" not in data:
            raise ValueError(f"BlockSpec dict needs a 'frames' list, got keys {sorted(data)}")
        return cls(frames=tuple(Frame(**dict(f)) for f in data["frames"]))

    def to_dict(self) -> dict[str, Any]:
        return {"frames": [{**asdict(f), "role": f.role.value} for f in self.frames]}

    @classmethod
    def from_yaml(cls, text: str) -> "BlockSpec":
        import yaml

        return cls.from_dict(yaml.safe_load(text))

    def to_yaml(self) -> str:
        import yaml

        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    @classmethod
    def cosmos_scene_only(cls) -> "BlockSpec":
        """The 7-frame Cosmos Policy scene-only layout (method-notes): invariant {3, 4, 6}, covariant {5}.

        The release's frame order without its wrist frames (NVlabs/cosmos-policy ``datasets/libero_dataset.py`` with
        ``use_wrist_images=False``): blank, proprio, scene, action, future proprio, future scene, value."""
        c, i, v = FrameRole.CONDITIONING, FrameRole.INVARIANT, FrameRole.COVARIANT
        return cls(frames=(
            Frame("blank", 0, c, "blank"),
            Frame("proprio", 1, c, "proprio"),
            Frame("scene", 2, c, "scene"),
            Frame("action", 3, i, "action"),
            Frame("future_proprio", 4, i, "future_proprio"),
            Frame("future_scene", 5, v, "future_scene"),
            Frame("value", 6, i, "value"),
        ))

    @classmethod
    def cosmos_wrist(cls, pair_type: str = "third_person") -> "BlockSpec":
        """The 9-frame wrist-enabled layout. A ``third_person`` pair moves only the scene camera, so the future
        wrist frame is invariant; a ``wrist_moves`` pair makes it covariant.

        The released LIBERO checkpoint's order (``experiments/robot/libero/run_libero_eval.py``: "0: blank, 1: curr
        proprio, 2: curr wrist img, 3: curr primary img, 4: action, 5: future proprio, 6: future wrist img, 7:
        future primary img, 8: value"; ``state_t=9`` with 4 conditioning frames in its LIBERO config)."""
        if pair_type not in PAIR_TYPES:
            raise ValueError(f"pair_type must be one of {PAIR_TYPES}, got {pair_type!r}")
        c, i, v = FrameRole.CONDITIONING, FrameRole.INVARIANT, FrameRole.COVARIANT
        wrist_role = i if pair_type == "third_person" else v
        return cls(frames=(
            Frame("blank", 0, c, "blank"),
            Frame("proprio", 1, c, "proprio"),
            Frame("wrist", 2, c, "wrist"),
            Frame("scene", 3, c, "scene"),
            Frame("action", 4, i, "action"),
            Frame("future_proprio", 5, i, "future_proprio"),
            Frame("future_wrist", 6, wrist_role, "future_wrist"),
            Frame("future_scene", 7, v, "future_scene"),
            Frame("value", 8, i, "value"),
        ))

    @classmethod
    def preset(cls, name: str) -> "BlockSpec":
        presets = {
            "cosmos_scene_only": cls.cosmos_scene_only,
            "cosmos_wrist": lambda: cls.cosmos_wrist("third_person"),
            "cosmos_wrist_third_person": lambda: cls.cosmos_wrist("third_person"),
            "cosmos_wrist_wrist_moves": lambda: cls.cosmos_wrist("wrist_moves"),
        }
        if name not in presets:
            raise ValueError(f"unknown BlockSpec preset {name!r}; choose one of {sorted(presets)}")
        return presets[name]()

    @classmethod
    def coerce(cls, spec: "BlockSpec | str | Mapping[str, Any]") -> "BlockSpec":
        """Accept a BlockSpec, a preset name or a dict (as LightningCLI and checkpoints hand them over)."""
        if isinstance(spec, BlockSpec):
            return spec
        if isinstance(spec, str):
            return cls.preset(spec)
        if isinstance(spec, Mapping):
            return cls.from_dict(spec)
        raise TypeError(f"cannot build a BlockSpec from {type(spec).__name__}: {spec!r}")

    # ---- queries ------------------------------------------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        return len(self.frames)

    def indices(self, role: FrameRole | str) -> tuple[int, ...]:
        role = FrameRole(role)
        return tuple(f.index for f in self.frames if f.role is role)

    @property
    def conditioning(self) -> tuple[int, ...]:
        return self.indices(FrameRole.CONDITIONING)

    @property
    def invariant(self) -> tuple[int, ...]:
        return self.indices(FrameRole.INVARIANT)

    @property
    def covariant(self) -> tuple[int, ...]:
        return self.indices(FrameRole.COVARIANT)

    def mask(self, roles: Iterable[FrameRole | str], device: torch.device | None = None) -> torch.Tensor:
        """Boolean (T,) mask of the frames whose role is in ``roles``."""
        wanted = {FrameRole(r) for r in roles}
        return torch.tensor([f.role in wanted for f in self.frames], dtype=torch.bool, device=device)

    def role_ids(self, device: torch.device | None = None) -> torch.Tensor:
        """(T,) long: 0 conditioning, 1 invariant, 2 covariant — for frame-role embeddings."""
        order = list(FrameRole)
        return torch.tensor([order.index(f.role) for f in self.frames], dtype=torch.long, device=device)

    def frame(self, name: str) -> Frame:
        for f in self.frames:
            if f.name == name:
                return f
        raise KeyError(f"no frame named {name!r}; frames are {[f.name for f in self.frames]}")

    def sources(self) -> set[str]:
        return {f.source for f in self.frames}
