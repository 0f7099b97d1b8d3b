"""The same-state pair sample: on-disk WebDataset members and in-memory batch keys.

One sample is one simulator state s_t rendered under two cameras (paper Sec. III): the nominal view (index 0)
and the perturbed view (index 1). Both share the action chunk, the future proprio and the value, so those are
stored once. Rollout-mode samples (``kind == "rollout"``) carry the nominal view only and pass single-view.

On disk (members of one WebDataset sample, ``<key>.<member>``)::

    nominal_current.png    uint8 RGB (H, W, 3), upright   scene image at t under the nominal camera
    nominal_future.png     uint8 RGB (H, W, 3)            scene image at t + K under the nominal camera
    perturbed_current.png  uint8 RGB (H, W, 3)            same state, perturbed camera (absent for rollout rows)
    perturbed_future.png   uint8 RGB (H, W, 3)            (absent for rollout rows)
    wrist_current.png      uint8 RGB (H, W, 3), optional  eye-in-hand image at t (fixed by a third-person move)
    wrist_future.png       uint8 RGB (H, W, 3), optional  eye-in-hand image at t + K
    proprio.npy            float32 (P,)                   end-effector position (3), axis-angle (3), gripper (2)
    proprio_future.npy     float32 (P,)                   the same at t + K
    actions.npy            float32 (K, A)                 OSC_POSE delta actions in the robot base frame
    value.npy              float32 (1,)                   Monte-Carlo return, rescaled to [-1, 1]
    meta.json              see META_FIELDS
    checksum.txt           hex sha256 over every other member (sorted by name, name and bytes)
    latent_<image>.npy     float32 (C, h, w), optional: the latent frame of each image member above (e.g.
                           latent_nominal_current.npy), all or none, written by ``scvc render --latents`` with
                           the frame codec that ``index.json`` records per shard (``latents``: codec, weights
                           fingerprint, frame shape); see :mod:`scvc_lightning.data.latent_shards`

Arrays are ``.npy`` (read with ``allow_pickle=False``), images ``.png``, metadata ``.json``: nothing is ever
unpickled.
"""

from __future__ import annotations

from scvc_lightning.batch_keys import (  # noqa: F401  batch keys, re-exported: schema.X is what readers use
    IMAGE_CURRENT, IMAGE_FUTURE, WRIST_CURRENT, WRIST_FUTURE, PROPRIO, PROPRIO_FUTURE, ACTIONS, VALUE, IS_PAIR,
    CAMERA, KEY, TASK, LANGUAGE, EPISODE, TIMESTEP, LATENT_KEYS, VECTOR_KEYS, TEXT_EMBEDDINGS, TEXT_MASK)

# Member names on disk.
NOMINAL_CURRENT = "nominal_current.png"
NOMINAL_FUTURE = "nominal_future.png"
PERTURBED_CURRENT = "perturbed_current.png"
PERTURBED_FUTURE = "perturbed_future.png"
WRIST_CURRENT_PNG = "wrist_current.png"
WRIST_FUTURE_PNG = "wrist_future.png"
PROPRIO_NPY = "proprio.npy"
PROPRIO_FUTURE_NPY = "proprio_future.npy"
ACTIONS_NPY = "actions.npy"
VALUE_NPY = "value.npy"
META_JSON = "meta.json"
CHECKSUM_TXT = "checksum.txt"

REQUIRED_MEMBERS = (NOMINAL_CURRENT, NOMINAL_FUTURE, PROPRIO_NPY, PROPRIO_FUTURE_NPY, ACTIONS_NPY, VALUE_NPY,
                    META_JSON, CHECKSUM_TXT)
PAIR_MEMBERS = (PERTURBED_CURRENT, PERTURBED_FUTURE)  # required when meta["kind"] == "demo"
WRIST_MEMBERS = (WRIST_CURRENT_PNG, WRIST_FUTURE_PNG)  # optional, all or none
ALLOWED_EXTENSIONS = (".png", ".npy", ".json", ".txt")

# meta.json fields. camera_* are [azimuth, elevation, scale, endpoint_yaw, endpoint_pitch] in degrees / percent,
# the LIBERO-Plus parameterisation (docs: camera-geometry); camera_perturbed is null for rollout rows.
META_FIELDS = ("task", "language", "episode", "timestep", "kind", "split", "camera_nominal", "camera_perturbed")
KIND_DEMO = "demo"
KIND_ROLLOUT = "rollout"
SPLIT_TRAIN = "train"
SPLIT_HELDOUT = "heldout"
CAMERA_FIELDS = ("azimuth", "elevation", "scale", "endpoint_yaw", "endpoint_pitch")
NOMINAL_CAMERA = (0.0, 0.0, 100.0, 0.0, 0.0)

# Batch keys after collation: defined in scvc_lightning.batch_keys (below the maths that maps frames to them) and
# re-exported above, so that schema.IMAGE_CURRENT and the rest read as before.

# Stored latents (optional): member latent_<image>.npy per image member, and per image batch key its latents
# float32 (B, V, C, h, w) under LATENT_KEYS[key] (batch_keys), collated like the images (rollout rows: nominal in
# both slots).
IMAGE_MEMBER_NAMES = ("nominal_current", "nominal_future", "perturbed_current", "perturbed_future", "wrist_current",
                      "wrist_future")
LATENT_MEMBER_PREFIX = "latent_"
MODEL_INPUT_KEYS = (IMAGE_CURRENT, IMAGE_FUTURE, WRIST_CURRENT, WRIST_FUTURE, PROPRIO, PROPRIO_FUTURE, ACTIONS,
                    VALUE, IS_PAIR, LANGUAGE)
