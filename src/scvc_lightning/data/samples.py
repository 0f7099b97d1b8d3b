"""Encode and decode one pair sample's WebDataset members (schema in :mod:`scvc_lightning.data.schema`).

Every member is bytes in a format that cannot execute code: PNG, ``.npy`` read with ``allow_pickle=False``,
JSON, text. ``checksum.txt`` is a sha256 over every other member so that a corrupted payload, which tar readers
pass silently, is caught per sample.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import math
from typing import Any, Callable, Mapping

import numpy as np

from scvc_lightning.data import schema
from scvc_lightning.errors import SCVCError


class SampleError(SCVCError, ValueError):
    """A sample that violates the pair schema; the message names the sample key and the member."""


def encode_png(image: np.ndarray) -> bytes:
    from PIL import Image

    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise SampleError(f"images are uint8 (H, W, 3); got dtype {image.dtype} and shape {image.shape}")
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


def decode_png_reference(data: bytes) -> np.ndarray:
    """Decode an RGB PNG with Pillow: the reference decoder (and the fallback of :func:`decode_png`)."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        if im.mode != "RGB":
            raise SampleError(f"expected an RGB PNG, got mode {im.mode!r}")
        return np.asarray(im, dtype=np.uint8).copy()


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@functools.lru_cache(maxsize=None)
def _opencv() -> Any:
    """OpenCV (a dependency of robosuite) when it is importable and reads PNGs straight to RGB, else None."""
    try:
        import cv2
    except ImportError:
        return None
    return cv2 if hasattr(cv2, "IMREAD_COLOR_RGB") else None


def load_decoders() -> None:
    """Import the PNG decoder now: called in the main process before DataLoader workers fork, so that each
    worker inherits the module instead of importing it again in every epoch."""
    _opencv()


def decode_png(data: bytes) -> np.ndarray:
    """Decode an RGB PNG to uint8 (H, W, 3): bit for bit what :func:`decode_png_reference` returns, faster.

    An 8-bit RGB PNG (IHDR colour type 2, what :func:`encode_png` writes) goes through OpenCV's libpng decoder,
    which skips Pillow's per-image Python work; anything else (another mode or depth, a decoder error, no
    OpenCV) goes to Pillow, which decodes or refuses it as before. PNG is lossless, so both give the same pixels
    (``tests/data/test_fast_path.py`` compares them).
    """
    cv2 = _opencv()
    if cv2 is not None and data[:8] == _PNG_SIGNATURE and data[12:16] == b"IHDR" and data[24] == 8 and data[25] == 2:
        try:
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB | cv2.IMREAD_IGNORE_ORIENTATION)
        except cv2.error:
            image = None
        shape = (int.from_bytes(data[20:24], "big"), int.from_bytes(data[16:20], "big"), 3)  # (H, W, 3)
        if image is not None and image.dtype == np.uint8 and image.shape == shape:
            return image
    return decode_png_reference(data)


def encode_npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


_NPY_HEADERS: dict[bytes, tuple[np.dtype, tuple[int, ...], bool]] = {}  # header bytes -> (dtype, shape, fortran)
_NPY_V1 = b"\x93NUMPY\x01\x00"


def decode_npy(data: bytes) -> np.ndarray:
    """Decode ``.npy`` bytes without unpickling: the array ``np.load(..., allow_pickle=False)`` returns.

    A version 1.0 header is parsed once per distinct header (the samples of a shard repeat the same few), which
    saves numpy's ``ast.literal_eval`` per member; object dtypes, other versions, short data and anything else
    go to ``np.load``, which decodes or refuses them as before.
    """
    if data[:8] == _NPY_V1 and len(data) >= 10:
        end = 10 + int.from_bytes(data[8:10], "little")
        header = data[:end]
        parsed = _NPY_HEADERS.get(header)
        if parsed is None:
            stream = io.BytesIO(header)
            try:
                np.lib.format.read_magic(stream)
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(stream)
            except ValueError:
                pass
            else:
                if not dtype.hasobject and stream.tell() == end and len(_NPY_HEADERS) < 256:
                    parsed = _NPY_HEADERS[header] = (dtype, tuple(shape), bool(fortran))
        if parsed is not None:
            dtype, shape, fortran = parsed
            count = math.prod(shape)
            if count and len(data) - end >= count * dtype.itemsize:
                flat = np.frombuffer(data, dtype=dtype, count=count, offset=end)
                return (flat.reshape(shape[::-1]).transpose() if fortran else flat.reshape(shape)).copy(order="K")
    return np.load(io.BytesIO(data), allow_pickle=False)


def member_checksum(members: Mapping[str, bytes]) -> str:
    """sha256 over (name, length, bytes) of every member except ``checksum.txt``, in sorted name order."""
    h = hashlib.sha256()
    for name in sorted(members):
        if name == schema.CHECKSUM_TXT or name.startswith("__"):
            continue
        data = members[name]
        h.update(name.encode())
        h.update(len(data).to_bytes(8, "little"))
        h.update(data)
    return h.hexdigest()


def encode_sample(
    key: str,
    *,
    nominal_current: np.ndarray,
    nominal_future: np.ndarray,
    proprio: np.ndarray,
    proprio_future: np.ndarray,
    actions: np.ndarray,
    value: float,
    meta: Mapping[str, Any],
    perturbed_current: np.ndarray | None = None,
    perturbed_future: np.ndarray | None = None,
    wrist_current: np.ndarray | None = None,
    wrist_future: np.ndarray | None = None,
) -> dict[str, bytes]:
    """Build the members of one sample as a WebDataset dict (``__key__`` plus ``<member>: bytes``)."""
    if "." in key or "/" in key or not key:
        raise SampleError(f"sample key {key!r} must be non-empty and contain no '.' or '/' (WebDataset splits on them)")
    missing = [f for f in schema.META_FIELDS if f not in meta]
    if missing:
        raise SampleError(f"sample {key}: meta.json lacks {missing}")
    is_demo = meta["kind"] == schema.KIND_DEMO
    if meta["kind"] not in (schema.KIND_DEMO, schema.KIND_ROLLOUT):
        raise SampleError(f"sample {key}: kind must be 'demo' or 'rollout', got {meta['kind']!r}")
    if is_demo != (perturbed_current is not None and perturbed_future is not None):
        raise SampleError(f"sample {key}: demo rows need both perturbed images, rollout rows must have none")
    if (wrist_current is None) != (wrist_future is None):
        raise SampleError(f"sample {key}: give both wrist images or neither")
    members: dict[str, bytes] = {
        schema.NOMINAL_CURRENT: encode_png(nominal_current),
        schema.NOMINAL_FUTURE: encode_png(nominal_future),
        schema.PROPRIO_NPY: encode_npy(np.asarray(proprio, dtype=np.float32)),
        schema.PROPRIO_FUTURE_NPY: encode_npy(np.asarray(proprio_future, dtype=np.float32)),
        schema.ACTIONS_NPY: encode_npy(np.asarray(actions, dtype=np.float32)),
        schema.VALUE_NPY: encode_npy(np.asarray([value], dtype=np.float32)),
        schema.META_JSON: json.dumps(dict(meta), sort_keys=True).encode(),
    }
    if is_demo:
        members[schema.PERTURBED_CURRENT] = encode_png(perturbed_current)
        members[schema.PERTURBED_FUTURE] = encode_png(perturbed_future)
    if wrist_current is not None:
        members[schema.WRIST_CURRENT_PNG] = encode_png(wrist_current)
        members[schema.WRIST_FUTURE_PNG] = encode_png(wrist_future)
    members[schema.CHECKSUM_TXT] = member_checksum(members).encode()
    return {"__key__": key, **members}


def map_images(sample: Mapping[str, Any], fn: Callable[[np.ndarray], np.ndarray]) -> dict[str, Any]:
    """An encoded sample (:func:`encode_sample`) with every image member replaced by ``fn(image)`` (uint8
    (H, W, 3) in and out) and its checksum recomputed; the other members are kept byte for byte."""
    images = {f"{name}.png" for name in schema.IMAGE_MEMBER_NAMES}
    members = {name: (encode_png(fn(decode_png(data))) if name in images else data)
               for name, data in sample.items() if not name.startswith("__") and name != schema.CHECKSUM_TXT}
    members[schema.CHECKSUM_TXT] = member_checksum(members).encode()
    return {"__key__": sample["__key__"], **members}


def decode_sample(raw: Mapping[str, Any]) -> dict[str, Any]:
    """Verify and decode one raw WebDataset sample (``__key__`` + member bytes) into numpy arrays and metadata.

    Raises :class:`SampleError` naming the key and the problem for a missing member, an unknown extension, a
    checksum mismatch or a shape that breaks the schema.
    """
    key = raw.get("__key__", "<no key>")
    where = f" (shard {raw['__url__']})" if "__url__" in raw else ""
    members = {k: v for k, v in raw.items() if not k.startswith("__")}
    for name in members:
        if not name.endswith(schema.ALLOWED_EXTENSIONS):
            raise SampleError(
                f"sample {key}{where}: member {name!r} has an extension outside {schema.ALLOWED_EXTENSIONS}; "
                "members that would need unpickling (.pyd, .pickle, ...) are refused"
            )
    missing = [m for m in schema.REQUIRED_MEMBERS if m not in members]
    if missing:
        raise SampleError(f"sample {key}{where}: missing member(s) {missing}; regenerate the shard with `scvc render`")
    stored = members[schema.CHECKSUM_TXT].decode(errors="replace").strip()
    actual = member_checksum(members)
    if stored != actual:
        raise SampleError(f"sample {key}{where}: checksum mismatch (stored {stored[:12]}…, computed {actual[:12]}…): "
                          "the payload is corrupted")
    meta = json.loads(members[schema.META_JSON])
    is_demo = meta.get("kind") == schema.KIND_DEMO
    if is_demo:
        missing = [m for m in schema.PAIR_MEMBERS if m not in members]
        if missing:
            raise SampleError(f"sample {key}{where}: demo row is missing {missing}")
    out: dict[str, Any] = {
        "key": key,
        "meta": meta,
        "nominal_current": decode_png(members[schema.NOMINAL_CURRENT]),
        "nominal_future": decode_png(members[schema.NOMINAL_FUTURE]),
        "proprio": decode_npy(members[schema.PROPRIO_NPY]).astype(np.float32, copy=False),
        "proprio_future": decode_npy(members[schema.PROPRIO_FUTURE_NPY]).astype(np.float32, copy=False),
        "actions": decode_npy(members[schema.ACTIONS_NPY]).astype(np.float32, copy=False),
        "value": decode_npy(members[schema.VALUE_NPY]).astype(np.float32, copy=False).reshape(1),
    }
    if is_demo:
        out["perturbed_current"] = decode_png(members[schema.PERTURBED_CURRENT])
        out["perturbed_future"] = decode_png(members[schema.PERTURBED_FUTURE])
    if schema.WRIST_CURRENT_PNG in members:
        out["wrist_current"] = decode_png(members[schema.WRIST_CURRENT_PNG])
        out["wrist_future"] = decode_png(members[schema.WRIST_FUTURE_PNG])
    for name in schema.IMAGE_MEMBER_NAMES:  # stored latents, when the shard has them (scvc render --latents)
        member = f"{schema.LATENT_MEMBER_PREFIX}{name}.npy"
        if member in members:
            out[f"{schema.LATENT_MEMBER_PREFIX}{name}"] = decode_npy(members[member]).astype(np.float32)
    if out["actions"].ndim != 2:
        raise SampleError(f"sample {key}{where}: actions must be (K, A), got shape {out['actions'].shape}")
    return out
