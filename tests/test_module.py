"""SCVCModule wiring: one batched forward, camera parameters never reach the model, any denoiser plugs in."""

import inspect

import pytest
import torch
from torch import nn

from scvc_testing import make_batch, make_stats
from scvc_lightning.consistency import InvariantTargetMismatch, SelectiveConsistency
from scvc_lightning.data import schema as S
from scvc_lightning.denoisers import Conditioning, ReferenceDenoiser
from scvc_lightning.module import NonFiniteError, SCVCModule


def small_denoiser(num_frames=7):
    return ReferenceDenoiser(num_frames=num_frames, frame_channels=12, frame_height=8, frame_width=8, patch_size=4,
                             dim=32, depth=1, num_heads=2)


def make_module(**kwargs):
    kwargs.setdefault("denoiser", small_denoiser())
    from scvc_lightning.latents import SpaceToDepthCodec

    module = SCVCModule(codec=SpaceToDepthCodec(2), **kwargs)
    module.set_normalization(make_stats())
    return module


class Recorder(nn.Module):
    """Wraps a denoiser and records every call's inputs."""

    def __init__(self, inner):
        super().__init__()
        self.inner = inner
        self.calls = []

    def forward(self, x_sigma, sigma, cond):
        self.calls.append((x_sigma.detach().clone(), sigma.detach().clone(), cond))
        return self.inner(x_sigma, sigma, cond)


def test_both_branches_run_in_one_batched_forward():
    rec = Recorder(small_denoiser())
    module = make_module(denoiser=rec)
    batch = make_batch(batch_size=6, num_rollout=2)
    out = module.pair_forward(batch, generator=torch.Generator().manual_seed(0))
    assert len(rec.calls) == 1
    x_sigma, sigma, cond = rec.calls[0]
    assert x_sigma.shape[0] == 6 + 4  # all nominal rows + the perturbed branch of the 4 pair rows
    # shared noise: the invariant frames of a pair's two branches get bitwise the same noisy input
    inv = list(module.block_spec.invariant)
    assert torch.equal(x_sigma[:4][:, inv], x_sigma[6:][:, inv])
    assert torch.equal(sigma[:4], sigma[6:])
    # the two branches differ where the views differ: current scene (conditioning) and future scene (covariant)
    assert not torch.equal(x_sigma[:4, 5], x_sigma[6:, 5])
    assert out["terms"].loss.shape == (6,)


def test_camera_parameters_never_reach_the_model():
    rec = Recorder(small_denoiser())
    module = make_module(denoiser=rec)
    batch = make_batch()
    other = dict(batch)
    other[S.CAMERA] = torch.full_like(batch[S.CAMERA], 123.0)
    out_a = module.pair_forward(batch, generator=torch.Generator().manual_seed(0))
    out_b = module.pair_forward(other, generator=torch.Generator().manual_seed(0))
    assert torch.equal(out_a["terms"].loss, out_b["terms"].loss)
    assert torch.equal(rec.calls[0][0], rec.calls[1][0])
    without = {k: v for k, v in batch.items() if k != S.CAMERA}
    out_c = module.pair_forward(without, generator=torch.Generator().manual_seed(0))
    assert torch.equal(out_a["terms"].loss, out_c["terms"].loss)
    cond = rec.calls[0][2]
    assert isinstance(cond, Conditioning)
    for value in vars(cond).values():
        assert not (isinstance(value, torch.Tensor) and value.numel() == batch[S.CAMERA].numel()
                    and torch.equal(value.float().flatten(), batch[S.CAMERA].flatten()))


class UserNet(nn.Module):
    """An arbitrary user network: a 3-D conv over (T, H, W), no EDM wrapper, ignores the text."""

    def __init__(self, channels):
        super().__init__()
        self.conv = nn.Conv3d(channels, channels, 3, padding=1)

    def forward(self, x_sigma, sigma, cond):
        return self.conv(x_sigma.transpose(1, 2)).transpose(1, 2) / (1 + sigma.reshape(*sigma.shape, 1, 1, 1))


def test_an_arbitrary_user_module_plugs_in_unchanged():
    module = make_module(denoiser=UserNet(12), lambda_cv=2.0, ramp_fraction=0.0)
    batch = make_batch()
    opt = torch.optim.SGD(module.parameters(), lr=0.01)
    out = module.pair_forward(batch, generator=torch.Generator().manual_seed(0))
    loss = out["terms"].loss.mean()
    loss.backward()
    opt.step()
    assert module.denoiser.conv.weight.grad is not None and bool(torch.isfinite(loss))
    assert out["terms"].consistency[:4].gt(0).all()


def test_invariant_target_check_fires_on_the_wrist_layout():
    module = make_module(denoiser=small_denoiser(9), block_spec="cosmos_wrist")
    batch = make_batch(wrist=True)
    module.pair_forward(batch)  # third-person pairs: identical future wrist images pass
    batch[S.WRIST_FUTURE][1, 1, 0, 0, 0] ^= 1  # a pair whose future wrist frame differs across views
    with pytest.raises(InvariantTargetMismatch, match=r"sample1 \(frames \['future_wrist'\]\)"):
        module.pair_forward(batch)
    relaxed = make_module(denoiser=small_denoiser(9), block_spec="cosmos_wrist", check_invariant_targets=False)
    relaxed.pair_forward(batch)


def test_nan_in_a_batch_names_the_sample():
    module = make_module()
    batch = make_batch()
    batch[S.ACTIONS][3, 2, 1] = float("nan")
    with pytest.raises(NonFiniteError, match=r"'actions' of samples \['sample3'\]"):
        module.pair_forward(batch)


def test_missing_normalisation_and_shape_mismatch_are_explained():
    module = SCVCModule(denoiser=small_denoiser())
    with pytest.raises(RuntimeError, match="no normalisation statistics"):
        module.pair_forward(make_batch())
    module.set_normalization(make_stats())
    with pytest.raises(ValueError, match=r"give latent frames \(192, 2, 2\).*expects \(12, 8, 8\)"):
        module.pair_forward(make_batch())


def test_predict_reads_actions_back_in_raw_units_and_is_deterministic():
    module = make_module()
    batch = make_batch()
    a = module.predict_step(batch, 0)
    b = module.predict_step(batch, 0)
    assert a[S.ACTIONS].shape == (6, 16, 7)
    assert torch.equal(a[S.ACTIONS], b[S.ACTIONS])
    assert a["future_scene"].dtype == torch.uint8 and a["future_scene"].shape == (6, 3, 16, 16)


def test_single_view_trains_every_row_once_without_consistency():
    module = make_module(single_view=True, lambda_cv=2.0, ramp_fraction=0.0)
    out = module.pair_forward(make_batch(num_rollout=0), generator=torch.Generator().manual_seed(0))
    assert torch.equal(out["terms"].consistency, torch.zeros(6))
    assert out["pair_rows"].numel() == 0


def test_init_weights_copies_weights_and_statistics(tmp_path):
    import lightning as L

    source = make_module()
    source.pair_forward(make_batch())  # learns the frame and vector shapes
    with torch.no_grad():
        for p in source.parameters():
            p.add_(torch.randn_like(p))
    trainer = L.Trainer(logger=False, enable_checkpointing=False)
    trainer.strategy.connect(source)
    path = tmp_path / "base.ckpt"
    trainer.save_checkpoint(path)
    from scvc_lightning.latents import SpaceToDepthCodec

    target = SCVCModule(denoiser=small_denoiser(), codec=SpaceToDepthCodec(2), init_weights=str(path))
    for (name, a), (_, b) in zip(source.state_dict().items(), target.state_dict().items()):
        assert torch.equal(a, b), name
    assert target.normalizer.to_dict() == source.normalizer.to_dict()
    assert target.frame_shape == source.frame_shape and target.vector_shapes == source.vector_shapes
    with pytest.raises(FileNotFoundError, match="init_weights: no checkpoint"):
        SCVCModule(denoiser=small_denoiser(), init_weights=str(tmp_path / "missing.ckpt"))


class Constant(nn.Module):
    """A denoiser that ignores its input and returns fixed latents (an oracle when they are the targets)."""

    def __init__(self, latents):
        super().__init__()
        self.register_buffer("latents", latents)
        self.scale = nn.Parameter(torch.ones(()))

    def forward(self, x_sigma, sigma, cond):
        assert sigma.shape == x_sigma.shape[:2]  # per-frame levels
        return self.latents[: x_sigma.shape[0]] * self.scale


def test_rollout_actions_enter_clean_and_are_not_supervised():
    rec = Recorder(small_denoiser())
    with torch.no_grad():  # output layers off zero, so every input reaches the prediction
        for p in rec.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
    module = make_module(denoiser=rec)
    batch = make_batch(batch_size=6, num_rollout=2)
    out = module.pair_forward(batch, generator=torch.Generator().manual_seed(0))
    x_sigma, sigma, cond = rec.calls[0]
    action = [f.index for f in module.block_spec.frames if f.source == "action"][0]
    assert cond.conditioning_mask.shape == (10, 7)
    assert cond.conditioning_mask[4:6, action].all() and not cond.conditioning_mask[:4, action].any()
    assert torch.equal(x_sigma[4:6, action], out["target_0"][4:6, action])  # fed clean ...
    assert torch.allclose(sigma[4:6, action], torch.tensor(module.sigma_conditioning))  # ... at its own level
    # ... and not a target: the prediction keeps the clean chunk, so the row's action error is zero ...
    assert torch.equal(out["denoised_0"][4:6, action], out["target_0"][4:6, action])
    # ... while the chunk is an input: other actions change what the row predicts for its other frames
    other = dict(batch)
    other[S.ACTIONS] = batch[S.ACTIONS].clone()
    other[S.ACTIONS][4:6] += 1.0
    changed = module.pair_forward(other, generator=torch.Generator().manual_seed(0))
    assert not torch.allclose(changed["terms"].supervised[4:6], out["terms"].supervised[4:6])
    assert torch.equal(changed["terms"].supervised[:4], out["terms"].supervised[:4])
    supervised = make_module(denoiser=small_denoiser(), rollout_actions="supervised")
    assert supervised.pair_forward(batch, generator=torch.Generator().manual_seed(0))["terms"].supervised.shape == (6,)


def test_validation_action_metric_is_zero_for_an_oracle_and_one_for_the_mean_predictor():
    batch = make_batch(batch_size=6, num_rollout=2)
    stats = make_stats()
    stats[S.ACTIONS]["mean"] = [0.25] * 7
    probe = make_module()
    probe.set_normalization(stats)
    asm = probe.assembler(batch)
    rows = torch.arange(6)
    views = torch.cat([torch.zeros(6, dtype=torch.long), torch.ones(4, dtype=torch.long)])
    truth = asm.assemble(batch, views, torch.cat([rows, rows[:4]]))  # nominal rows, then the pairs' perturbed views
    oracle = make_module(denoiser=Constant(truth))
    oracle.set_normalization(stats)
    errors = oracle.sampled_action_errors(batch, torch.Generator().manual_seed(0))
    assert errors["nominal"].shape == (6,) and errors["perturbed"].shape == (4,)
    assert float(errors["nominal"].abs().max()) < 1e-5 and float(errors["perturbed"].abs().max()) < 1e-5
    mean_latents = truth.clone()
    action = [f.index for f in probe.block_spec.frames if f.source == "action"][0]
    mean_latents[:, action] = probe.normalizer.normalize(S.ACTIONS, torch.full((1, 7), 0.25)).mean()
    mean_model = make_module(denoiser=Constant(mean_latents))
    mean_model.set_normalization(stats)
    errors = mean_model.sampled_action_errors(batch, torch.Generator().manual_seed(0))
    manual = (batch[S.ACTIONS] - 0.25).abs().flatten(1).mean(1)
    torch.testing.assert_close(errors["nominal"], manual, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(errors["nominal_mean"], manual, rtol=1e-6, atol=1e-6)


def test_sigma_data_reaches_the_preconditioner_and_a_mismatch_is_refused():
    module = SCVCModule(sigma_data=0.3)
    assert module.denoiser.sigma_data == 0.3 and module.objective.sigma_data == 0.3
    with pytest.raises(ValueError, match=r"sigma_data=0.5 but model.sigma_data=0.3"):
        SCVCModule(denoiser=small_denoiser(), sigma_data=0.3)


def test_sampler_range_comes_from_the_schedule_and_travels_in_the_checkpoint():
    from scvc_lightning.edm import HybridSchedule, LogNormalSchedule

    module = make_module()
    assert (module.sample_sigma_min, module.sample_sigma_max) == HybridSchedule().sampling_range(7)
    edm_module = make_module(noise_schedule=LogNormalSchedule(), sampler="euler")
    low, high = LogNormalSchedule().sampling_range(7)
    assert (edm_module.sample_sigma_min, edm_module.sample_sigma_max) == (low, high)
    checkpoint = {}
    edm_module.on_save_checkpoint(checkpoint)
    module.on_load_checkpoint(checkpoint)  # a module built with another schedule samples what was trained
    assert (module.sample_sigma_min, module.sample_sigma_max) == (low, high)
    with pytest.raises(ValueError, match="sample_sigma_min < sample_sigma_max"):
        make_module(sample_sigma_min=5.0, sample_sigma_max=1.0)


@pytest.mark.parametrize("arm, logged", [({}, True), ({"pairing": "derangement"}, False),
                                         ({"noise": "independent"}, False)])
def test_training_guard_monitor_is_logged_only_where_it_is_comparable(arm, logged):
    module = make_module(**arm)
    seen = {}
    module.log = lambda name, value, **kw: seen.__setitem__(name, value)
    module._shared_step(make_batch(), "train", 0)
    assert ("train/covariant_guard" in seen) == logged


def test_init_weights_keeps_its_statistics_and_says_when_the_shards_differ(tmp_path):
    import lightning as L

    source = make_module()
    source.pair_forward(make_batch())
    trainer = L.Trainer(logger=False, enable_checkpointing=False)
    trainer.strategy.connect(source)
    path = tmp_path / "base.ckpt"
    trainer.save_checkpoint(path)
    from scvc_lightning.latents import SpaceToDepthCodec

    class Data:
        def __init__(self, stats):
            self.stats = stats

        def normalization_stats(self):
            return self.stats

    for shards_stats, warns in ((make_stats(), False), ({**make_stats(), S.VALUE: {"min": [-2.0], "max": [2.0]}}, True)):
        target = SCVCModule(denoiser=small_denoiser(), codec=SpaceToDepthCodec(2), init_weights=str(path))
        target._trainer = type("T", (), {"datamodule": Data(shards_stats)})()
        with pytest.warns(UserWarning, match=r"keeping its normalisation statistics.*\['value'\]") if warns else \
                _no_warning():
            target.setup("fit")
        assert target.normalizer.to_dict() == source.normalizer.to_dict()  # kept either way


class _no_warning:
    def __enter__(self):
        import warnings
        self._catch = warnings.catch_warnings()
        self._catch.__enter__()
        warnings.simplefilter("error")

    def __exit__(self, *exc):
        return self._catch.__exit__(*exc)


def test_objective_arguments_keep_the_objectives_defaults_and_types():
    """The module's __init__ is its LightningCLI config, so it repeats the objective's arguments; keep them equal."""
    module = inspect.signature(SCVCModule.__init__).parameters
    objective = inspect.signature(SelectiveConsistency.__init__).parameters
    shared = [n for n in objective if n in module and n != "self"]
    assert shared == ["block_spec", "lambda_cv", "ramp_fraction", "frames", "noise", "pairing", "sigma_data",
                      "noise_schedule"]
    for name in shared:
        assert module[name].default == objective[name].default, name
        if name not in ("block_spec", "noise_schedule"):  # a preset name or mapping there; edm.NoiseSchedule both
            assert module[name].annotation == objective[name].annotation, name


def test_a_copy_shares_the_optimizer_factory_and_trainer_and_copies_the_weights():
    """Weight averaging deep-copies the module. LightningCLI's optimizer factory keeps the CLI, the CLI the trainer,
    and under DDP's subprocess launcher the trainer holds child processes with locks, which cannot be copied."""
    import copy
    import threading

    lock = threading.Lock()

    def factory(params, held=lock):  # an optimizer factory that, like LightningCLI's, holds something uncopyable
        return torch.optim.AdamW(params)

    with pytest.raises(TypeError):
        copy.deepcopy(factory.__defaults__)  # the failure the module's copy avoids
    module = SCVCModule(denoiser=ReferenceDenoiser(num_frames=7, dim=32, depth=1, num_heads=2), optimizer=factory)
    module._trainer = type("FakeTrainer", (), {"held": lock})()
    clone = copy.deepcopy(module)
    assert clone.optimizer_factory is factory and clone._trainer is module._trainer
    name = next(n for n, _ in module.named_parameters())
    p, q = dict(module.named_parameters())[name], dict(clone.named_parameters())[name]
    assert torch.equal(p, q) and p.data_ptr() != q.data_ptr()
    with torch.no_grad():
        q.add_(1.0)
    assert not torch.equal(p, q)
    module._trainer = None


def test_augmentation_changes_each_views_pixels_alike_and_leaves_the_invariant_targets():
    """One draw per (sample, view): a view's current and future images get the same jitter (identical inputs stay
    identical), the two views get different ones, the same step redraws the same, and validation is unaugmented."""
    from scvc_lightning.augment import PhotometricAugmentation

    module = make_module(augmentation=PhotometricAugmentation(), lambda_cv=2.0)
    batch = make_batch()
    batch[S.IMAGE_FUTURE] = batch[S.IMAGE_CURRENT].clone()
    out = module.augmented(batch, index=7)
    assert torch.equal(out[S.IMAGE_CURRENT], out[S.IMAGE_FUTURE])
    assert not torch.equal(out[S.IMAGE_CURRENT], batch[S.IMAGE_CURRENT])
    first_view = out[S.IMAGE_CURRENT][:, 0].float() - batch[S.IMAGE_CURRENT][:, 0].float()
    second_view = out[S.IMAGE_CURRENT][:, 1].float() - batch[S.IMAGE_CURRENT][:, 1].float()
    assert not torch.allclose(first_view, second_view)
    assert torch.equal(module.augmented(batch, index=7)[S.IMAGE_CURRENT], out[S.IMAGE_CURRENT])
    assert not torch.equal(module.augmented(batch, index=8)[S.IMAGE_CURRENT], out[S.IMAGE_CURRENT])
    for key in (S.ACTIONS, S.PROPRIO, S.PROPRIO_FUTURE, S.VALUE):
        assert out[key] is batch[key]
    terms = module.pair_forward(out)["terms"]  # the invariant-target check runs inside and passes
    assert torch.isfinite(terms.loss).all()
    latents = {**batch, S.LATENT_KEYS[S.IMAGE_CURRENT]: torch.zeros(1)}
    with pytest.raises(ValueError, match="use_stored_latents: false"):
        module.augmented(latents, index=0)


def test_a_random_shift_moves_the_pixels_and_keeps_the_invariant_targets():
    from scvc_lightning.augment import RandomShift

    module = make_module(augmentation=RandomShift(pad=2), lambda_cv=2.0)
    batch = make_batch()
    out = module.augmented(batch, index=3)
    assert not torch.equal(out[S.IMAGE_CURRENT], batch[S.IMAGE_CURRENT])
    for key in (S.ACTIONS, S.PROPRIO, S.PROPRIO_FUTURE, S.VALUE):
        assert out[key] is batch[key]
    terms = module.pair_forward(out)["terms"]  # the invariant-target check runs inside and passes
    assert torch.isfinite(terms.loss).all()
