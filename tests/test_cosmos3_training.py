"""The whole package on Cosmos3's native action tokens: SCVCModule on a spec with blocks beyond frames (the video
latents and an action block (K, A)), the objective of Eq. (1) on the packed blocks against the formula written out
per element, shared noise per pair, the ablations, `scvc fit` with configs/cosmos3/tiny.yaml on the shipped shards,
the guard on the video block, the checkpoint as a policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cosmos3_testing import fit_tiny_cosmos3
from scvc_testing import make_batch, make_stats

from scvc_lightning.blocks import BlockSpec, FrameRole
from scvc_lightning.data import schema
from scvc_lightning.latents import SpaceToDepthCodec

pytestmark = pytest.mark.usefixtures("cosmos_extra")


def module(**kwargs):
    """SCVCModule on cosmos3_policy with a tiny Cosmos3 transformer on 16 x 16 images (48 x 4 x 4 latent frames)."""
    from scvc_lightning.denoisers import Cosmos3Denoiser
    from scvc_lightning.module import SCVCModule

    m = SCVCModule(denoiser=Cosmos3Denoiser(frame_channels=48, seed=0), block_spec="cosmos3_policy",
                   codec=SpaceToDepthCodec(4), **kwargs)
    m.set_normalization(make_stats())
    return m


def capture_denoiser_calls(m) -> list[dict]:
    calls = []
    m.denoiser.register_forward_hook(
        lambda mod, args, kwargs, out: calls.append({"x": args[0].detach(), "sigma": args[1].detach(),
                                                     "cond": args[2], "layout": kwargs["layout"]}), with_kwargs=True)
    return calls


def rf_weight(sigma):
    return (sigma ** 2 + 1) / sigma ** 2  # the rectified-flow loss weight (EDM's form at sigma_data 1)


def test_the_objective_on_the_blocks_is_eq1_per_element_with_one_count_for_both_sums():
    """Both sums over the supervised elements of the future-scene frame (768) and the action block (112); a rollout
    row's action elements are neither supervised nor consistent; lambda multiplies the action block's disagreement."""
    m = module(lambda_cv=1.5)
    batch = make_batch(batch_size=5, num_rollout=2)
    with torch.no_grad():
        out = m.pair_forward(batch, generator=torch.Generator().manual_seed(7))
    layout = m.block_layout()
    assert layout.num_elements == 2 * 768 + 112 and out["target_0"].shape == (5, layout.num_elements)
    draw = m.objective.draw_noise(out["target_0"], generator=torch.Generator().manual_seed(7))  # the step's draw
    action = layout.mask([FrameRole.INVARIANT])
    future = layout.mask([FrameRole.COVARIANT])
    num_supervised = int((action | future).sum())
    assert num_supervised == 768 + 112
    is_pair = batch[schema.IS_PAIR]
    d0, dp, x0, xp = out["denoised_0"], out["denoised_p"], out["target_0"], out["target_p"]
    for row in range(5):
        keep = (future | action) if is_pair[row] else future  # a rollout row's actions are conditioning
        w = rf_weight(draw.sigma_0[row])
        err_0 = w * ((d0[row] - x0[row])[keep] ** 2).sum() / num_supervised
        if is_pair[row]:
            err_p = w * ((dp[row] - xp[row])[keep] ** 2).sum() / num_supervised
            supervised, consistency = (err_0 + err_p) / 2, 1.5 * w * ((d0[row] - dp[row])[action] ** 2).sum() / num_supervised
        else:
            supervised, consistency = err_0, torch.tensor(0.0)
        assert float(out["terms"].supervised[row]) == pytest.approx(float(supervised), rel=1e-5)
        assert float(out["terms"].consistency[row]) == pytest.approx(float(consistency), rel=1e-5, abs=1e-12)
    assert bool((out["terms"].consistency[is_pair] > 0).all())


def test_both_branches_run_in_one_denoiser_call_with_shared_noise_and_rollout_actions_clean():
    m = module()
    calls = capture_denoiser_calls(m)
    rows = []
    m.denoiser.transformer.register_forward_hook(lambda *a: rows.append(1))
    batch = make_batch(batch_size=5, num_rollout=2)
    with torch.no_grad():
        out = m.pair_forward(batch, generator=torch.Generator().manual_seed(0))
    assert len(calls) == 1 and len(rows) == 5 + 3  # one denoiser call, the transformer once per row of B + P
    x, sigma, cond, layout = calls[0]["x"], calls[0]["sigma"], calls[0]["cond"], calls[0]["layout"]
    assert layout == m.block_layout() and x.shape == (8, layout.num_elements)
    clean = torch.cat([out["target_0"], out["target_p"][:3]])
    generated = ~cond.row_mask(8)
    for j in range(3):  # the perturbed branch of pair j is row 5 + j: the same sigma and the same noise
        torch.testing.assert_close(sigma[5 + j][generated[5 + j]], sigma[j][generated[j]])
        noise_p = ((x[5 + j] - clean[5 + j]) / sigma[5 + j])[generated[5 + j]]
        noise_0 = ((x[j] - clean[j]) / sigma[j])[generated[j]]
        torch.testing.assert_close(noise_p, noise_0, rtol=1e-4, atol=1e-4)
    action = layout.per_element(layout.entry_flags(lambda seg: seg.source == "action"))
    scene = layout.per_element(layout.entry_flags(lambda seg: seg.name == "scene"))
    mask = cond.row_mask(8)
    assert bool(mask[:, scene].all())  # the current scene is clean in every row
    assert bool(mask[3:5][:, action].all()) and not bool(mask[:3][:, action].any())  # rollout rows' actions clean
    assert not bool(mask[5:][:, action].any())


def test_independent_noise_wrong_coordinate_and_derangement_run_on_the_blocks():
    batch = make_batch(batch_size=6, num_rollout=1)
    independent = module(noise="independent")
    calls = capture_denoiser_calls(independent)
    with torch.no_grad():
        independent.pair_forward(batch, generator=torch.Generator().manual_seed(0))
    sigma = calls[0]["sigma"]
    assert not torch.allclose(sigma[6, -1], sigma[0, -1])  # a second draw for the perturbed branch

    wrong = module(frames="invariant_and_covariant", lambda_cv=2.0)
    with torch.no_grad():
        out = wrong.pair_forward(batch, generator=torch.Generator().manual_seed(1))
        layout_masks = wrong.objective.masks(wrong.block_layout())
    layout = wrong.block_layout()
    assert torch.equal(layout_masks.consistency, layout.mask(["invariant", "covariant"]))
    draw = wrong.objective.draw_noise(out["target_0"], generator=torch.Generator().manual_seed(1))
    d0, dp = out["denoised_0"], out["denoised_p"]
    sup = int(layout.mask(["invariant", "covariant"]).sum())
    row = 0
    expected = 2.0 * rf_weight(draw.sigma_0[row]) * ((d0[row] - dp[row])[layout_masks.consistency] ** 2).sum() / sup
    assert float(out["terms"].consistency[row]) == pytest.approx(float(expected), rel=1e-5)

    shuffled = module(pairing="derangement")
    with torch.no_grad():
        out = shuffled.pair_forward(batch, generator=torch.Generator().manual_seed(2),
                                    perm_generator=torch.Generator().manual_seed(3))
    action = layout.per_element(layout.entry_flags(lambda seg: seg.source == "action"))
    perm = shuffled.objective.pair_permutation(batch[schema.IS_PAIR], generator=torch.Generator().manual_seed(3))
    pairs = batch[schema.IS_PAIR].nonzero().flatten()
    assert bool((perm[pairs] != pairs).all())
    torch.testing.assert_close(out["target_p"][pairs][:, action], out["target_0"][perm[pairs]][:, action])


def test_the_action_block_decodes_to_the_chunk_and_the_spec_refuses_a_frame_denoiser():
    from scvc_lightning.denoisers import Cosmos3Denoiser, ReferenceDenoiser
    from scvc_lightning.module import SCVCModule

    m = module()
    batch = make_batch(batch_size=3, num_rollout=0)
    target_0, _, _ = m.pair_targets(batch)
    decoded = m.decode_outputs(batch, target_0)
    torch.testing.assert_close(decoded[schema.ACTIONS], batch[schema.ACTIONS], rtol=1e-5, atol=1e-5)
    assert decoded["future_scene"].shape == (3, 3, 16, 16) and m.latent_shape(2) == (2, 2 * 768 + 112)
    with pytest.raises(ValueError, match=r"blocks \['action'\] beside its frames, but the denoiser \(the default\)"):
        SCVCModule(block_spec="cosmos3_policy")
    with pytest.raises(ValueError, match="takes latent frames only"):
        SCVCModule(block_spec="cosmos3_policy", denoiser=ReferenceDenoiser(num_frames=2))
    with pytest.raises(ValueError, match="the block spec has frames only; use a spec with blocks"):
        SCVCModule(denoiser=Cosmos3Denoiser(seed=0))
    wrong_channels = SCVCModule(denoiser=Cosmos3Denoiser(frame_channels=12, seed=0), block_spec="cosmos3_policy",
                                codec=SpaceToDepthCodec(4))
    wrong_channels.set_normalization(make_stats())
    with pytest.raises(ValueError, match=r"C = 48 channels but the transformer takes latent_channel = 12"):
        wrong_channels.pair_forward(batch)


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    return fit_tiny_cosmos3(tmp_path_factory.mktemp("cosmos3_fit"))


@pytest.mark.slow
def test_scvc_fit_with_the_cosmos3_overlay_trains_and_the_guard_reads_the_video_block(fitted):
    cli, ckpt = fitted
    assert cli.trainer.global_step == 2 and ckpt.is_file()
    model = cli.model
    assert type(model.denoiser).__name__ == "Cosmos3Denoiser" and model.block_spec == BlockSpec.cosmos3_policy()
    assert all(torch.isfinite(p).all() for p in model.parameters())
    guard = next(c for c in cli.trainer.callbacks if type(c).__name__ == "CovariantGuard").last
    assert set(guard) == {"guard/covariant_ratio", "guard/covariant_ratio/sigma_0.5", "guard/covariant_ratio/sigma_2",
                          "guard/invariant_disagreement/action", "guard/reference"}
    assert 0 < guard["guard/covariant_ratio"] < 10 and guard["guard/reference"] == pytest.approx(1 / 9)
    logged = cli.trainer.logged_metrics
    for key in ("train/loss", "val/loss", "val/action_mae", "train/covariant_guard"):
        assert bool(torch.isfinite(torch.as_tensor(logged[key]))), key
    stored = torch.load(ckpt, map_location="cpu", weights_only=True)["scvc"]
    assert stored["block_spec"] == BlockSpec.cosmos3_policy().to_dict()
    assert stored["block_spec"]["blocks"] == [{"name": "action", "role": "invariant", "source": "action"}]


@pytest.mark.slow
def test_the_guard_ratio_is_the_future_scene_frames_own(fitted):
    """The logged pooled ratio recomputed from the module's pair predictions over the future-scene frame alone."""
    from scvc_lightning.callbacks.ema import averaged_weights
    from scvc_lightning.seeding import derive_seed

    cli, _ = fitted
    model, guard = cli.model, next(c for c in cli.trainer.callbacks if type(c).__name__ == "CovariantGuard")
    loader = cli.datamodule.val_dataloader()
    batch = next(iter(loader))
    layout = model.block_layout()
    num, den = 0.0, 0.0
    with averaged_weights(cli.trainer, model, guard), torch.no_grad():
        model.eval()
        for i, s in enumerate(guard.sigmas):
            gen = torch.Generator().manual_seed(derive_seed(guard.seed, 0, i))
            noise = torch.randn(layout.shape(batch["is_pair"].shape[0]), generator=gen)
            out = model.denoise_pairs(batch, torch.full((noise.shape[0],), s), noise)
            f0, fp = layout.unpack(out["denoised_0"])[0][:, 1], layout.unpack(out["denoised_p"])[0][:, 1]
            t0, tp = layout.unpack(out["target_0"])[0][:, 1], layout.unpack(out["target_p"])[0][:, 1]
            true = (t0 - tp).pow(2).flatten(1).sum(1).double()
            keep = out["is_pair"] & (true >= guard.floor)
            num += float((f0 - fp).pow(2).flatten(1).sum(1).double()[keep].sum())
            den += float(true[keep].sum())
    assert guard.last["guard/covariant_ratio"] == pytest.approx((num / den) ** 0.5, rel=1e-4)


@pytest.mark.slow
def test_the_checkpoint_plans_as_a_policy_from_its_action_block(fitted):
    from scvc_lightning.evaluation.policy import Observation, SCVCPolicy

    _, ckpt = fitted
    policy = SCVCPolicy.from_checkpoint(ckpt, weights="ema")
    assert type(policy.module.denoiser).__name__ == "Cosmos3Denoiser" and policy.image_size == (64, 64)
    rng = np.random.default_rng(0)
    obs = Observation(scene=rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
                      proprio=rng.normal(size=8).astype(np.float32), language="lift the red cube")
    policy.reset(seed=0)
    plan = policy.plan(obs)
    assert plan.actions.shape == (16, 7) and np.isfinite(plan.actions).all() and plan.value is None
    assert plan.future_scene.shape == (64, 64, 3) and plan.future_scene.dtype == np.uint8
    policy.reset(seed=0)
    np.testing.assert_array_equal(policy.plan(obs).actions, plan.actions)  # seeded sampler
    lane = policy.lane(seed=0)
    batched = policy.plan_batch([obs], [lane.generator])[0]
    np.testing.assert_allclose(batched.actions, plan.actions, rtol=1e-4, atol=1e-4)


@pytest.mark.slow
def test_the_nano_config_loads_a_local_pipeline_directory(tmp_path, monkeypatch):
    """configs/cosmos3/nano.yaml with COSMOS3_NANO pointing at a pipeline layout (transformer/, text_tokenizer/) of a
    tiny model saved with save_pretrained: the weights and the tokenizer arrive, nothing downloads, and a step runs
    once a codec gives the transformer's 48 latent channels (space-to-depth by 4 stands in for the Wan 2.2 VAE)."""
    import yaml
    from cosmos3_testing import CONFIGS, METHOD, word_tokenizer

    from scvc_lightning.cli import lightning_cli
    from scvc_lightning.denoisers import Cosmos3Denoiser

    vocab = word_tokenizer(tmp_path / "model" / "text_tokenizer", "lift the red cube")
    source = Cosmos3Denoiser(frame_channels=48, seed=5, transformer={"vocab_size": vocab})
    source.transformer.save_pretrained(tmp_path / "model" / "transformer")
    monkeypatch.setenv("COSMOS3_NANO", str(tmp_path / "model"))
    cfg = tmp_path / "local.yaml"
    cfg.write_text(yaml.safe_dump({"trainer": {"accelerator": "cpu", "logger": False},
                                   "model": {"codec": {"class_path": "scvc_lightning.latents.SpaceToDepthCodec",
                                                       "init_args": {"factor": 4}}}}))
    nano = CONFIGS / "cosmos3" / "nano.yaml"
    cli = lightning_cli(["--config", str(METHOD), "--config", str(nano), "--config", str(cfg)], run=False)
    model = cli.model
    for name, value in source.transformer.state_dict().items():
        assert torch.equal(model.denoiser.transformer.state_dict()[name], value), name
    assert model.denoiser.tokenizer is not None and model.denoiser.transformer.gradient_checkpointing
    assert model.block_spec == BlockSpec.cosmos3_policy() and model.sampler == "euler"
    model.set_normalization(make_stats())
    batch = make_batch(batch_size=3, num_rollout=1, image_size=16)
    assert torch.isfinite(model.pair_forward(batch)["terms"].loss).all()
    ids = model.denoiser.token_ids("lift the red cube", 17, 64, 64)
    assert ids[-1] == model.denoiser.tokenizer.convert_tokens_to_ids("<|vision_start|>")
    # without a codec of 48 channels the denoiser names the mismatch
    (tmp_path / "plain.yaml").write_text("trainer: {accelerator: cpu, logger: false}\n")
    plain = lightning_cli(["--config", str(METHOD), "--config", str(nano), "--config", str(tmp_path / "plain.yaml")],
                          run=False).model
    plain.set_normalization(make_stats())
    with pytest.raises(ValueError, match=r"C = 192 channels but the transformer takes latent_channel = 48"):
        plain.pair_forward(make_batch(batch_size=2, num_rollout=0, image_size=16))
