"""Encoded latents stored in the pair shards, so that training does not run the frame codec (a VAE) every step.

``scvc render --latents CONFIG`` (or :func:`add_latents`) encodes every image member of every shard with a frame
codec and rewrites the shard with one more member per image, ``latent_<image>.npy`` float32 (C, h, w)
(:mod:`scvc_lightning.data.schema`), then records in the shard's ``index.json`` entry which codec made them::

    "latents": {"codec": "scvc_lightning.wan.WanVAECodec", "init": {...}, "fingerprint": sha256 of its weights,
                "frame_shape": [C, h, w]}

A shard is rewritten atomically with fresh per-sample checksums (the images and every other member unchanged) and
re-indexed; a shard whose entry already records the same fingerprint is skipped, so the pass resumes. Batches then
carry ``latent_image_current`` etc. (B, V, C, h, w) beside the images (:func:`latent_batch`), and
:class:`~scvc_lightning.module.SCVCModule` takes them instead of encoding, after checking that its own codec has
the recorded fingerprint (a model whose codec differs is refused; ``model.use_stored_latents: false`` encodes).
"""

from __future__ import annotations

import hashlib
import importlib
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from scvc_lightning.data import schema
from scvc_lightning.data.samples import decode_sample, encode_npy, member_checksum
from scvc_lightning.data.shards import ShardError, iter_raw_samples, load_index, update_index, write_shard_atomic

LATENTS_ENTRY = "latents"


def latent_member(image: str) -> str:
    """``nominal_current`` -> ``latent_nominal_current.npy``."""
    return f"{schema.LATENT_MEMBER_PREFIX}{image}.npy"


def codec_fingerprint(codec: torch.nn.Module) -> str:
    """Identifies the latents a codec makes: its own ``fingerprint()`` when it has one, else a sha256 over its class
    and its state (a codec without weights, like space-to-depth, is its class and arguments)."""
    own = getattr(codec, "fingerprint", None)
    if callable(own):
        return str(own())
    h = hashlib.sha256(f"{type(codec).__module__}.{type(codec).__qualname__}:{codec!r}".encode())
    for name, tensor in sorted(codec.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()


def codec_record(codec: torch.nn.Module, frame_shape: Sequence[int], init: Mapping[str, Any] | None = None) -> dict:
    """The ``latents`` entry of a shard encoded with ``codec``."""
    return {"codec": f"{type(codec).__module__}.{type(codec).__qualname__}", "init": dict(init or {}),
            "fingerprint": codec_fingerprint(codec), "frame_shape": [int(v) for v in frame_shape]}


def build_codec(path: str | Path) -> tuple[torch.nn.Module, dict]:
    """The frame codec of a YAML file: a fit config (its ``model.codec``) or one ``class_path`` / ``init_args``."""
    from omegaconf import OmegaConf

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--latents {path}: no such file (give a fit config with model.codec, e.g. "
                                "configs/cosmos/tiny_wan.yaml, or a YAML with class_path / init_args)")
    # resolved as LightningCLI's omegaconf mode resolves it (e.g. ${oc.env:COSMOS_PREDICT2}), the codec alone: a
    # fit overlay may interpolate keys of the configs it is composed with (a logger named after ${model.frames})
    loaded = OmegaConf.load(path)
    codec = OmegaConf.select(loaded, "model.codec", default=None)
    spec = OmegaConf.to_container(codec if codec is not None else loaded, resolve=True) or {}
    if not isinstance(spec, Mapping) or "class_path" not in spec:
        raise ValueError(f"--latents {path}: found no codec (a `model.codec` or a top-level `class_path` with "
                         "`init_args`)")
    module_name, _, name = str(spec["class_path"]).rpartition(".")
    cls = getattr(importlib.import_module(module_name), name)
    init = dict(spec.get("init_args") or {})
    return cls(**init).eval(), {"class_path": spec["class_path"], "init_args": init}


@torch.no_grad()
def _encode_images(codec: torch.nn.Module, images: list[np.ndarray], batch_size: int) -> list[np.ndarray]:
    out = []
    for start in range(0, len(images), batch_size):
        chunk = torch.from_numpy(np.stack([im.transpose(2, 0, 1) for im in images[start:start + batch_size]]))
        out.extend(codec.encode(chunk).float().cpu().numpy())
    return out


def add_latents(shard_dir: str | Path, codec: torch.nn.Module, *, init: Mapping[str, Any] | None = None,
                batch_size: int = 16, progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Encode every image of every indexed shard with ``codec`` and store the latents in the shard (module doc).

    Returns ``{"num_encoded_shards", "num_skipped_shards", "num_images", "fingerprint", "frame_shape"}``."""
    shard_dir = Path(shard_dir)
    index = load_index(shard_dir)
    fingerprint = codec_fingerprint(codec)
    summary: dict[str, Any] = {"num_encoded_shards": 0, "num_skipped_shards": 0, "num_images": 0,
                               "fingerprint": fingerprint, "frame_shape": None}
    for entry in index.entries():
        if entry.get(LATENTS_ENTRY, {}).get("fingerprint") == fingerprint:
            summary["num_skipped_shards"] += 1
            summary["frame_shape"] = entry[LATENTS_ENTRY]["frame_shape"]
            continue
        raws = list(iter_raw_samples(index.path(entry)))
        if len(raws) != entry["num_samples"]:
            raise ShardError(f"shard {index.path(entry)}: read {len(raws)} samples, the index lists "
                             f"{entry['num_samples']}; verify the shards (`PairDataModule(verify='full')`) first")
        decoded = [decode_sample(raw) for raw in raws]
        slots = [(i, name) for i, d in enumerate(decoded) for name in schema.IMAGE_MEMBER_NAMES if name in d]
        latents = _encode_images(codec, [decoded[i][name] for i, name in slots], batch_size)
        samples = []
        for raw in raws:
            samples.append({k: v for k, v in raw.items() if k != "__url__" and not (
                k.startswith(schema.LATENT_MEMBER_PREFIX) or k == schema.CHECKSUM_TXT)})
        for (i, name), latent in zip(slots, latents):
            samples[i][latent_member(name)] = encode_npy(latent.astype(np.float32))
        for sample in samples:
            sample[schema.CHECKSUM_TXT] = member_checksum(sample).encode()
        new_entry = write_shard_atomic(index.path(entry), samples, entry["split"], overwrite=True)
        frame_shape = list(latents[0].shape)
        new_entry[LATENTS_ENTRY] = codec_record(codec, frame_shape, init)
        update_index(shard_dir, new_entry)
        summary["num_encoded_shards"] += 1
        summary["num_images"] += len(latents)
        summary["frame_shape"] = frame_shape
        if progress is not None:
            progress(len(samples))
    return summary


def stored_latents(shard_dir: str | Path) -> dict | None:
    """The ``latents`` record shared by every indexed shard, or None when no shard has latents.

    Shards of one directory with latents from different codecs (or some with and some without) are refused:
    a batch could mix them."""
    entries = load_index(Path(shard_dir)).entries()
    records = [e.get(LATENTS_ENTRY) for e in entries]
    if not any(records):
        return None
    prints = {None if r is None else r["fingerprint"] for r in records}
    if len(prints) > 1:
        names = sorted(e["name"] for e, r in zip(entries, records) if r is None)
        raise ShardError(f"{shard_dir}: the shards carry latents of {len(prints - {None})} codec(s)"
                         + (f" and {names} none" if names else "")
                         + "; encode them all with one codec: scvc render --config ... --latents CONFIG")
    return dict(records[0])


def latent_batch(samples: Sequence[Mapping[str, Any]], include_wrist: bool = False) -> dict[str, np.ndarray]:
    """The stored latents of collated samples as numpy arrays (B, V, C, h, w) under :data:`schema.LATENT_KEYS`,
    view 0 nominal, view 1 perturbed (a rollout row's nominal, the wrist's own); {} unless every sample has them."""
    prefix = schema.LATENT_MEMBER_PREFIX
    if not samples or any(f"{prefix}nominal_current" not in s for s in samples):
        return {}
    out: dict[str, np.ndarray] = {}
    slots = [(schema.IMAGE_CURRENT, "current"), (schema.IMAGE_FUTURE, "future")]
    for key, when in slots:
        rows = []
        for s in samples:
            other = "perturbed" if s["meta"]["kind"] == schema.KIND_DEMO else "nominal"
            rows.append(np.stack([s[f"{prefix}nominal_{when}"], s[f"{prefix}{other}_{when}"]]))
        out[schema.LATENT_KEYS[key]] = np.stack(rows)
    if include_wrist and all(f"{prefix}wrist_current" in s for s in samples):
        for key, when in ((schema.WRIST_CURRENT, "current"), (schema.WRIST_FUTURE, "future")):
            out[schema.LATENT_KEYS[key]] = np.stack([np.stack([s[f"{prefix}wrist_{when}"]] * 2) for s in samples])
    return out
