"""RandomShift and AugmentationSequence (scvc_lightning.augment) against an independent reference: the crop of a
replicate-padded image, taken by slicing."""

from __future__ import annotations

import pytest
import torch

from scvc_lightning.augment import AugmentationSequence, PhotometricAugmentation, RandomShift


def padded_crop(image: torch.Tensor, pad: int, dy: int, dx: int) -> torch.Tensor:
    """(C, H, W): pad by replicating the border, crop back at offset (pad + dy, pad + dx)."""
    c, h, w = image.shape
    padded = torch.nn.functional.pad(image[None].float(), (pad, pad, pad, pad), mode="replicate")[0]
    return padded[:, pad + dy:pad + dy + h, pad + dx:pad + dx + w].to(image.dtype)


def images(b: int, v: int, h: int = 12, w: int = 10, seed: int = 0) -> torch.Tensor:
    return torch.randint(0, 256, (b, v, 3, h, w), generator=torch.Generator().manual_seed(seed), dtype=torch.uint8)


def test_each_view_is_the_padded_crop_at_its_drawn_offset_and_its_future_shifts_alike():
    shift = RandomShift(pad=3)
    current, future = images(4, 2), images(4, 2, seed=1)
    out_current, out_future = shift(current, future, seed=11)
    offsets = shift.offsets(8, 11)
    assert out_current.dtype == torch.uint8 and out_current.shape == current.shape
    for n, (dy, dx) in enumerate(offsets.tolist()):
        b, v = divmod(n, 2)
        assert torch.equal(out_current[b, v], padded_crop(current[b, v], 3, dy, dx)), (b, v, dy, dx)
        assert torch.equal(out_future[b, v], padded_crop(future[b, v], 3, dy, dx)), (b, v, dy, dx)


def test_offsets_cover_the_square_uniformly_and_p_leaves_the_rest_unshifted():
    shift = RandomShift(pad=2)
    offsets = shift.offsets(25_000, seed=3)
    counts = torch.zeros(5, 5)
    for dy, dx in offsets.tolist():
        counts[dy + 2, dx + 2] += 1
    expected = 25_000 / 25
    assert counts.min() > 0 and ((counts - expected) ** 2 / expected).sum() < 60  # chi-square, 24 dof: p ~ 1e-4
    half = RandomShift(pad=2, p=0.5).offsets(20_000, seed=3)
    unshifted = (half == 0).all(dim=1).float().mean().item()
    assert abs(unshifted - (0.5 + 0.5 / 25)) < 0.015  # kept at 0 half the time, plus the drawn (0, 0)


def test_the_same_seed_redraws_the_same_and_pad_zero_is_the_identity():
    shift, x = RandomShift(pad=4), images(3, 2, h=16, w=16)
    first = shift(x, x, seed=5)[0]
    assert torch.equal(shift(x, x, seed=5)[0], first)
    assert not torch.equal(shift(x, x, seed=6)[0], first)
    same = RandomShift(pad=0)(x, x, seed=5)[0]
    assert torch.equal(same, x)


def test_bad_settings_and_shapes_are_refused_by_name():
    with pytest.raises(ValueError, match="pad must be a whole number"):
        RandomShift(pad=-1)
    with pytest.raises(ValueError, match="p must lie in"):
        RandomShift(p=1.5)
    with pytest.raises(ValueError, match="RandomShift: current and future must be"):
        RandomShift()(images(2, 2), images(2, 1), seed=0)
    with pytest.raises(ValueError, match="at least one augmentation"):
        AugmentationSequence([])


def test_a_sequence_applies_each_step_with_its_own_derived_seed():
    from scvc_lightning.seeding import derive_seed

    shift, jitter = RandomShift(pad=2), PhotometricAugmentation()
    sequence = AugmentationSequence([shift, jitter])
    x, y = images(2, 2, h=8, w=8), images(2, 2, h=8, w=8, seed=4)
    got = sequence(x, y, seed=9)
    a = shift(x, y, seed=derive_seed(9, "augmentation-step", 0))
    expected = jitter(*a, seed=derive_seed(9, "augmentation-step", 1))
    assert torch.equal(got[0], expected[0]) and torch.equal(got[1], expected[1])
    # appending a step leaves the earlier step's draw as it was
    assert torch.equal(AugmentationSequence([shift])(x, y, seed=9)[0], a[0])
    assert sequence.settings["steps"][0] == {"class": "RandomShift", "pad": 2, "p": 1.0}

