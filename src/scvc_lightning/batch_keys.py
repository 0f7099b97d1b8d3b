"""Batch keys: the names of the tensors in a collated pair batch, with their shapes.

They live below every layer that reads a batch: the maths (``blocks.py`` maps frame sources to them), the data
layer (``data/schema.py`` re-exports them next to the on-disk member names) and the model wiring all import them
from here. V = 2 views: index 0 nominal, index 1 perturbed. For rollout rows the perturbed slot holds a copy of the
nominal view and IS_PAIR is False.
"""

from __future__ import annotations

IMAGE_CURRENT = "image_current"    # uint8 (B, V, 3, H, W)
IMAGE_FUTURE = "image_future"      # uint8 (B, V, 3, H, W)
WRIST_CURRENT = "wrist_current"    # uint8 (B, V, 3, H, W), optional
WRIST_FUTURE = "wrist_future"      # uint8 (B, V, 3, H, W), optional
PROPRIO = "proprio"                # float32 (B, P), raw units
PROPRIO_FUTURE = "proprio_future"  # float32 (B, P)
ACTIONS = "actions"                # float32 (B, K, A)
VALUE = "value"                    # float32 (B, 1)
IS_PAIR = "is_pair"                # bool (B,)
CAMERA = "camera"                  # float32 (B, V, 5): bookkeeping only, never reaches the model
KEY = "key"                        # list[str] sample keys
TASK = "task"                      # list[str]
LANGUAGE = "language"              # list[str]
EPISODE = "episode"                # int64 (B,)
TIMESTEP = "timestep"              # int64 (B,)

# Text embeddings (optional, attached in the main process by PairDataModule(text_cache=...) and by the policy from
# an ``scvc embed`` cache, looked up by each row's LANGUAGE; never stored in the shards):
TEXT_EMBEDDINGS = "text_embeddings"  # float32 (B, L, D), zero past each instruction's tokens
TEXT_MASK = "text_mask"              # bool (B, L), True on an instruction's tokens

# Stored latents (optional): per image batch key, its latents float32 (B, V, C, h, w) under LATENT_KEYS[key],
# collated like the images (rollout rows: nominal in both slots).
LATENT_KEYS = {IMAGE_CURRENT: "latent_image_current", IMAGE_FUTURE: "latent_image_future",
               WRIST_CURRENT: "latent_wrist_current", WRIST_FUTURE: "latent_wrist_future"}

VECTOR_KEYS = (PROPRIO, PROPRIO_FUTURE, ACTIONS, VALUE)
