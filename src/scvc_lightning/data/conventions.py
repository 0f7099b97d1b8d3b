"""Image conventions of a policy: how the images a model sees are made from a simulator's render.

The package's own default is the identity: the render is the model's image (upright, at the training size).
Cosmos Policy's LIBERO checkpoint saw something else, and a model post-trained from it has to see the same
(facts of the public release, NVlabs/cosmos-policy):

- orientation: the environment's images flipped vertically (``np.flipud`` of the GL read-out:
  ``experiments/robot/libero/regenerate_libero_dataset.py``, "Flip images vertically to correct rendering
  orientation"; evaluation ``--flip_images True``, ``libero_utils.get_libero_image``). In the package's terms that
  is ``"upright"`` (:func:`scvc_lightning.sim.env.render`); the LIBERO-Plus adapter renders ``"libero"`` (rows and
  columns flipped), so the two differ by a horizontal flip;
- size: rendered at 256 x 256 (``regenerate_libero_dataset.py`` ``IMAGE_RESOLUTION = 256``, evaluation
  ``env_img_res = 256``) and resized to 224 x 224 with PIL's default filter (``datasets/dataset_utils.py``
  ``resize_images``; ``COSMOS_IMAGE_SIZE = 224`` in ``experiments/robot/cosmos_utils.py``);
- JPEG: the demonstrations store JPEG bytes of quality 95 (``jpeg_encode_image(frame, quality=95)``) and the
  evaluation compresses each observation the same way before resizing (``prepare_images_for_model``:
  flip, ``apply_jpeg_compression_np(images, quality=95)``, resize);
- test-time crop: a model trained with the release's augmentation (random resized crops of 90 % of the area) is
  evaluated on a centre crop of 90 % of the area resized back (``cosmos_utils.apply_image_transforms``;
  ``--trained_with_image_aug True``). The crop is an evaluation setting only: training renders keep the whole
  image, and the package's augmentation (if any) is its own.

:class:`ImageConvention` holds these as four settings, each ``None`` for "as rendered"; :meth:`ImageConvention.
prepare` applies them in the release's order (orientation, JPEG at the render size, resize, crop). The render
(``scvc render``) stores prepared images in the shards; the policy prepares each observation.
"""

from __future__ import annotations

import io
import math
from dataclasses import asdict, dataclass
from typing import Any, Mapping

import numpy as np

from scvc_lightning.errors import SCVCError

ORIENTATIONS = ("upright", "libero")  # the package's two render orientations (scvc_lightning.sim.env.render)
COSMOS_POLICY_SOURCE_SIZE = 256  # the release's render size
COSMOS_POLICY_IMAGE_SIZE = 224  # the release's model image size
COSMOS_POLICY_JPEG_QUALITY = 95  # the release's JPEG quality, demonstrations and evaluation alike
COSMOS_POLICY_CROP_AREA = 0.9  # the release's test-time centre crop (area fraction)


class ImageConventionError(SCVCError, ValueError):
    """An image convention that cannot be applied; the message names the setting, its value and the fix."""


def reorient(image: np.ndarray, source: str, target: str) -> np.ndarray:
    """``image`` (H, W, 3) rendered in ``source`` orientation, as ``target`` would have rendered it.

    ``upright`` is the GL read-out with its rows flipped, ``libero`` with rows and columns flipped, so converting
    between them flips the columns."""
    for name, value in (("source", source), ("target", target)):
        if value not in ORIENTATIONS:
            raise ImageConventionError(f"orientation {name} {value!r} is not one of {ORIENTATIONS}")
    return image if source == target else np.ascontiguousarray(image[:, ::-1])


def jpeg_round_trip(image: np.ndarray, quality: int) -> np.ndarray:
    """``image`` uint8 (H, W, 3) compressed to JPEG at ``quality`` with PIL and decoded again."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=int(quality))
    buffer.seek(0)
    return np.asarray(Image.open(buffer).convert("RGB"))


def resize(image: np.ndarray, size: int) -> np.ndarray:
    """``image`` uint8 (H, W, 3) resized to (size, size) with PIL's default filter (bicubic), as the release's
    ``resize_images`` does; returned as it is when it already has that size."""
    from PIL import Image

    if image.shape[:2] == (size, size):
        return image
    return np.asarray(Image.fromarray(image).resize((size, size)))


def center_crop(image: np.ndarray, area: float) -> np.ndarray:
    """The centre square of ``area`` times the image's area (side ``int(H sqrt(area))``, offset rounded as
    torchvision's ``center_crop`` rounds it), resized back to (H, W) with antialiased bilinear filtering."""
    from PIL import Image

    height, width = image.shape[:2]
    side = int(height * math.sqrt(area))
    top, left = int(round((height - side) / 2.0)), int(round((width - side) / 2.0))
    crop = Image.fromarray(np.ascontiguousarray(image[top:top + side, left:left + side]))
    return np.asarray(crop.resize((width, height), Image.Resampling.BILINEAR))


@dataclass(frozen=True)
class ImageConvention:
    """How a model's images are made from renders. Every field None: the render is the image.

    Args:
        orientation: the orientation the model was trained in (``upright``: Cosmos Policy's vertical flip of the
            GL read-out; ``libero``: the LIBERO-Plus adapter's); None: whatever the env renders.
        source_size: the render size in px (Cosmos Policy: 256); the prepared image is resized from it to the
            model's size. None: render at the model's size.
        jpeg_quality: compress each render to JPEG at this quality and decode it before resizing (Cosmos
            Policy: 95); None: no compression.
        center_crop: an evaluation-time centre crop of this area fraction, resized back (Cosmos Policy, trained
            with random resized crops of 90 %: 0.9); None: no crop. Training renders never take it.
    """

    orientation: str | None = None
    source_size: int | None = None
    jpeg_quality: int | None = None
    center_crop: float | None = None

    def __post_init__(self) -> None:
        checks = {
            "orientation": self.orientation is None or self.orientation in ORIENTATIONS,
            "source_size": self.source_size is None or (isinstance(self.source_size, int) and self.source_size >= 8),
            "jpeg_quality": self.jpeg_quality is None or (isinstance(self.jpeg_quality, int)
                                                          and 1 <= self.jpeg_quality <= 100),
            "center_crop": self.center_crop is None or 0.0 < float(self.center_crop) < 1.0,
        }
        fixes = {"orientation": f"use one of {ORIENTATIONS} or null", "source_size": "use a size >= 8 px or null",
                 "jpeg_quality": "use 1..100 (Cosmos Policy: 95) or null", "center_crop":
                 "use an area fraction in (0, 1) (Cosmos Policy: 0.9) or null"}
        for name, ok in checks.items():
            if not ok:
                raise ImageConventionError(f"image convention: {name}={getattr(self, name)!r} is invalid; "
                                           f"{fixes[name]}")

    @classmethod
    def cosmos_policy(cls, center_crop: bool = False) -> "ImageConvention":
        """The released Cosmos Policy's convention (module docstring); ``center_crop`` adds its test-time crop."""
        return cls("upright", COSMOS_POLICY_SOURCE_SIZE, COSMOS_POLICY_JPEG_QUALITY,
                   COSMOS_POLICY_CROP_AREA if center_crop else None)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> "ImageConvention":
        return cls(**dict(data or {}))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def is_identity(self) -> bool:
        return all(v is None for v in asdict(self).values())

    def render_size(self, image_size: int) -> int:
        """The size to render at for a model that takes ``image_size`` px images."""
        return int(self.source_size) if self.source_size is not None else int(image_size)

    def prepare(self, image: np.ndarray, image_size: int, rendered_in: str | None = None, *,
                crop: bool = True) -> np.ndarray:
        """The model's uint8 (image_size, image_size, 3) image from a render (H, W, 3) in ``rendered_in``
        orientation (None: unknown, taken to be the convention's): reorient, JPEG, resize, then (``crop``) the
        centre crop, in the release's order."""
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ImageConventionError(f"images are uint8 (H, W, 3), got {image.dtype} {image.shape}")
        if self.orientation is not None and rendered_in is not None:
            image = reorient(image, rendered_in, self.orientation)
        if self.jpeg_quality is not None:
            image = jpeg_round_trip(image, self.jpeg_quality)
        image = resize(image, int(image_size))
        if crop and self.center_crop is not None:
            image = center_crop(image, float(self.center_crop))
        return np.ascontiguousarray(image)
