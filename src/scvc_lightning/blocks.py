"""BlockSpec: which outputs of a world action model are conditioning, invariant or covariant.

Paper Sec. III: the WAM denoises a composite target Y = (Y_I, Y_C). The invariant block Y_I = (action chunk,
future proprio, value) is fixed by a camera change; the covariant block Y_C (future scene image) moves with it.
Conditioning entries are clean inputs, substituted into the network input and into the x0 prediction, and never
supervised. The consistency term of Eq. (1) acts on the invariant block only.

The outputs come in two kinds. A :class:`Frame` is one latent frame (C, H, W) of the video-like sequence
(B, T, C, H, W), the only kind Cosmos Policy has: it injects actions, proprio and value into frames. A
:class:`Block` is a named tensor of its own shape beside that sequence, e.g. Cosmos3's native action tokens
(B, K, A). A spec with blocks travels as one packed vector per row, (B, N), laid out by :class:`BlockLayout`
(the frames flattened in order, then each block), so that the objective's sums, the samplers and the guard act
on every element alike; with frames only, the sequence stays (B, T, C, H, W), exactly as before.

An entry's ``source`` names the batch entry it is built from (see :data:`SOURCES`); its ``role`` decides how the
objective treats it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from enum import Enum
from typing import Any, Callable, Iterable, Mapping, Sequence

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
class Block:
    """One output block that is not a latent frame: a tensor (B, *shape) of its own beside the frame sequence, built
    from a vector source of the batch (Cosmos3's action tokens: source ``action``, shape (K, A)).

    ``shape`` is optional: None takes the batch's shape of the source (``actions``: (K, A)); a given shape is
    checked against it when the layout is built.
    """

    name: str
    role: FrameRole | str
    source: str
    shape: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "role", FrameRole(self.role))
        except ValueError:
            raise ValueError(
                f"block {self.name!r}: role {self.role!r} is not one of {[r.value for r in FrameRole]}"
            ) from None
        vector_sources = sorted(s for s, (kind, _) in SOURCES.items() if kind == "vector")
        if self.source not in vector_sources:
            raise ValueError(f"block {self.name!r}: source {self.source!r} is not a vector source; a block is built "
                             f"from one of {vector_sources} (images enter as frames)")
        if self.shape is not None:
            shape = tuple(int(v) for v in self.shape)
            if not shape or any(v < 1 for v in shape):
                raise ValueError(f"block {self.name!r}: shape must be positive sizes, got {self.shape!r}")
            object.__setattr__(self, "shape", shape)

    @property
    def key(self) -> str:
        """The batch key of the block's source (``actions`` for source ``action``)."""
        return SOURCES[self.source][1]


@dataclass(frozen=True)
class BlockSpec:
    """An ordered set of frames, and optionally named blocks beside them, with one role each. Construct directly,
    from a dict, or with a preset.

    Validation: frame indices are unique and cover 0..T-1, names are unique across frames and blocks, every entry
    has exactly one role, at least one entry is invariant, and blank frames are conditioning.
    """

    frames: tuple[Frame, ...] = field(default_factory=tuple)
    blocks: tuple[Block, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        frames = tuple(f if isinstance(f, Frame) else Frame(**dict(f)) for f in self.frames)
        blocks = tuple(b if isinstance(b, Block) else Block(**dict(b)) for b in self.blocks)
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
        for b in blocks:
            if b.name in seen_names:
                raise ValueError(f"BlockSpec: block name {b.name!r} is also a frame's or another block's; names must "
                                 "be unique")
            seen_names[b.name] = b  # type: ignore[assignment]
        if not any(e.role is FrameRole.INVARIANT for e in (*frames, *blocks)):
            raise ValueError("BlockSpec: at least one frame must be invariant, or a block (the consistency term "
                             "acts there)")
        for f in frames:
            if f.source == "blank" and f.role is not FrameRole.CONDITIONING:
                raise ValueError(f"frame {f.name!r}: a blank frame carries no target and must be conditioning")
        object.__setattr__(self, "frames", tuple(sorted(frames, key=lambda f: f.index)))
        object.__setattr__(self, "blocks", blocks)

    # ---- construction -------------------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "BlockSpec":
        if "frames" not in data:
            raise ValueError(f"BlockSpec dict needs a 'frames' list, got keys {sorted(data)}")
        extra = sorted(set(data) - {"frames", "blocks"})
        if extra:
            raise ValueError(f"BlockSpec dict takes 'frames' and 'blocks', got also {extra}")
        return cls(frames=tuple(Frame(**dict(f)) for f in data["frames"]),
                   blocks=tuple(Block(**dict(b)) for b in data.get("blocks") or ()))

    def to_dict(self) -> dict[str, Any]:
        """Plain data (a checkpoint's ``block_spec``); ``blocks`` appears only when there are blocks, so a frame
        spec's dict is what it always was."""
        out: dict[str, Any] = {"frames": [{**asdict(f), "role": f.role.value} for f in self.frames]}
        if self.blocks:
            out["blocks"] = [{"name": b.name, "role": b.role.value, "source": b.source,
                              **({"shape": list(b.shape)} if b.shape is not None else {})} for b in self.blocks]
        return out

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
    def cosmos3_policy(cls) -> "BlockSpec":
        """Cosmos3's policy layout: the video latents, current scene (frame 0, conditioning, the pipeline's clean
        first latent frame) and future scene (frame 1, covariant), and the native action tokens beside them, one
        block (K, A) that is invariant: a camera move changes every pixel of the future and no action."""
        c, i, v = FrameRole.CONDITIONING, FrameRole.INVARIANT, FrameRole.COVARIANT
        return cls(frames=(Frame("scene", 0, c, "scene"), Frame("future_scene", 1, v, "future_scene")),
                   blocks=(Block("action", i, "action"),))

    @classmethod
    def preset(cls, name: str) -> "BlockSpec":
        presets = {
            "cosmos_scene_only": cls.cosmos_scene_only,
            "cosmos_wrist": lambda: cls.cosmos_wrist("third_person"),
            "cosmos_wrist_third_person": lambda: cls.cosmos_wrist("third_person"),
            "cosmos_wrist_wrist_moves": lambda: cls.cosmos_wrist("wrist_moves"),
            "cosmos3_policy": cls.cosmos3_policy,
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

    def block(self, name: str) -> Block:
        for b in self.blocks:
            if b.name == name:
                return b
        raise KeyError(f"no block named {name!r}; blocks are {[b.name for b in self.blocks]}")

    @property
    def entries(self) -> tuple[Frame | Block, ...]:
        """Every output in packing order: the frames by index, then the blocks."""
        return (*self.frames, *self.blocks)

    def sources(self) -> set[str]:
        return {e.source for e in self.entries}


@dataclass(frozen=True)
class Segment:
    """Where one entry of a :class:`BlockLayout` lies in the packed vector: elements ``start:stop``."""

    name: str
    role: FrameRole
    source: str
    start: int
    stop: int
    shape: tuple[int, ...]  # the entry's own shape: (C, H, W) for a frame

    @property
    def size(self) -> int:
        return self.stop - self.start


@dataclass(frozen=True)
class BlockLayout:
    """A :class:`BlockSpec` with concrete shapes: how its outputs pack into one vector (B, N) per row.

    The frames (T, C, H, W) come first, flattened frame by frame, then each block flattened, in spec order, so the
    packed vector of a frame-only spec is the sequence's own ``flatten(1)``. Every per-entry quantity (roles,
    the conditioning mask, a rollout row's unsupervised action) becomes a per-element one (N,) by repeating it
    over the entry's elements, and the objective's normalisation, "both sums over the same element count", then
    counts elements of entries of any size alike (method-notes, "The objective").

    Args:
        spec: the block spec.
        frame_shape: (C, H, W) of a latent frame.
        block_shapes: per block, in ``spec.blocks`` order, its shape (e.g. (K, A)).
    """

    spec: BlockSpec
    frame_shape: tuple[int, int, int]
    block_shapes: tuple[tuple[int, ...], ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "frame_shape", tuple(int(v) for v in self.frame_shape))
        shapes = tuple(tuple(int(v) for v in s) for s in self.block_shapes)
        if len(shapes) != len(self.spec.blocks):
            raise ValueError(f"BlockLayout: {len(shapes)} block shapes for blocks "
                             f"{[b.name for b in self.spec.blocks]}; give one shape per block")
        for block, shape in zip(self.spec.blocks, shapes):
            if not shape or any(v < 1 for v in shape):
                raise ValueError(f"BlockLayout: block {block.name!r} has shape {shape}; sizes must be positive")
            if block.shape is not None and block.shape != shape:
                raise ValueError(f"block {block.name!r} is declared with shape {block.shape} but its data has shape "
                                 f"{shape}; fix the spec's shape or drop it (null takes the data's)")
        object.__setattr__(self, "block_shapes", shapes)

    @classmethod
    def of(cls, spec: BlockSpec, frame_shape: Sequence[int], shapes: Mapping[str, Sequence[int]]) -> "BlockLayout":
        """The layout of ``spec`` for frames of ``frame_shape`` and block sources of ``shapes`` (batch key or block
        name -> shape without the batch dim, e.g. ``{"actions": (16, 7)}``)."""
        block_shapes = []
        for b in spec.blocks:
            shape = shapes.get(b.name, shapes.get(b.key))
            if shape is None:
                raise KeyError(f"no shape for block {b.name!r} (source {b.source!r}, batch key {b.key!r}); "
                               f"shapes known: {sorted(shapes)}")
            block_shapes.append(tuple(shape))
        return cls(spec, tuple(frame_shape), tuple(block_shapes))

    # ---- where each entry lies ------------------------------------------------------------------------------
    @property
    def frame_numel(self) -> int:
        return math.prod(self.frame_shape)

    @property
    def segments(self) -> tuple[Segment, ...]:
        out, start = [], 0
        for f in self.spec.frames:
            out.append(Segment(f.name, f.role, f.source, start, start + self.frame_numel, self.frame_shape))
            start += self.frame_numel
        for b, shape in zip(self.spec.blocks, self.block_shapes):
            out.append(Segment(b.name, b.role, b.source, start, start + math.prod(shape), shape))
            start += math.prod(shape)
        return tuple(out)

    @property
    def num_elements(self) -> int:
        """N, the packed length of one row."""
        return self.spec.num_frames * self.frame_numel + sum(math.prod(s) for s in self.block_shapes)

    def segment(self, name: str) -> Segment:
        for seg in self.segments:
            if seg.name == name:
                return seg
        raise KeyError(f"no entry named {name!r}; entries are {[s.name for s in self.segments]}")

    def shape(self, num_rows: int) -> tuple[int, int]:
        """The packed shape (B, N) of ``num_rows`` rows."""
        return (int(num_rows), self.num_elements)

    # ---- per-entry values as per-element values -----------------------------------------------------------
    def per_element(self, values: torch.Tensor) -> torch.Tensor:
        """Per-entry values (..., E), E = frames + blocks in packing order, repeated over each entry's elements:
        (..., N)."""
        sizes = torch.tensor([seg.size for seg in self.segments], device=values.device)
        if values.shape[-1] != sizes.numel():
            raise ValueError(f"per_element takes one value per entry ({sizes.numel()}), got shape "
                             f"{tuple(values.shape)}")
        return values.repeat_interleave(sizes, dim=-1)

    def entry_flags(self, keep: Callable[[Segment], bool]) -> torch.Tensor:
        """(E,) bool, one per entry: ``keep(segment)``."""
        return torch.tensor([bool(keep(seg)) for seg in self.segments], dtype=torch.bool)

    def mask(self, roles: Iterable[FrameRole | str], device: torch.device | None = None) -> torch.Tensor:
        """Boolean (N,) mask of the elements of the entries whose role is in ``roles``."""
        wanted = {FrameRole(r) for r in roles}
        return self.per_element(self.entry_flags(lambda seg: seg.role in wanted)).to(device)

    def role_ids(self, device: torch.device | None = None) -> torch.Tensor:
        """(N,) long: 0 conditioning, 1 invariant, 2 covariant, per element."""
        order = list(FrameRole)
        ids = torch.tensor([order.index(seg.role) for seg in self.segments], dtype=torch.long)
        return self.per_element(ids).to(device)

    # ---- packing ----------------------------------------------------------------------------------------------
    def pack(self, frames: torch.Tensor, blocks: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """frames (B, T, C, H, W) and each block (B, *shape) -> the packed (B, N)."""
        expected = (self.spec.num_frames, *self.frame_shape)
        if tuple(frames.shape[1:]) != expected:
            raise ValueError(f"pack: frames have shape {tuple(frames.shape)}, the layout (B, {expected})")
        rows = frames.shape[0]  # may be 0: the perturbed branch of a batch without pairs
        parts = [frames.reshape(rows, self.spec.num_frames * self.frame_numel)]
        for b, shape in zip(self.spec.blocks, self.block_shapes):
            x = blocks[b.name]
            if tuple(x.shape) != (rows, *shape):
                raise ValueError(f"pack: block {b.name!r} has shape {tuple(x.shape)}, the layout ({rows}, {shape})")
            parts.append(x.reshape(rows, math.prod(shape)).to(frames.dtype))
        return torch.cat(parts, dim=1)

    def unpack(self, packed: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The packed (B, N) (or any (B, N) per-element tensor, e.g. levels or masks) -> frames (B, T, C, H, W)
        and each block (B, *shape); views of ``packed``, no copies."""
        if packed.dim() != 2 or packed.shape[1] != self.num_elements:
            raise ValueError(f"unpack: expected packed (B, {self.num_elements}), got {tuple(packed.shape)}")
        rows = packed.shape[0]
        num_frame_elements = self.spec.num_frames * self.frame_numel
        frames = packed[:, :num_frame_elements].reshape(rows, self.spec.num_frames, *self.frame_shape)
        blocks, start = {}, num_frame_elements
        for b, shape in zip(self.spec.blocks, self.block_shapes):
            size = math.prod(shape)
            blocks[b.name] = packed[:, start:start + size].reshape(rows, *shape)
            start += size
        return frames, blocks
