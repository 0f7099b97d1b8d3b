"""CosmosPredict2Denoiser against diffusers' own Cosmos2VideoToWorldPipeline, and its contracts.

The reference test builds the pipeline from tiny random components (the transformer the denoiser wraps, a tiny Wan
VAE, diffusers' FlowMatchEulerDiscreteScheduler) and runs its denoising loop; the package's Euler sampler over the
denoiser must give the same latents. The pipeline's guardrail (``cosmos_guardrail``, not installed) is replaced by a
stand-in that accepts everything: prompts are embeddings here and the output stays latent.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from scvc_lightning.denoisers import Conditioning, CosmosPredict2Denoiser
from scvc_lightning.preconditioning import EDMPreconditioning, RectifiedFlowPreconditioning
from scvc_lightning.sampling import sample

RUNS_WITHOUT_THE_EXTRA = {"test_without_the_extra_one_message_names_the_install_command"}


@pytest.fixture(autouse=True)
def _cosmos_extra(request):
    """Every test here but the missing-extra message builds diffusers' models: the cosmos extra, or a skip naming it
    (a failure under CI)."""
    if request.node.originalname not in RUNS_WITHOUT_THE_EXTRA:
        request.getfixturevalue("cosmos_extra")


class AcceptEverything:
    """Stands in for cosmos_guardrail's safety checker in the pipeline (no text prompt, latent output)."""

    def to(self, *args, **kwargs):
        return self

    def check_text_safety(self, prompt):
        return True

    def check_video_safety(self, video):
        return video


def cond_for(mask, emb=None):
    mask = torch.as_tensor(mask, dtype=torch.bool)
    return Conditioning(frame_roles=torch.zeros(mask.shape[-1], dtype=torch.long), conditioning_mask=mask,
                        text_embeddings=emb)


def test_euler_sampler_reproduces_the_cosmos2_video2world_pipeline():
    from diffusers import AutoencoderKLWan, Cosmos2VideoToWorldPipeline, FlowMatchEulerDiscreteScheduler
    from PIL import Image

    den = CosmosPredict2Denoiser(seed=0).eval()
    torch.manual_seed(0)
    vae = AutoencoderKLWan(base_dim=8, z_dim=16, dim_mult=[1, 1, 1, 1], num_res_blocks=1,
                           temperal_downsample=[False, True, True]).eval()
    pipe = Cosmos2VideoToWorldPipeline(text_encoder=None, tokenizer=None, transformer=den.transformer, vae=vae,
                                       scheduler=FlowMatchEulerDiscreteScheduler(use_karras_sigmas=True),
                                       safety_checker=AcceptEverything())
    pipe.set_progress_bar_config(disable=True)
    size, num_frames, num_steps = 32, 9, 6  # 9 video frames -> 3 latent frames of 16 x 4 x 4
    g = torch.Generator().manual_seed(0)
    image = Image.fromarray(np.random.default_rng(0).integers(0, 256, (size, size, 3), dtype=np.uint8))
    emb = torch.randn(1, 5, 16, generator=g)
    noise = torch.randn(1, 16, 3, 4, 4, generator=g)
    video = pipe.video_processor.preprocess(image, size, size).unsqueeze(2)
    _, conditioning, *_ = pipe.prepare_latents(video, 1, 16, size, size, num_frames, False, torch.float32,
                                               torch.device("cpu"), torch.Generator().manual_seed(1), noise.clone())
    expected = pipe(image=image, prompt_embeds=emb, height=size, width=size, num_frames=num_frames,
                    num_inference_steps=num_steps, guidance_scale=1.0, latents=noise.clone(), output_type="latent",
                    generator=torch.Generator().manual_seed(1)).frames  # (1, C, T, h, w)
    steps = {}

    def run(denoiser, sigma_conditioning=1e-4):
        sample(denoiser, conditioning.permute(0, 2, 1, 3, 4), cond_for([True, False, False], emb), num_steps,
               sigma_min=0.002, sigma_max=80.0, rho=7.0, heun=False, noise=noise.permute(0, 2, 1, 3, 4),
               sigma_conditioning=sigma_conditioning, callback=lambda d: steps.__setitem__(d["i"], d["x"]))
        # the pipeline's last step goes from sigma_min to sigma_min (final_sigmas_type "sigma_min"): a no-op
        return steps[num_steps - 2].permute(0, 2, 1, 3, 4)

    ours = run(den)
    assert expected[:, :, 1:].abs().max() > 1.0  # the generated frames are not trivially small
    torch.testing.assert_close(ours[:, :, 1:], expected[:, :, 1:], rtol=1e-5, atol=1e-5)
    # the comparison sees the clean frame's own timestep: another conditioning level gives other latents
    assert (run(den, sigma_conditioning=0.5)[:, :, 1:] - expected[:, :, 1:]).abs().max() > 1e-4


def test_the_transformer_gets_predict2s_layout_timesteps_and_masks():
    den = CosmosPredict2Denoiser(seed=1)
    seen = {}
    den.transformer.register_forward_hook(lambda m, args, kwargs, out: seen.update(kwargs), with_kwargs=True)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 4, 16, 6, 4, generator=g)
    sigma = torch.tensor([[1e-4, 3.0, 3.0, 3.0], [1e-4, 1e-4, 0.5, 0.5]])
    mask = torch.tensor([[True, False, False, False], [True, True, False, False]])  # per row (a rollout row)
    emb = torch.randn(2, 3, 16, generator=g)
    out = den(x, sigma, cond_for(mask, emb))
    t = sigma / (sigma + 1)
    torch.testing.assert_close(seen["timestep"], t.reshape(2, 1, 4, 1, 1))
    assert torch.equal(seen["condition_mask"], mask.float()[:, None, :, None, None].expand(2, 1, 4, 6, 4))
    assert torch.equal(seen["padding_mask"], torch.zeros(1, 1, 6, 4))
    hidden = seen["hidden_states"]  # (B, C, T, H, W): clean frames unscaled, the others times 1 - t
    assert hidden.shape == (2, 16, 4, 6, 4)
    expected_in = torch.where(mask[..., None, None, None], x, (1 - t)[..., None, None, None] * x)
    torch.testing.assert_close(hidden, expected_in.permute(0, 2, 1, 3, 4))
    assert torch.equal(seen["encoder_hidden_states"], emb) and seen["fps"] == 16.0
    raw = den.transformer(**{**seen, "return_dict": False})[0].permute(0, 2, 1, 3, 4)
    torch.testing.assert_close(out, (1 - t)[..., None, None, None] * x - t[..., None, None, None] * raw)
    # one batched forward of two rows equals the rows one at a time
    for row in range(2):
        alone = den(x[row:row + 1], sigma[row:row + 1], cond_for(mask[row:row + 1], emb[row:row + 1]))
        torch.testing.assert_close(alone, out[row:row + 1], rtol=1e-5, atol=1e-5)


def test_text_embeddings_are_required_unless_configured_otherwise():
    x, sigma = torch.randn(2, 3, 16, 4, 4), torch.ones(2, 3)
    strict = CosmosPredict2Denoiser(seed=0)
    with pytest.raises(ValueError, match=r"needs precomputed text embeddings \(batch key 'text_embeddings', "
                                         r"\(B, L, 16\).*missing_text: zeros"):
        strict(x, sigma, cond_for([True, False, False]))
    with pytest.raises(ValueError, match=r"text_embeddings must be \(B, L, E\) = \(2, L, 16\)"):
        strict(x, sigma, cond_for([True, False, False], torch.zeros(2, 4, 8)))
    lenient = CosmosPredict2Denoiser(seed=0, missing_text="zeros", num_text_tokens=3)
    zeros = torch.zeros(2, 3, 16)
    torch.testing.assert_close(lenient(x, sigma, cond_for([True, False, False])),
                               strict(x, sigma, cond_for([True, False, False], zeros)))


def test_what_the_configuration_cannot_take_is_refused_naming_the_setting():
    den = CosmosPredict2Denoiser(seed=0, transformer={"max_size": (4, 16, 16)})
    with pytest.raises(ValueError, match=r"C = 16 channels .*frame_channels"):
        den.check_latents(3, (12, 4, 4), layout="[0 blank, 1 scene]")
    with pytest.raises(ValueError, match=r"the frame layout \[0 blank\] has 7 latent frames .*max_size\[0\] = 4"):
        den.check_latents(7, (16, 4, 4), layout="[0 blank]")
    with pytest.raises(ValueError, match=r"not divisible by the transformer's patch_size \(1, 2, 2\).*multiple of 16"):
        den.check_latents(3, (16, 5, 4))
    with pytest.raises(ValueError, match=r"larger than the transformer's max_size"):
        den.check_latents(3, (16, 32, 4))
    with pytest.raises(ValueError, match="frame_channels=12 but the transformer outputs 16"):
        CosmosPredict2Denoiser(frame_channels=12, transformer={"out_channels": 16, "in_channels": 17})
    with pytest.raises(ValueError, match=r"in_channels=16 but a Video2World network takes .* \(17\)"):
        CosmosPredict2Denoiser(transformer={"in_channels": 16})
    with pytest.raises(ValueError, match="temporal patch of 1"):
        CosmosPredict2Denoiser(transformer={"patch_size": (2, 2, 2)})


def test_module_refuses_a_layout_the_transformer_cannot_take():
    from scvc_testing import make_batch, make_stats

    from scvc_lightning.latents import SpaceToDepthCodec
    from scvc_lightning.module import SCVCModule

    module = SCVCModule(denoiser=CosmosPredict2Denoiser(frame_channels=12, missing_text="zeros",
                                                        transformer={"max_size": (4, 16, 16)}),
                        codec=SpaceToDepthCodec(2))
    module.set_normalization(make_stats())
    with pytest.raises(ValueError, match=r"the frame layout \[0 blank, 1 proprio, 2 scene, .*6 value\] \(images of "
                                         r"16x16 through SpaceToDepthCodec\) has 7 latent frames"):
        module.pair_forward(make_batch(image_size=16))


def test_pretrained_loads_through_save_pretrained_and_from_pretrained(tmp_path):
    den = CosmosPredict2Denoiser(seed=3, preconditioning=EDMPreconditioning(0.5))
    den.transformer.save_pretrained(tmp_path / "transformer")
    loaded = CosmosPredict2Denoiser(pretrained=str(tmp_path), local_files_only=True,
                                    preconditioning=EDMPreconditioning(0.5))
    assert loaded.config["num_layers"] == den.config["num_layers"] and loaded.sigma_data == 0.5
    for (name, a), (_, b) in zip(den.transformer.state_dict().items(), loaded.transformer.state_dict().items()):
        assert torch.equal(a, b), name
    x, sigma, emb = torch.randn(1, 3, 16, 4, 4), torch.ones(1, 3), torch.randn(1, 2, 16)
    torch.testing.assert_close(loaded(x, sigma, cond_for([True, False, False], emb)),
                               den(x, sigma, cond_for([True, False, False], emb)))
    with pytest.raises(FileNotFoundError, match="cannot load CosmosTransformer3DModel from .*nope/transformer"):
        CosmosPredict2Denoiser(pretrained=str(tmp_path / "nope"), local_files_only=True)
    with pytest.raises(ValueError, match="`pretrained` or `transformer`, not both"):
        CosmosPredict2Denoiser(pretrained=str(tmp_path), transformer={"num_layers": 1})


def test_gradient_checkpointing_is_one_flag_and_changes_no_gradient():
    grads = []
    for flag in (False, True):
        den = CosmosPredict2Denoiser(seed=0, missing_text="zeros", gradient_checkpointing=flag).train()
        assert den.transformer.gradient_checkpointing is flag
        x = torch.randn(2, 3, 16, 4, 4, generator=torch.Generator().manual_seed(0))
        den(x, torch.full((2, 3), 0.7), cond_for([True, False, False])).square().mean().backward()
        grads.append(torch.cat([p.grad.flatten() for p in den.parameters()]))
    torch.testing.assert_close(grads[0], grads[1])


def test_without_the_extra_one_message_names_the_install_command(monkeypatch):
    from scvc_lightning.diffusers_backend import CosmosExtraMissing
    from scvc_lightning.wan import WanVAECodec

    monkeypatch.setitem(sys.modules, "diffusers", None)  # import diffusers now raises ImportError
    for build in (CosmosPredict2Denoiser, WanVAECodec):
        with pytest.raises(CosmosExtraMissing, match=r'needs the cosmos extra .*pip install "scvc-lightning\[cosmos\]"'):
            build()


def test_rectified_flow_is_the_default_parameterisation():
    den = CosmosPredict2Denoiser(seed=0)
    assert den.preconditioning == RectifiedFlowPreconditioning() and den.sigma_data == 1.0
