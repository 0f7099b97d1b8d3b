"""The reference denoiser's reading of the Cosmos layout: clean conditioning frames, vector frames, blank frames."""

import torch

from scvc_lightning import edm
from scvc_lightning.blocks import BlockSpec
from scvc_lightning.denoisers import Conditioning, ReferenceDenoiser
from scvc_lightning.denoisers.reference import DEFAULT_VECTOR_SIGMA_DATA
from scvc_lightning.latents import extract, inject

SPEC = BlockSpec.cosmos_scene_only()  # 0 blank, 1 proprio, 2 scene | 3 action, 4 future proprio, 5 future scene, 6 value
KINDS = ("blank", "vector", "image", "vector", "vector", "image", "vector")
LENGTHS = (0, 8, 0, 112, 8, 0, 1)
FRAME = (12, 8, 8)


def make(**kwargs):
    torch.manual_seed(0)
    return ReferenceDenoiser(num_frames=7, frame_channels=12, frame_height=8, frame_width=8, patch_size=2, dim=32,
                             depth=1, num_heads=2, **kwargs).eval()


def cond(batch, kinds=KINDS, lengths=LENGTHS):
    return Conditioning(SPEC.role_ids(), SPEC.mask(["conditioning"]), text=["lift the red cube"] * batch,
                        frame_kinds=kinds, vector_lengths=lengths)


def latents(batch, seed=0):
    g = torch.Generator().manual_seed(seed)
    frames = torch.randn(batch, 7, *FRAME, generator=g)
    for t, length in enumerate(LENGTHS):
        if length:
            frames[:, t] = inject(torch.rand(batch, length, generator=g) * 2 - 1, FRAME)
    frames[:, 0] = 0
    return frames


def block_input(net, x, sigma, c):
    seen = {}

    def hook(module, args, kwargs):
        seen["seq"] = args[0]

    handle = net.network.blocks.register_forward_pre_hook(hook, with_kwargs=True)
    with torch.no_grad():
        out = net(x, sigma, c)
    handle.remove()
    return seen["seq"], out


def test_conditioning_frames_reach_the_network_identically_at_sigma_0_1_and_80():
    net = make()
    clean = latents(2)
    mask = SPEC.mask(["conditioning"])
    noise = torch.randn(clean.shape, generator=torch.Generator().manual_seed(5))
    seqs = []
    for s in (0.1, 80.0):
        x = torch.where(mask.reshape(1, -1, 1, 1, 1), clean, clean + s * noise)
        seq, _ = block_input(net, x, edm.frame_sigma(torch.full((2,), s), mask, 1e-4), cond(2))
        seqs.append(seq)
    text = net.network.max_text_tokens
    proprio_and_scene = slice(text, text + 1 + 16)  # the blank frame has no token; proprio 1, scene 4 x 4 patches
    assert torch.equal(seqs[0][:, proprio_and_scene], seqs[1][:, proprio_and_scene])
    assert not torch.allclose(seqs[0][:, text + 17:], seqs[1][:, text + 17:])  # the generated frames do change


def test_vector_frames_are_read_as_their_mean_and_every_output_copy_agrees():
    net = make()
    clean = latents(3)
    x = clean + 0.7 * torch.randn(clean.shape, generator=torch.Generator().manual_seed(2))
    sigma = edm.frame_sigma(torch.full((3,), 0.7), SPEC.mask(["conditioning"]), 1e-4)
    _, out = block_input(net, x, sigma, cond(3))
    for t, length in enumerate(LENGTHS):
        if length:
            assert torch.allclose(out[:, t], inject(extract(out[:, t], length), FRAME), atol=1e-6)
    # with zero-initialised output weights the vector prediction is c_skip(sigma / sqrt(copies)) times the mean
    mean = extract(x[:, 3], 112)
    counts = torch.bincount(torch.arange(12 * 64) % 112, minlength=112).float()
    expected = edm.c_skip(0.7 / counts.sqrt(), DEFAULT_VECTOR_SIGMA_DATA) * mean
    torch.testing.assert_close(extract(out[:, 3], 112), expected)


def test_without_a_layout_every_frame_is_read_as_image_patches():
    net = make()
    clean = latents(2)
    sigma = edm.frame_sigma(torch.full((2,), 1.0), SPEC.mask(["conditioning"]), 1e-4)
    seq, out = block_input(net, clean, sigma, cond(2, kinds=None, lengths=None))
    assert seq.shape[1] == net.network.max_text_tokens + 7 * 16
    assert out.shape == clean.shape


def test_pooled_text_is_the_mean_over_the_instructions_tokens():
    from scvc_lightning.denoisers.reference import pooled_text

    emb = torch.randn(2, 5, 3, generator=torch.Generator().manual_seed(0))
    mask = torch.tensor([[True, True, False, False, False], [True, True, True, True, False]])
    pooled = pooled_text(emb, mask)
    assert torch.allclose(pooled[0], emb[0, :2].mean(0)) and torch.allclose(pooled[1], emb[1, :4].mean(0))
    zeroed = emb * mask[..., None]  # the cache's zero padding stands in for the mask
    assert torch.allclose(pooled_text(zeroed), pooled)


def test_mean_pooled_text_embeddings_ignore_the_padding_and_follow_the_tokens():
    """text_pooling: mean reads the cached T5 embedding as one token over the instruction's tokens only."""
    x, sigma = latents(2), edm.frame_sigma(torch.full((2,), 1.0), SPEC.mask(["conditioning"]), 1e-4)
    emb = torch.randn(2, 6, 4, generator=torch.Generator().manual_seed(3))
    mask = torch.tensor([[True] * 3 + [False] * 3] * 2)

    def out(net, e):
        c = cond(2)
        c.text_embeddings, c.text_mask = e, mask
        seq, result = block_input(net, x, sigma, c)
        return seq, result

    padded = emb.clone()
    padded[:, 3:] = 5.0  # past the mask
    moved = emb.clone()
    moved[:, 0] += 1.0  # an instruction token
    pooled = make(text_embed_dim=4, text_pooling="mean")
    seq, base = out(pooled, emb)
    assert seq.shape[1] == 1 + 16 + 16 + 4  # one text token, two image frames of 16 patches, four vectors
    # (the output projections start at zero, so the network's input sequence is where the text shows)
    assert torch.equal(out(pooled, padded)[0], seq) and torch.equal(out(pooled, padded)[1], base)
    assert not torch.allclose(out(pooled, moved)[0][:, 0], seq[:, 0])
    tokens = make(text_embed_dim=4)  # the default: every position is a token
    assert out(tokens, emb)[0].shape[1] == 6 + 16 + 16 + 4
    assert not torch.allclose(out(tokens, padded)[0][:, 3:6], out(tokens, emb)[0][:, 3:6])
