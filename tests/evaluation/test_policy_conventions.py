"""SCVCPolicy's conventions: the instruction's text embeddings from an ``scvc embed`` cache, Cosmos Policy's image
convention on each observation, the proprio layout, and the eval config keys that set them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from scvc_testing import write_text_cache
from test_policy import IMAGE_SIZE, build_tiny_checkpoint, observation

from scvc_lightning.data import schema
from scvc_lightning.data.conventions import ImageConvention, jpeg_round_trip, resize
from scvc_lightning.evaluation.config import EvalConfig, EvalConfigError
from scvc_lightning.evaluation.policy import Observation, SCVCPolicy
from scvc_lightning.evaluation.rollout import policy_options, video_frame
from scvc_lightning.text.cache import EmbeddingCache, MissingInstructionError

LANGUAGE = "lift the red cube"


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> Path:
    return build_tiny_checkpoint(tmp_path_factory.mktemp("conventions_ckpt"))


def write_cache(path: Path, texts: dict[str, int]) -> EmbeddingCache:
    return write_text_cache(path, texts, length=6, width=5, seed=0)


def test_the_instruction_embedding_and_its_mask_come_from_the_cache(tiny_ckpt, tmp_path):
    cache = write_cache(tmp_path / "text.safetensors", {LANGUAGE: 4, "stack the cubes": 2})
    policy = SCVCPolicy.from_checkpoint(tiny_ckpt, text_cache=str(tmp_path / "text.safetensors"))
    batch = policy.build_batch(observation(language=LANGUAGE))
    assert torch.equal(batch[schema.TEXT_EMBEDDINGS][0], cache.embeddings[LANGUAGE])
    assert batch[schema.TEXT_MASK].tolist() == [[True] * 4 + [False] * 2]
    other = policy.build_batch(observation(1, language="stack the cubes"))
    assert torch.equal(other[schema.TEXT_EMBEDDINGS][0], cache.embeddings["stack the cubes"])
    assert other[schema.TEXT_MASK].sum() == 2
    with pytest.raises(MissingInstructionError, match=r"scvc embed --encoder .* --instruction 'open the drawer'"):
        policy.build_batch(observation(language="open the drawer"))


def test_without_a_cache_the_batch_is_unchanged(tiny_ckpt):
    batch = SCVCPolicy.from_checkpoint(tiny_ckpt).build_batch(observation())
    assert schema.TEXT_EMBEDDINGS not in batch and schema.TEXT_MASK not in batch


def test_the_image_convention_renders_larger_and_prepares_as_the_release(tiny_ckpt):
    """Cosmos Policy's order on an observation: orientation, JPEG at the render size, resize (PIL's bicubic);
    the expected image is computed here with PIL directly."""
    from PIL import Image
    import io

    convention = ImageConvention("upright", IMAGE_SIZE + 16, 95)
    policy = SCVCPolicy.from_checkpoint(tiny_ckpt, image_convention=convention)
    assert policy.image_size == (IMAGE_SIZE + 16,) * 2 and policy.model_image_size == (IMAGE_SIZE, IMAGE_SIZE)
    rng = np.random.default_rng(0)
    render = rng.integers(0, 256, (IMAGE_SIZE + 16, IMAGE_SIZE + 16, 3), dtype=np.uint8)
    obs = Observation(scene=render, proprio=observation().proprio, language=LANGUAGE, orientation="libero")
    batch = policy.build_batch(obs)
    upright = render[:, ::-1]  # libero (rows and columns flipped) -> upright (rows flipped): the columns
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(upright)).save(buffer, format="JPEG", quality=95)
    expected = np.asarray(Image.open(io.BytesIO(buffer.getvalue())).convert("RGB").resize((IMAGE_SIZE, IMAGE_SIZE),
                                                                                           Image.BICUBIC))
    assert np.array_equal(batch[schema.IMAGE_CURRENT][0, 0].permute(1, 2, 0).numpy(), expected)
    with pytest.raises(ValueError, match="image convention's source size"):
        policy.build_batch(observation())  # a render at the model's size, not the convention's
    # the video puts the 64 px predicted scene beside the 80 px render
    assert video_frame(render, np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)).shape[:2] == (4 * 80, 4 * 160)


def test_the_centre_crop_takes_the_middle_ninety_percent():
    image = np.zeros((224, 224, 3), np.uint8)
    image[6:218, 6:218] = 200  # exactly the crop int(224 sqrt(0.9)) = 212, offset 6
    image[:6] = 10
    cropped = ImageConvention(center_crop=0.9).prepare(image, 224)
    assert cropped.shape == (224, 224, 3) and (cropped == 200).all()
    assert np.array_equal(ImageConvention().prepare(image, 224), image)  # the identity
    assert np.abs(jpeg_round_trip(image, 95).astype(int) - image).max() > 0  # lossy
    assert resize(image, 224) is image


def test_a_proprio_of_another_layout_is_named(tiny_ckpt):
    policy = SCVCPolicy.from_checkpoint(tiny_ckpt, proprio_layout="cosmos_policy")
    obs = Observation(scene=observation().scene, proprio=np.zeros(9, np.float32), language=LANGUAGE)
    with pytest.raises(ValueError, match="proprio_layout 'cosmos_policy'.*cosmos_policy 9-d"):
        policy.build_batch(obs)
    with pytest.raises(ValueError, match="proprio_layout must be one of"):
        SCVCPolicy.from_checkpoint(tiny_ckpt, proprio_layout="joint")


def test_the_eval_config_keys_reach_the_policy():
    config = EvalConfig(text_cache="text/libero_t5.safetensors", image_orientation="upright", image_source_size=256,
                        jpeg_quality=95, center_crop=0.9, proprio_layout="cosmos_policy")
    options = policy_options(config)
    assert options["image_convention"] == ImageConvention.cosmos_policy(center_crop=True)
    assert options["text_cache"] == "text/libero_t5.safetensors" and options["proprio_layout"] == "cosmos_policy"
    assert policy_options(EvalConfig())["image_convention"].is_identity
    with pytest.raises(EvalConfigError, match="jpeg_quality=0 is invalid"):
        EvalConfig(jpeg_quality=0)
    with pytest.raises(EvalConfigError, match="proprio_layout='joints' is invalid"):
        EvalConfig(proprio_layout="joints")


def test_the_new_keys_leave_an_old_evaluations_fingerprint_as_it_was():
    """A run directory written before the convention keys existed is the same evaluation at their defaults."""
    from scvc_lightning.evaluation.config import CONVENTION_DEFAULTS

    plain = EvalConfig().to_dict()
    assert not set(CONVENTION_DEFAULTS) & set(plain)
    assert EvalConfig.from_dict(plain) == EvalConfig()
    cosmos = EvalConfig(jpeg_quality=95, proprio_layout="cosmos_policy").to_dict()
    assert (cosmos["jpeg_quality"], cosmos["proprio_layout"]) == (95, "cosmos_policy") and "center_crop" not in cosmos


def test_the_policys_proprio_layouts_are_the_simulators():
    from scvc_lightning.evaluation.policy import PROPRIO_LAYOUT_CHOICES
    from scvc_lightning.sim.hdf5_demos import PROPRIO_LAYOUTS

    assert PROPRIO_LAYOUT_CHOICES == PROPRIO_LAYOUTS
