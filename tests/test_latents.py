import pytest
import torch

from scvc_lightning.data import schema as S
from scvc_lightning.latents import SpaceToDepthCodec, VectorNormalizer, extract, inject


def test_space_to_depth_codec_is_exactly_invertible():
    codec = SpaceToDepthCodec(8)
    images = torch.randint(0, 256, (3, 3, 64, 48), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    latents = codec.encode(images)
    assert latents.shape == (3, 192, 8, 6)
    assert latents.min() >= -1 and latents.max() <= 1
    assert torch.equal(codec.decode(latents), images)
    # pixel (y, x) of channel c lands at channel c*64 + (y%8)*8 + x%8 of block (y//8, x//8)
    assert latents[1, 2 * 64 + 3 * 8 + 5, 4, 2].item() == pytest.approx(images[1, 2, 4 * 8 + 3, 2 * 8 + 5].item() / 127.5 - 1)


def test_codec_rejects_indivisible_images():
    with pytest.raises(ValueError, match="not divisible by the codec factor 8"):
        SpaceToDepthCodec(8).encode(torch.zeros(1, 3, 60, 64, dtype=torch.uint8))


@pytest.mark.parametrize("length", [1, 7, 8, 112, 191])
def test_inject_then_extract_recovers_the_vector(length):
    v = torch.randn(4, length, dtype=torch.float64)
    frame = inject(v, (3, 8, 8))
    assert frame.shape == (4, 3, 8, 8)
    flat = frame.reshape(4, -1)
    assert torch.equal(flat[:, :length], v)  # first copy in order
    assert torch.equal(flat[:, length:2 * length], v) if 2 * length <= 192 else True
    assert torch.allclose(extract(frame, length), v, atol=1e-12)


def test_extract_averages_every_copy():
    v = torch.zeros(1, 5)
    frame = inject(v, (1, 2, 6))  # 12 elements: element 0 appears 3 times, element 4 twice
    frame.reshape(-1)[0] = 3.0  # one of the three copies of element 0
    frame.reshape(-1)[4] = 2.0  # one of the two copies of element 4
    out = extract(frame, 5)
    assert out[0, 0].item() == pytest.approx(1.0) and out[0, 4].item() == pytest.approx(1.0)


def test_normalizer_maps_min_max_to_unit_interval_and_back():
    stats = {S.PROPRIO: {"min": [0, -1], "max": [2, 1]}, S.PROPRIO_FUTURE: {"min": [0, 0], "max": [1, 1]},
             S.ACTIONS: {"min": [-1, 5], "max": [1, 5]}, S.VALUE: {"min": [-1], "max": [1]}}
    norm = VectorNormalizer(stats)
    x = torch.tensor([[0.0, -1.0], [2.0, 1.0], [1.0, 0.0]])
    assert torch.allclose(norm.normalize(S.PROPRIO, x), torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]]))
    assert torch.allclose(norm.denormalize(S.PROPRIO, norm.normalize(S.PROPRIO, x)), x)
    a = torch.tensor([[[0.5, 5.0]]])
    assert torch.allclose(norm.normalize(S.ACTIONS, a), torch.tensor([[[0.5, 0.0]]]))  # constant dim -> 0
    assert VectorNormalizer(norm.to_dict()).to_dict() == norm.to_dict()


def test_normalizer_names_missing_keys_and_bad_shapes():
    with pytest.raises(ValueError, match="lack 'proprio'"):
        VectorNormalizer({})
    stats = {k: {"min": [0.0], "max": [1.0]} for k in S.VECTOR_KEYS}
    with pytest.raises(ValueError, match="'actions' has 7 features but its statistics have 1"):
        VectorNormalizer(stats).normalize(S.ACTIONS, torch.zeros(2, 16, 7))
