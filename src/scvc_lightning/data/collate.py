"""Collation: decoded same-state pair samples into the two-branch batch dict of :mod:`~scvc_lightning.data.schema`.

A batch leaves a DataLoader worker as numpy arrays (:func:`collate_for_transport`) and becomes tensors over the same
memory in the main process (:func:`as_tensors`, in :class:`~scvc_lightning.data.loader.PairLoader`).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch
from torch.utils.data import get_worker_info

from scvc_lightning.data import schema
from scvc_lightning.data.latent_shards import latent_batch
from scvc_lightning.data.samples import SampleError


def _views(name: str, samples: Sequence[dict[str, Any]], views: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """uint8 (B, V, 3, H, W) from each sample's (view 0, view 1) images (H, W, 3), written in place once."""
    shapes = {(len(pair), *(image.shape[2], image.shape[0], image.shape[1])) for pair in views for image in pair}
    if len(shapes) > 1:
        raise SampleError(f"samples {[s['key'] for s in samples]} disagree on the shape of {name}: "
                          f"{sorted(shapes)}; shards rendered with different settings cannot share a batch")
    out = np.empty((len(views), *shapes.pop()), dtype=np.uint8)
    for row, pair in enumerate(views):
        for view, image in enumerate(pair):
            out[row, view] = image.transpose(2, 0, 1)  # (H, W, 3) -> (3, H, W)
    return out


def collate_pairs(samples: Sequence[dict[str, Any]], include_wrist: bool = False) -> dict[str, Any]:
    """Stack decoded samples into the batch dict of :mod:`~scvc_lightning.data.schema`.

    View 0 is the nominal camera, view 1 the perturbed one; a rollout row gets a copy of its nominal view (and
    camera) in slot 1 and ``is_pair`` False. The wrist camera is fixed by a third-person move, so its one image
    fills both view slots.
    """
    return as_tensors(collate_arrays(samples, include_wrist))


def as_tensors(batch: dict[str, Any]) -> dict[str, Any]:
    """The batch with every numpy array as a tensor over the same memory (``torch.from_numpy``, no copy)."""
    return {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in batch.items()}


def collate_arrays(samples: Sequence[dict[str, Any]], include_wrist: bool = False) -> dict[str, Any]:
    """:func:`collate_pairs` with numpy arrays where the batch has tensors: the form a batch leaves a DataLoader
    worker in (see :class:`~scvc_lightning.data.loader.PairLoader`)."""
    if not samples:
        raise ValueError("collate_pairs needs at least one sample")
    current, future, wrist_current, wrist_future, cameras = [], [], [], [], []
    for s in samples:
        pair = s["meta"]["kind"] == schema.KIND_DEMO
        nominal_cam = s["meta"]["camera_nominal"]
        perturbed_cam = s["meta"]["camera_perturbed"] if pair else nominal_cam
        if len(nominal_cam) != len(schema.CAMERA_FIELDS) or len(perturbed_cam) != len(schema.CAMERA_FIELDS):
            raise SampleError(f"sample {s['key']}: cameras must list {schema.CAMERA_FIELDS}, got {nominal_cam} and "
                              f"{perturbed_cam}")
        cameras.append([nominal_cam, perturbed_cam])
        other = "perturbed" if pair else "nominal"
        current.append((s["nominal_current"], s[f"{other}_current"]))
        future.append((s["nominal_future"], s[f"{other}_future"]))
        if include_wrist:
            if "wrist_current" not in s:
                raise SampleError(f"sample {s['key']}: include_wrist=True but the sample has no wrist images; "
                                  "render the shards with the wrist camera or set include_wrist=False")
            wrist_current.append((s["wrist_current"],) * 2)
            wrist_future.append((s["wrist_future"],) * 2)

    def stack(name: str, arrays: list[np.ndarray]) -> np.ndarray:
        shapes = {a.shape for a in arrays}
        if len(shapes) > 1:
            raise SampleError(f"samples {[s['key'] for s in samples]} disagree on the shape of {name}: "
                              f"{sorted(shapes)}; shards rendered with different settings cannot share a batch")
        return np.stack(arrays)

    batch: dict[str, Any] = {
        schema.IMAGE_CURRENT: _views("image_current", samples, current),  # uint8 (B, V, 3, H, W)
        schema.IMAGE_FUTURE: _views("image_future", samples, future),
        schema.PROPRIO: stack("proprio", [s["proprio"] for s in samples]),  # (B, P)
        schema.PROPRIO_FUTURE: stack("proprio_future", [s["proprio_future"] for s in samples]),
        schema.ACTIONS: stack("actions", [s["actions"] for s in samples]),  # (B, K, A)
        schema.VALUE: stack("value", [s["value"] for s in samples]),  # (B, 1)
        schema.IS_PAIR: np.array([s["meta"]["kind"] == schema.KIND_DEMO for s in samples], dtype=np.bool_),
        schema.CAMERA: np.array(cameras, dtype=np.float32),  # (B, V, 5)
        schema.KEY: [s["key"] for s in samples],
        schema.TASK: [s["meta"]["task"] for s in samples],
        schema.LANGUAGE: [s["meta"]["language"] for s in samples],
        schema.EPISODE: np.array([int(s["meta"]["episode"]) for s in samples], dtype=np.int64),
        schema.TIMESTEP: np.array([int(s["meta"]["timestep"]) for s in samples], dtype=np.int64),
    }
    if include_wrist:
        batch[schema.WRIST_CURRENT] = _views("wrist_current", samples, wrist_current)
        batch[schema.WRIST_FUTURE] = _views("wrist_future", samples, wrist_future)
    batch.update(latent_batch(samples, include_wrist))  # the stored latents, if the shards have them
    return batch


def collate_for_transport(samples: Sequence[dict[str, Any]], include_wrist: bool) -> dict[str, Any]:
    """A collated batch as it should leave this process: numpy arrays inside a DataLoader worker, tensors in the
    main process. Tensors leave a worker through torch's shared memory, one new segment per tensor, which costs
    about 10 ms per image tensor on the sandboxed 2-core machines (docs/benchmarks.md); numpy arrays are pickled
    through the worker's pipe instead, and :class:`~scvc_lightning.data.loader.PairLoader` turns them into tensors
    without a copy."""
    batch = collate_arrays(samples, include_wrist)
    return batch if get_worker_info() is not None else as_tensors(batch)
