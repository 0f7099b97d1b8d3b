"""SCVCPolicy: a real tiny checkpoint as a policy; conditioning from the observation, seeded, open loop, weights.

``build_tiny_checkpoint`` (also used by test_eval.py) writes synthetic 64x64 pair shards with the package's own
encoder and shard writer, trains an SCVCModule for 2 steps with PairDataModule through LightningCLI
(``Trainer.fit``) and keeps the checkpoint ``ModelCheckpoint`` writes during training.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from scvc_lightning.data import schema
from scvc_lightning.data.samples import encode_sample
from scvc_lightning.data.shards import update_index, write_shard_atomic
from scvc_lightning.evaluation.policy import CURRENT_STATE_KEY, Observation, SCVCPolicy

# The module's defaults (ReferenceDenoiser 192 x 8 x 8 frames, SpaceToDepthCodec(8), so 64 x 64 images): the
# checkpoint's hyper-parameters do not record the denoiser or codec (module.py ignores them), so
# load_for_inference can only rebuild the default architecture.
IMAGE_SIZE = 64
CHUNK = 16
ACTION_DIM = 7
PROPRIO_DIM = 8


def write_synthetic_shards(shard_dir: Path, num_train_shards: int = 2, per_shard: int = 4, seed: int = 0,
                           chunk: int = CHUNK) -> None:
    rng = np.random.default_rng(seed)

    def image() -> np.ndarray:
        return rng.integers(0, 256, size=(IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)

    shards = [("train", i) for i in range(num_train_shards)] + [("heldout", 0)]
    for split, j in shards:
        samples = []
        for i in range(per_shard):
            episode = j * per_shard + i
            meta = {"task": "Lift", "language": "lift the red cube", "episode": episode, "timestep": 0,
                    "kind": "demo", "split": split, "camera_nominal": list(schema.NOMINAL_CAMERA),
                    "camera_perturbed": [25.0, 0.0, 100.0, 0.0, 0.0]}
            samples.append(encode_sample(
                f"{split}-{episode:04d}", nominal_current=image(), nominal_future=image(), perturbed_current=image(),
                perturbed_future=image(), proprio=rng.normal(size=PROPRIO_DIM),
                proprio_future=rng.normal(size=PROPRIO_DIM), actions=rng.uniform(-1, 1, size=(chunk, ACTION_DIM)),
                value=float(rng.uniform(-1, 1)), meta=meta))
        entry = write_shard_atomic(shard_dir / f"{split}-{j:04d}.tar", samples, split)
        update_index(shard_dir, entry)


def tiny_fit_config(shard_dir: Path, root: Path, max_steps: int = 2) -> dict:
    return {
        "seed_everything": 0,
        "trainer": {"accelerator": "cpu", "devices": 1, "max_steps": max_steps, "logger": False,
                    "enable_progress_bar": False, "enable_model_summary": False,
                    "limit_val_batches": 0, "default_root_dir": str(root),
                    "callbacks": [{"class_path": "lightning.pytorch.callbacks.EMAWeightAveraging",
                                   "init_args": {"decay": 0.5}},
                                  # written during training, as `scvc fit` writes them: after fit ends the EMA
                                  # callback copies the average into the live weights, so both would be equal
                                  {"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                                   "init_args": {"dirpath": str(root / "ckpt"), "filename": "tiny",
                                                 "every_n_train_steps": max_steps, "save_top_k": -1}}]},
        "model": {"block_spec": "cosmos_scene_only", "num_sample_steps": 2,
                  "optimizer": {"class_path": "torch.optim.AdamW", "init_args": {"lr": 0.01}},
},
        "data": {"shards": str(shard_dir), "batch_size": 4, "num_workers": 0, "shuffle_buffer": 0},
    }


def build_tiny_checkpoint(root: Path, chunk: int = CHUNK) -> Path:
    """Shards + a 2-step fit with EMA; returns the checkpoint ModelCheckpoint wrote at the last step."""
    from scvc_lightning.cli import lightning_cli

    shard_dir = root / "shards"
    write_synthetic_shards(shard_dir, chunk=chunk)
    config = root / "fit.yaml"
    config.write_text(yaml.safe_dump(tiny_fit_config(shard_dir, root)))
    cli = lightning_cli(["--config", str(config)], run=False)
    cli.trainer.fit(cli.model, datamodule=cli.datamodule)
    return root / "ckpt" / "tiny.ckpt"


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> Path:
    return build_tiny_checkpoint(tmp_path_factory.mktemp("tiny_ckpt"))


def observation(seed: int = 0, language: str = "lift the red cube", wrist: bool = False) -> Observation:
    rng = np.random.default_rng(seed)
    return Observation(scene=rng.integers(0, 256, (IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8),
                       proprio=rng.normal(size=PROPRIO_DIM).astype(np.float32), language=language,
                       wrist=rng.integers(0, 256, (IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8) if wrist else None)


def test_checkpoint_loads_as_a_policy_with_its_shapes(tiny_ckpt):
    policy = SCVCPolicy.from_checkpoint(tiny_ckpt)
    assert policy.image_size == (IMAGE_SIZE, IMAGE_SIZE)
    assert (policy.proprio_dim, policy.action_dim, policy.chunk_size) == (PROPRIO_DIM, ACTION_DIM, CHUNK)
    assert policy.weights == "ema" and not policy.needs_wrist
    assert not policy.module.training


def test_batch_puts_the_observation_in_view_slot_0_and_zero_targets(tiny_ckpt):
    policy = SCVCPolicy.from_checkpoint(tiny_ckpt)
    obs = observation()
    batch = policy.build_batch(obs)
    assert batch[schema.IMAGE_CURRENT].shape == (1, 2, 3, IMAGE_SIZE, IMAGE_SIZE)
    assert torch.equal(batch[schema.IMAGE_CURRENT][0, 0].permute(1, 2, 0), torch.from_numpy(obs.scene))
    assert torch.equal(batch[schema.PROPRIO][0], torch.from_numpy(obs.proprio))
    assert batch[schema.ACTIONS].shape == (1, CHUNK, ACTION_DIM) and not batch[schema.ACTIONS].any()
    assert not batch[schema.IMAGE_FUTURE].any() and not batch[schema.VALUE].any()
    assert batch[schema.LANGUAGE] == [obs.language]
    # the conditioning frames of the sampled sequence are exactly the observation's latents
    latents = policy.module.predict_latents(batch, generator=torch.Generator().manual_seed(0), num_steps=2)
    scene_frame = policy.module.block_spec.frame("scene").index
    expected = policy.module.codec.encode(batch[schema.IMAGE_CURRENT][:, 0])
    assert torch.equal(latents[:, scene_frame], expected)


def test_conditioning_changes_the_plan_and_the_seed_fixes_it(tiny_ckpt):
    policy = SCVCPolicy.from_checkpoint(tiny_ckpt)
    policy.reset(3)
    a = policy.plan(observation(0))
    policy.reset(3)
    b = policy.plan(observation(0))
    policy.reset(4)
    c = policy.plan(observation(0))
    policy.reset(3)
    d = policy.plan(observation(1))  # another scene image and proprio, same noise
    assert a.actions.shape == (CHUNK, ACTION_DIM) and a.actions.dtype == np.float32
    assert np.array_equal(a.actions, b.actions) and np.array_equal(a.future_scene, b.future_scene)
    assert not np.array_equal(a.actions, c.actions)
    assert not np.array_equal(a.actions, d.actions)
    assert a.future_scene.shape == (IMAGE_SIZE, IMAGE_SIZE, 3) and a.future_scene.dtype == np.uint8
    # actions come back in raw units: the action frame's tiled copies averaged, then min-max denormalised
    latents = policy.module.predict_latents(policy.build_batch(observation(0)),
                                            generator=torch.Generator().manual_seed(3))
    flat = latents[0, policy.module.block_spec.frame("action").index].flatten().numpy().astype(np.float64)
    length = CHUNK * ACTION_DIM
    normed = np.array([flat[j::length].mean() for j in range(length)]).reshape(CHUNK, ACTION_DIM)
    low = policy.module.normalizer.low[schema.ACTIONS].numpy()
    high = policy.module.normalizer.high[schema.ACTIONS].numpy()
    np.testing.assert_allclose(a.actions, low + (normed + 1) / 2 * (high - low), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("num_execute_steps", [16, 5])
def test_chunk_is_executed_open_loop_then_replanned(tiny_ckpt, num_execute_steps):
    policy = SCVCPolicy.from_checkpoint(tiny_ckpt, num_execute_steps=num_execute_steps)
    policy.reset(0)
    obs = observation()
    actions = [policy.act(obs) for _ in range(2 * num_execute_steps + 1)]
    assert policy.num_plans == 3  # at steps 0, n and 2n
    policy.reset(0)
    first = policy.plan(obs)
    np.testing.assert_array_equal(np.stack(actions[:num_execute_steps]), first.actions[:num_execute_steps])
    with pytest.raises(ValueError, match="num_execute_steps must be in"):
        SCVCPolicy.from_checkpoint(tiny_ckpt, num_execute_steps=17)


def test_current_weights_are_the_raw_weights(tiny_ckpt):
    raw = torch.load(tiny_ckpt, weights_only=True)
    ema = SCVCPolicy.from_checkpoint(tiny_ckpt, weights="ema")
    current = SCVCPolicy.from_checkpoint(tiny_ckpt, weights="current")
    name = next(k for k in raw["state_dict"] if k.endswith("patch_out.weight"))
    assert not torch.equal(raw["state_dict"][name], raw[CURRENT_STATE_KEY][name])  # EMA decay 0.5 over 2 steps
    assert torch.equal(ema.module.state_dict()[name], raw["state_dict"][name])
    assert torch.equal(current.module.state_dict()[name], raw[CURRENT_STATE_KEY][name])
    assert current.weights == "current"
    ema.reset(0)
    current.reset(0)
    assert not np.array_equal(ema.plan(observation()).actions, current.plan(observation()).actions)


def test_bad_observations_and_checkpoints_are_explained(tiny_ckpt, tmp_path):
    policy = SCVCPolicy.from_checkpoint(tiny_ckpt)
    obs = observation()
    with pytest.raises(ValueError, match=r"uint8 \(64, 64, 3\).*image_size=64"):
        policy.plan(Observation(np.zeros((32, 32, 3), np.uint8), obs.proprio, obs.language))
    with pytest.raises(ValueError, match=r"proprio must have shape \(8,\)"):
        policy.plan(Observation(obs.scene, np.zeros(7, np.float32), obs.language))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        SCVCPolicy.from_checkpoint(tmp_path / "missing.ckpt")
    with pytest.raises(ValueError, match="weights must be one of"):
        SCVCPolicy.from_checkpoint(tiny_ckpt, weights="swa")


def test_wrist_layout_conditions_on_the_wrist_image():
    from scvc_lightning.denoisers import ReferenceDenoiser
    from scvc_lightning.latents import SpaceToDepthCodec
    from scvc_lightning.module import SCVCModule

    module = SCVCModule(denoiser=ReferenceDenoiser(num_frames=9, frame_channels=192, frame_height=8, frame_width=8,
                                                   patch_size=4, dim=32, depth=1, num_heads=2),
                        block_spec="cosmos_wrist", codec=SpaceToDepthCodec(8), num_sample_steps=2)
    stats = {k: {"min": [-1.0] * n, "max": [1.0] * n} for k, n in
             [(schema.PROPRIO, 8), (schema.PROPRIO_FUTURE, 8), (schema.ACTIONS, 7), (schema.VALUE, 1)]}
    module.set_normalization(stats)
    module.frame_shape = (192, 8, 8)
    with torch.no_grad():  # the zero-initialised output layers would make an untrained net ignore its conditioning
        module.denoiser.network.patch_out.weight.normal_(0.0, 0.05, generator=torch.Generator().manual_seed(0))
        module.denoiser.network.vector_out.normal_(0.0, 0.05, generator=torch.Generator().manual_seed(1))
    policy = SCVCPolicy(module.eval())
    assert policy.needs_wrist
    with pytest.raises(ValueError, match="conditions on the wrist camera"):
        policy.plan(observation())
    obs = observation(wrist=True)
    batch = policy.build_batch(obs)
    assert torch.equal(batch[schema.WRIST_CURRENT][0, 0].permute(1, 2, 0), torch.from_numpy(obs.wrist))
    assert batch[schema.WRIST_FUTURE].shape == (1, 2, 3, IMAGE_SIZE, IMAGE_SIZE)
    policy.reset(0)
    a = policy.plan(obs).actions
    policy.reset(0)
    other_wrist = Observation(obs.scene, obs.proprio, obs.language, wrist=np.zeros_like(obs.wrist))
    assert not np.array_equal(a, policy.plan(other_wrist).actions)


def test_a_checkpoint_with_another_chunk_length_executes_its_own_chunk(tmp_path):
    from scvc_lightning.evaluation.config import EvalConfig, WorkerSettings
    from scvc_lightning.evaluation.robosuite import RobosuiteEvaluator

    ckpt = build_tiny_checkpoint(tmp_path, chunk=8)
    policy = SCVCPolicy.from_checkpoint(ckpt)
    assert policy.chunk_size == 8 and policy.num_execute_steps == 8
    plan = policy.plan(observation())
    assert plan.actions.shape == (8, ACTION_DIM)
    queued = [policy.next_action() for _ in range(8)]
    np.testing.assert_array_equal(np.stack(queued), plan.actions.astype(np.float64))
    assert policy.needs_observation  # replans after its 8 actions, never re-executes rows
    with pytest.raises(ValueError, match=r"chunk_size=16 but the checkpoint was trained on chunks of K=8"):
        SCVCPolicy.from_checkpoint(ckpt, chunk_size=16)
    with pytest.raises(ValueError, match=r"chunk_size=16 but the checkpoint"):
        RobosuiteEvaluator(WorkerSettings(EvalConfig(chunk_size=16), ckpt=str(ckpt)))
    assert EvalConfig().chunk_size is None  # the eval default reads K from the checkpoint
