"""Cosmos3Denoiser against diffusers' own Cosmos3OmniPipeline and Cosmos3OmniTransformer, and its contracts.

The reference for the joint sequence is the pipeline itself: its segment builders (``_prepare_text_segment``,
``_prepare_vision_segment``, ``_prepare_action_segment``, run on a stand-in that holds only the transformer and the
VAE's temporal compression, the two things they read), its per-step timestep tensors and velocity masking, and its
flow-matching step ``x0 = x_t - t v``. The denoiser's x0 prediction must equal that, on the same inputs. The
caption and the token ids are held to the pipeline's ``_build_action_json_prompt`` and ``tokenize_prompt`` with a
tiny word-level tokenizer built here (nothing downloads).
"""

from __future__ import annotations

import sys
from types import SimpleNamespace

import pytest
import torch
from cosmos3_testing import word_tokenizer

from scvc_lightning.blocks import Block, BlockLayout, BlockSpec, Frame
from scvc_lightning.denoisers import Conditioning, Cosmos3Denoiser
from scvc_lightning.denoisers.cosmos3 import (LIBERO_DOMAIN_ID, VIDEO_SYSTEM_PROMPT, VIEW_POINT_FRAMING,
                                              Cosmos3LayoutError, policy_caption)

RUNS_WITHOUT_THE_EXTRA = {"test_without_the_extra_one_message_names_the_install_command"}
SPEC = BlockSpec.cosmos3_policy()
SIGMA_CONDITIONING = 1e-4


@pytest.fixture(autouse=True)
def _cosmos_extra(request):
    if request.node.originalname not in RUNS_WITHOUT_THE_EXTRA:
        request.getfixturevalue("cosmos_extra")


def small(**kwargs) -> Cosmos3Denoiser:
    """A tiny transformer on 16-channel 4 x 4 latent frames (the pipeline's own layout sizes, scaled down)."""
    return Cosmos3Denoiser(frame_channels=16, seed=kwargs.pop("seed", 0), **kwargs).eval()


def packed_inputs(layout: BlockLayout, sigma: torch.Tensor, clean_actions: torch.Tensor, seed: int = 0):
    """Clean targets x0, noise n, the package's x = x0 + sigma n (frame 0 clean), levels and the clean mask, (B, N)."""
    g = torch.Generator().manual_seed(seed)
    b = sigma.shape[0]
    x0, n = torch.randn(layout.shape(b), generator=g), torch.randn(layout.shape(b), generator=g)
    cond_entries = torch.zeros(b, len(layout.segments), dtype=torch.bool)
    cond_entries[:, 0] = True  # the current scene
    cond_entries[:, -1] = clean_actions  # a rollout row's action chunk
    clean = layout.per_element(cond_entries)
    levels = torch.where(clean, torch.full_like(x0, SIGMA_CONDITIONING), sigma[:, None].expand_as(x0))
    x = torch.where(clean, x0, x0 + levels * n)
    return x0, n, x, levels, clean


def pipeline_x0(den: Cosmos3Denoiser, ids: list[int], x0, n, sigma: float, layout: BlockLayout,
                clean_actions: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """One row through the pipeline's own packing, transformer call and flow-matching read-out:
    (video x0 (T, C, H, W) on the generated frames, action x0 (K, A))."""
    from diffusers import Cosmos3OmniPipeline

    t = sigma / (1 + sigma)
    frames0, blocks0 = layout.unpack(x0[None])
    framesn, blocksn = layout.unpack(n[None])
    latents = (1 - t) * frames0[0] + t * framesn[0]  # the pipeline's x_t, frame 0 clean
    latents[0] = frames0[0][0]
    latents = latents.transpose(0, 1).unsqueeze(0)  # (1, C, T, H, W)
    k, a = blocks0["action"].shape[1:]
    pad = torch.zeros(k, den.action_dim - a)
    action = torch.cat([blocks0["action"][0], pad], 1) if clean_actions else torch.cat(
        [(1 - t) * blocks0["action"][0] + t * blocksn["action"][0], pad], 1)
    stand_in = SimpleNamespace(transformer=den.transformer, vae_scale_factor_temporal=den.temporal_compression)
    text = Cosmos3OmniPipeline._prepare_text_segment(stand_in, ids, device="cpu")
    vision = Cosmos3OmniPipeline._prepare_vision_segment(
        stand_in, input_vision_tokens=latents, has_image_condition=True,
        mrope_offset=text["vision_start_temporal_offset"], vision_fps=den.fps, curr=text["und_len"], device="cpu",
        condition_frame_indexes=[0])
    actions = Cosmos3OmniPipeline._prepare_action_segment(
        stand_in, input_action_tokens=action, condition_frame_indexes=list(range(k)) if clean_actions else [],
        mrope_offset=text["vision_start_temporal_offset"], action_fps=den.fps,
        curr=text["und_len"] + vision["num_vision_tokens"], device="cpu")
    timestep = t * 1000.0  # the UniPC flow scheduler's timesteps: sigma_t * num_train_timesteps
    preds_vision, _, preds_action = den.transformer(
        input_ids=text["input_ids"], text_indexes=text["text_indexes"],
        position_ids=torch.cat([text["text_mrope_ids"], vision["vision_mrope_ids"], actions["action_mrope_ids"]], 1),
        und_len=text["und_len"],
        sequence_length=text["und_len"] + vision["num_vision_tokens"] + actions["action_len"],
        vision_tokens=[latents], vision_token_shapes=vision["vision_token_shapes"],
        vision_sequence_indexes=vision["vision_sequence_indexes"],
        vision_mse_loss_indexes=vision["vision_mse_loss_indexes"],
        vision_timesteps=torch.full((vision["num_noisy_vision_tokens"],), timestep),
        vision_noisy_frame_indexes=vision["vision_noisy_frame_indexes"],
        action_tokens=[action], action_token_shapes=actions["action_token_shapes"],
        action_sequence_indexes=actions["action_sequence_indexes"],
        action_mse_loss_indexes=actions["action_mse_loss_indexes"],
        action_timesteps=torch.full((actions["num_noisy_action_tokens"],), timestep),
        action_noisy_frame_indexes=actions["action_noisy_frame_indexes"],
        action_domain_ids=[torch.tensor([den.domain_id])], return_dict=False)
    mask_v = torch.zeros(latents.shape[2], 1, 1)
    mask_v[0] = 1.0
    mask_a = torch.ones(k, 1) if clean_actions else torch.zeros(k, 1)
    v_vision, _, v_action = Cosmos3OmniPipeline._mask_velocity_predictions(
        preds_vision, None, vision_condition_mask=[mask_v], preds_action=preds_action,
        action_condition_mask=[mask_a], raw_action_dim=a)
    video_x0 = (latents[0] - t * v_vision[0]).transpose(0, 1)  # x0 = x_t - t v, as UniPC's flow_prediction reads it
    action_x0 = action[:, :a] - t * v_action[:, :a]
    return video_x0, action_x0


def test_the_denoiser_is_the_transformer_called_as_the_pipeline_calls_it():
    """frame_stride 4 is Cosmos3's native spacing (the VAE's temporal compression), where the pipeline's vision and
    action positions share one fps; one row with its action chunk generated, one (a rollout row) with it clean."""
    den = small(frame_stride=4)
    layout = BlockLayout.of(SPEC, (16, 4, 4), {"actions": (8, 7)})
    sigma = torch.tensor([0.8, 2.5])
    clean_actions = torch.tensor([False, True])
    x0, n, x, levels, clean = packed_inputs(layout, sigma, clean_actions)
    texts = ["lift the red cube", "open the drawer"]
    cond = Conditioning(frame_roles=layout.role_ids(), conditioning_mask=clean, text=texts)
    with torch.no_grad():
        out = den(x, levels, cond, layout=layout)
        for row in range(2):
            ids = den.token_ids(texts[row], 9, 64, 64)
            video, action = pipeline_x0(den, ids, x0[row], n[row], float(sigma[row]), layout, bool(clean_actions[row]))
            frames, blocks = layout.unpack(out[row:row + 1])
            torch.testing.assert_close(frames[0, 1:], video[1:], rtol=1e-5, atol=1e-5)
            if not clean_actions[row]:
                torch.testing.assert_close(blocks["action"][0], action, rtol=1e-5, atol=1e-5)
    # and the rows of one call are the rows called alone (the joint sequence has no batch axis)
    with torch.no_grad():
        alone = den(x[1:], levels[1:], Conditioning(layout.role_ids(), clean[1:], text=texts[1:]), layout=layout)
    torch.testing.assert_close(alone, out[1:], rtol=1e-6, atol=1e-6)


def test_the_transformer_gets_pipeline_timesteps_padded_actions_and_no_prediction_on_clean_tokens():
    den = small()
    seen = {}
    den.transformer.register_forward_hook(lambda m, args, kwargs, out: seen.update(kwargs), with_kwargs=True)
    layout = BlockLayout.of(SPEC, (16, 4, 4), {"actions": (8, 7)})
    x0, n, x, levels, clean = packed_inputs(layout, torch.tensor([1.5]), torch.tensor([False]))
    den(x, levels, Conditioning(layout.role_ids(), clean, text=["lift"]), layout=layout)
    t = 1.5 / 2.5
    num_patches = 2 * 2  # (4 / 2) x (4 / 2) per frame
    torch.testing.assert_close(seen["vision_timesteps"], torch.full((num_patches,), t * 1000))  # frame 1 only
    torch.testing.assert_close(seen["action_timesteps"], torch.full((8,), t * 1000))
    action = seen["action_tokens"][0]
    assert action.shape == (8, den.action_dim) and torch.equal(action[:, 7:], torch.zeros(8, den.action_dim - 7))
    torch.testing.assert_close(action[:, :7], (1 - t) * layout.unpack(x)[1]["action"][0])
    video = seen["vision_tokens"][0]  # (1, C, T, H, W): the clean frame as it is, the other times 1 - t
    frames = layout.unpack(x)[0][0]
    torch.testing.assert_close(video[0, :, 0], frames[0])
    torch.testing.assert_close(video[0, :, 1], (1 - t) * frames[1])
    assert seen["vision_noisy_frame_indexes"][0].tolist() == [1]
    assert torch.equal(seen["action_domain_ids"][0], torch.tensor([LIBERO_DOMAIN_ID]))
    assert seen["input_ids"].tolist()[-2:] == [den.config["vocab_size"] - 2, den.config["vocab_size"] - 1]


def test_the_two_image_layout_puts_the_future_scene_at_the_end_of_the_chunk_in_time():
    """With the shards' two images (t and t + K) the future frame gets the position Cosmos3's native layout gives
    the latent frame of control step K, and the action tokens keep theirs."""
    from scvc_lightning.diffusers_backend import cosmos3_position_ids

    den = small()
    k = 16
    seq = den.sequence([1, 2, 3], 2, (2, 2), k, torch.tensor([1]), torch.arange(k), torch.device("cpu"))
    _, grid_positions = cosmos3_position_ids()
    und_len = 3
    offset = und_len + den.config["unified_3d_mrope_temporal_modality_margin"]
    native, _ = grid_positions(grid_t=k // 4 + 1, grid_h=2, grid_w=2, temporal_offset=offset, fps=den.fps,
                               base_fps=float(den.config["base_fps"]), temporal_compression_factor=4)
    positions = seq["position_ids"]
    video = positions[:, und_len:und_len + 8]
    torch.testing.assert_close(video[0, 4:], native[0, -4:])  # frame 1 at the native frame K / 4
    torch.testing.assert_close(video[0, :4], native[0, :4])
    actions = positions[0, und_len + 8:]
    torch.testing.assert_close(actions[-1], native[0, -1])  # the last action token at control step K


def test_the_caption_and_token_ids_are_the_pipelines(tmp_path):
    from diffusers import Cosmos3OmniPipeline
    from diffusers.pipelines.cosmos import pipeline_cosmos3_omni as pipeline

    for view_point in (*VIEW_POINT_FRAMING, None):
        for description, frames, fps, h, w in (("lift the red cube", 17, 20.0, 256, 256),
                                               ("open the drawer.", 65, 15.0, 192, 320), ("", 2, 0.0, 0, 10)):
            ours = policy_caption(description, view_point=view_point, num_frames=frames, fps=fps, height=h, width=w)
            theirs = Cosmos3OmniPipeline._build_action_json_prompt(description, view_point=view_point,
                                                                   num_frames=frames, fps=fps, height=h, width=w)
            assert ours == theirs
    assert VIDEO_SYSTEM_PROMPT == pipeline._SYSTEM_PROMPT_VIDEO
    assert VIEW_POINT_FRAMING == pipeline._ACTION_VIEWPOINT_TEMPLATES
    assert LIBERO_DOMAIN_ID == pipeline._EMBODIMENT_TO_DOMAIN_ID["libero"]

    # a word-level tokenizer over the words of the prompt, with a chat template, saved and loaded as a directory
    caption = policy_caption("lift the red cube", view_point="third_person_view", num_frames=17, fps=20.0,
                             height=64, width=64)
    vocab = word_tokenizer(tmp_path / "text_tokenizer", VIDEO_SYSTEM_PROMPT + " " + caption)
    den = small(tokenizer=str(tmp_path / "text_tokenizer"), transformer={"vocab_size": vocab})
    ids = den.token_ids("lift the red cube", 17, 64, 64)
    stand_in = SimpleNamespace(
        config=SimpleNamespace(default_use_system_prompt=True), text_tokenizer=den.tokenizer,
        llm_special_tokens={"start_of_generation": den.tokenizer.convert_tokens_to_ids("<|vision_start|>"),
                            "eos_token_id": den.tokenizer.eos_token_id},
        _build_action_json_prompt=Cosmos3OmniPipeline._build_action_json_prompt,
        **{name: "" for name in ("image_resolution_template", "video_resolution_template",
                                 "inverse_image_resolution_template", "inverse_video_resolution_template",
                                 "duration_template", "inverse_duration_template")})
    cond_ids, _ = Cosmos3OmniPipeline.tokenize_prompt(stand_in, "lift the red cube", num_frames=17, height=64,
                                                      width=64, fps=20.0, action_mode="policy",
                                                      action_view_point="third_person_view")
    assert ids == cond_ids and 0 not in ids  # every word known: the comparison is of real ids
    with pytest.raises(FileNotFoundError, match="text tokenizer from .*nope.*text_tokenizer directory"):
        small(tokenizer=str(tmp_path / "nope"))


def test_what_the_transformer_cannot_take_is_refused_naming_the_entry():
    den = small()
    with pytest.raises(Cosmos3LayoutError, match=r"latent frames \(12, 4, 4\) have C = 12 .*latent_channel = 16"):
        den.check_layout(BlockLayout.of(SPEC, (12, 4, 4), {"actions": (8, 7)}))
    with pytest.raises(Cosmos3LayoutError, match=r"shape \(8, 9\).*A <= the transformer's action_dim 8"):
        den.check_layout(BlockLayout.of(SPEC, (16, 4, 4), {"actions": (8, 9)}))
    injected = BlockSpec(frames=(Frame("scene", 0, "conditioning", "scene"), Frame("value", 1, "invariant", "value"),
                                 Frame("future_scene", 2, "covariant", "future_scene")),
                         blocks=(Block("action", "invariant", "action"),))
    with pytest.raises(Cosmos3LayoutError, match=r"frames \['value'\] are not image frames"):
        den.check_layout(BlockLayout.of(injected, (16, 4, 4), {"actions": (8, 7)}))
    two_blocks = BlockSpec(frames=SPEC.frames, blocks=(*SPEC.blocks, Block("value", "invariant", "value")))
    with pytest.raises(Cosmos3LayoutError, match=r"exactly one block of source 'action'.*\['action', 'value'\]"):
        den.check_layout(BlockLayout.of(two_blocks, (16, 4, 4), {"actions": (8, 7), "value": (1,)}))
    with pytest.raises(ValueError, match="frame_channels=12 but the transformer takes latent_channel=16"):
        Cosmos3Denoiser(frame_channels=12, transformer={"latent_channel": 16})
    with pytest.raises(ValueError, match="no action generation"):
        Cosmos3Denoiser(transformer={"action_gen": False})
    with pytest.raises(ValueError, match="domain_id 9 is outside the transformer's 8 embodiment domains"):
        Cosmos3Denoiser(domain_id=9)
    with pytest.raises(ValueError, match="view_point must be one of"):
        Cosmos3Denoiser(view_point="overhead")
    with pytest.raises(TypeError, match="takes the block layout with every call"):
        den(torch.zeros(1, 4), torch.zeros(1, 4), Conditioning(torch.zeros(4, dtype=torch.long),
                                                               torch.zeros(4, dtype=torch.bool)), layout=None)


def test_pretrained_loads_from_a_local_directory_and_needs_its_tokenizer(tmp_path):
    den = small(seed=3)
    den.transformer.save_pretrained(tmp_path / "transformer")
    with pytest.raises(ValueError, match="set tokenizer to the pipeline's text_tokenizer directory"):
        Cosmos3Denoiser(pretrained=str(tmp_path))
    with pytest.raises(FileNotFoundError, match="cannot load Cosmos3OmniTransformer from .*nope/transformer"):
        Cosmos3Denoiser(pretrained=str(tmp_path / "nope"), tokenizer=str(tmp_path))
    with pytest.raises(ValueError, match="`pretrained` or `transformer`, not both"):
        Cosmos3Denoiser(pretrained=str(tmp_path), tokenizer=str(tmp_path), transformer={"num_hidden_layers": 1})


def test_gradient_checkpointing_is_one_flag_and_changes_no_gradient():
    layout = BlockLayout.of(SPEC, (16, 4, 4), {"actions": (8, 7)})
    _, _, x, levels, clean = packed_inputs(layout, torch.tensor([0.7, 1.2]), torch.tensor([False, False]))
    grads = []
    for flag in (False, True):
        den = small(gradient_checkpointing=flag).train()
        assert den.transformer.gradient_checkpointing is flag
        den(x, levels, Conditioning(layout.role_ids(), clean, text=["a", "b"]), layout=layout).square().mean().backward()
        grads.append(torch.cat([p.grad.flatten() for p in den.parameters() if p.grad is not None]))
    torch.testing.assert_close(grads[0], grads[1])


def test_without_the_extra_one_message_names_the_install_command(monkeypatch):
    from scvc_lightning.diffusers_backend import CosmosExtraMissing

    monkeypatch.setitem(sys.modules, "diffusers", None)
    with pytest.raises(CosmosExtraMissing, match=r'Cosmos3Denoiser needs the cosmos extra .*pip install'):
        Cosmos3Denoiser()
