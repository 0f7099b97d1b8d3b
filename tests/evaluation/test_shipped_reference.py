"""The shipped reference policy (``checkpoints/lift_reference.ckpt``): what it holds, its provenance, and that it
still drives Lift to success closed loop.

The closed-loop test is the regression test of the whole policy path: codec, denoiser, sampler, normalisation,
the env and the lean step. The policy succeeded in 42 of the 50 episodes of ``configs/lift/eval_nominal.yaml``
(16 of the first 20) and 82 of 100 fresh ones (``checkpoints/lift_reference.json``); a policy that lost its
skill (an untrained one solves 0 to 1 of 50) falls far below the floor.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from scvc_lightning.checkpoints import INFERENCE_KEY, TrainedOn
from scvc_lightning.runs import sha256_file
from scvc_lightning.stats import wilson_interval

REPO = Path(__file__).resolve().parents[2]
CKPT = REPO / "checkpoints" / "lift_reference.ckpt"
PROVENANCE = REPO / "checkpoints" / "lift_reference.json"
MAX_BYTES = 12 * 1024 * 1024
NUM_EPISODES, FLOOR = 20, 12


def test_an_inference_checkpoint_with_its_provenance():
    assert CKPT.stat().st_size <= MAX_BYTES
    checkpoint = torch.load(CKPT, map_location="cpu", weights_only=True)
    assert "optimizer_states" not in checkpoint and "current_model_state" not in checkpoint
    assert "loops" not in checkpoint and "callbacks" not in checkpoint
    assert {"state_dict", "hyper_parameters", "scvc"} <= set(checkpoint)
    scvc = checkpoint["scvc"]
    assert [f["name"] for f in scvc["block_spec"]["frames"]][:3] == ["blank", "proprio", "scene"]
    assert set(scvc["normalization"]) == {"proprio", "proprio_future", "actions", "value"}
    trained = TrainedOn.from_dict(scvc["trained_on"])
    assert trained.benchmark == "robosuite" and trained.tasks == {"Lift": ("lift the red cube",)}
    assert trained.image_size == (64, 64)
    record = checkpoint[INFERENCE_KEY]
    assert record["weights"] == "ema" and record["source"]["global_step"] == 7000
    provenance = json.loads(PROVENANCE.read_text())
    assert provenance["sha256"] == sha256_file(CKPT) and provenance["size_bytes"] == CKPT.stat().st_size
    assert provenance["training"]["command"].endswith("--config configs/lift/reference.yaml "
                                                      "--trainer.enable_progress_bar false")
    assert len(provenance["training"]["commit"]) == 40 and len(provenance["shards"]["index_sha256"]) == 64
    assert provenance["evaluations"], "the measured success belongs in the provenance"
    for evaluation in provenance["evaluations"]:
        low, high = wilson_interval(evaluation["successes"], evaluation["trials"])
        assert (evaluation["low"], evaluation["high"]) == pytest.approx((low, high))
        assert evaluation["rate"] == evaluation["successes"] / evaluation["trials"]


def test_it_loads_as_any_checkpoint_does():
    from scvc_lightning.evaluation.policy import CheckpointError, SCVCPolicy
    from scvc_lightning.module import SCVCModule

    module = SCVCModule.load_for_inference(str(CKPT))
    state = torch.load(CKPT, map_location="cpu", weights_only=True)["state_dict"]
    name = next(k for k in state if k.endswith("patch_in.weight"))
    assert torch.equal(module.state_dict()[name], state[name]) and not module.training
    policy = SCVCPolicy.from_checkpoint(CKPT)  # no "did not use EMA" warning: its record names the weights
    assert policy.weights == "ema" and policy.image_size == (64, 64)
    with pytest.raises(CheckpointError, match="inference checkpoint holding only its ema weights"):
        SCVCPolicy.from_checkpoint(CKPT, weights="current")


def test_init_weights_and_the_lift_grid_take_it():
    import yaml

    from scvc_lightning.cli import lightning_cli

    cli = lightning_cli(["--config", str(REPO / "configs" / "method.yaml"), "--model.init_weights", str(CKPT),
                         "--data.shards", str(REPO / "shards")], run=False)
    state = torch.load(CKPT, map_location="cpu", weights_only=True)["state_dict"]
    own = cli.model.state_dict()
    assert all(torch.equal(own[k], v) for k, v in state.items())
    assert cli.model.trained_on == TrainedOn.from_dict(torch.load(CKPT, weights_only=True)["scvc"]["trained_on"])
    grid = REPO / "configs" / "experiment" / "grid_lift.yaml"
    reference = yaml.safe_load(grid.read_text())["reference"]["init"]
    assert (grid.parent / reference).resolve() == CKPT.resolve()


@pytest.mark.sim
@pytest.mark.slow
def test_the_shipped_policy_still_solves_lift(tmp_path):
    from scvc_lightning.evaluation.config import EvalConfig
    from scvc_lightning.evaluation.driver import evaluate

    config = EvalConfig.from_yaml(REPO / "configs" / "lift" / "eval_nominal.yaml")
    config.trials = NUM_EPISODES
    summary = evaluate(config, CKPT, tmp_path / "eval", show_progress=False)
    successes = summary["buckets"]["nominal"]["successes"]
    assert summary["num_episodes"] == NUM_EPISODES and config.batch_size > 1  # lock-step batches, lean step
    assert successes >= FLOOR, f"the shipped policy solved {successes} of {NUM_EPISODES} Lift episodes"
    assert summary["settings"]["trained_on"]["tasks"] == {"Lift": ["lift the red cube"]}
    assert summary["settings"]["fit_problems"] == []
