"""WanVAECodec: the Cosmos Policy 4-fold repetition, the VAE's latent normalisation, the codec protocol."""

from __future__ import annotations

import pytest
import torch

from scvc_lightning.latents import FrameCodec
from scvc_lightning.wan import WanVAECodec

pytestmark = pytest.mark.usefixtures("cosmos_extra")

IMAGES = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))


@pytest.fixture(scope="module")
def codec() -> WanVAECodec:
    return WanVAECodec(seed=0)


def test_an_image_encodes_as_the_first_image_of_a_cosmos_policy_sequence(codec):
    """The causal VAE on [blank, A x 4, B x 4] (Cosmos Policy's sequence) gives A's latent frame exactly as the
    codec encodes A alone; B's frame in the sequence also carries A, so it differs from B alone."""
    x = IMAGES.float() / 127.5 - 1.0
    video = torch.stack([torch.full_like(x[0], -1.0)] + [x[0]] * 4 + [x[1]] * 4, dim=1)[None]  # (1, 3, 9, H, W)
    z = codec.vae.encode(video).latent_dist.mode()  # (1, 16, 3, 4, 4)
    mean = torch.tensor(codec.vae.config.latents_mean).reshape(1, -1, 1, 1)
    std = torch.tensor(codec.vae.config.latents_std).reshape(1, -1, 1, 1)
    ours = codec.encode(IMAGES)
    assert ours.shape == (2, 16, 4, 4) and ours.dtype == torch.float32
    torch.testing.assert_close(ours[:1], (z[:, :, 1] - mean) / std, rtol=1e-5, atol=1e-5)
    assert (ours[1:] - (z[:, :, 2] - mean) / std).abs().max() > 1e-3


def test_normalisation_uses_the_vaes_latent_statistics_and_decode_inverts_it():
    """Two codecs with the same weights, one with latents_mean m / std s: encodings relate by (z - m) / s, and both
    decode their own latents of an image to the same pixels."""
    m = torch.linspace(-1.0, 1.0, 16)
    s = torch.linspace(0.5, 2.0, 16)
    plain = WanVAECodec(seed=1, config={"latents_mean": [0.0] * 16, "latents_std": [1.0] * 16})
    scaled = WanVAECodec(seed=1, config={"latents_mean": m.tolist(), "latents_std": s.tolist()})
    z = plain.encode(IMAGES)
    torch.testing.assert_close(scaled.encode(IMAGES), (z - m.reshape(1, -1, 1, 1)) / s.reshape(1, -1, 1, 1),
                               rtol=1e-5, atol=1e-5)
    decoded = scaled.decode(scaled.encode(IMAGES))
    assert decoded.shape == IMAGES.shape and decoded.dtype == torch.uint8
    assert (decoded.int() - plain.decode(z).int()).abs().max() <= 1
    assert plain.fingerprint() != scaled.fingerprint() and plain.fingerprint() == WanVAECodec(
        seed=1, config={"latents_mean": [0.0] * 16, "latents_std": [1.0] * 16}).fingerprint()


def test_codec_protocol_rows_are_independent_and_the_vae_frozen(codec):
    assert isinstance(codec, FrameCodec) and codec.latent_shape(64, 48) == (16, 8, 6)
    both = codec.encode(IMAGES)
    torch.testing.assert_close(codec.encode(IMAGES[1:]), both[1:], rtol=1e-5, atol=1e-5)
    assert torch.equal(codec.encode(IMAGES), both)  # the posterior's mode: deterministic
    assert not any(p.requires_grad for p in codec.parameters())
    codec.train()
    assert not codec.vae.training


def test_bad_inputs_name_the_setting(codec, tmp_path):
    with pytest.raises(ValueError, match="image size 60x64 is not divisible by the Wan VAE's spatial factor 8.*"
                                         "render.image_size"):
        codec.latent_shape(60, 64)
    with pytest.raises(TypeError, match="uint8"):
        codec.encode(IMAGES.float())
    with pytest.raises(ValueError, match="compress 4 frames"):
        WanVAECodec(config={"temperal_downsample": [False, False, True]})
    codec.vae.save_pretrained(tmp_path / "vae")
    loaded = WanVAECodec(pretrained=str(tmp_path), local_files_only=True)
    assert loaded.fingerprint() == codec.fingerprint()
