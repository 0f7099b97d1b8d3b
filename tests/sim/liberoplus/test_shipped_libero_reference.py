"""The shipped LIBERO reference (``checkpoints/libero_reference.ckpt``): what it holds, its provenance, that it
refuses instructions it was not trained on, that the LIBERO grid adopts it, and that it still solves real LIBERO
scenes closed loop through the benchmark's own build.

The policy's measured success is in ``checkpoints/libero_reference.json`` (the six base tasks of
``configs/libero/demos.yaml``, every official initial state); the closed-loop test runs the first ``NUM_STATES``
initial states of each task, whose outcomes are recorded there too, and fails below ``FLOOR`` successes (an
untrained policy solves none).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import yaml

from scvc_lightning.checkpoints import INFERENCE_KEY, TrainedOn
from scvc_lightning.runs import sha256_file
from scvc_lightning.stats import wilson_interval

REPO = Path(__file__).resolve().parents[3]
CKPT = REPO / "checkpoints" / "libero_reference.ckpt"
PROVENANCE = REPO / "checkpoints" / "libero_reference.json"
MAX_BYTES = 12 * 1024 * 1024
NUM_STATES, FLOOR = 2, 2
INSTRUCTIONS = {
    "pick_up_the_chocolate_pudding_and_place_it_in_the_basket",
    "pick_up_the_ketchup_and_place_it_in_the_basket",
    "pick_up_the_tomato_sauce_and_place_it_in_the_basket",
    "pick_up_the_milk_and_place_it_in_the_basket",
    "pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate",
    "pick_up_the_black_bowl_on_the_ramekin_and_place_it_on_the_plate",
}


def test_an_inference_checkpoint_of_the_six_base_tasks_with_its_provenance():
    assert CKPT.stat().st_size <= MAX_BYTES
    checkpoint = torch.load(CKPT, map_location="cpu", weights_only=True)
    assert "optimizer_states" not in checkpoint and "loops" not in checkpoint
    trained = TrainedOn.from_dict(checkpoint["scvc"]["trained_on"])
    assert trained.benchmark == "libero" and set(trained.tasks) == INSTRUCTIONS
    assert all(trained.tasks[task] == (task.replace("_", " "),) for task in INSTRUCTIONS)
    assert trained.image_size == (64, 64)
    assert checkpoint[INFERENCE_KEY]["weights"] == "ema"
    instructions = checkpoint["hyper_parameters"]["denoiser"]["init_args"]["instructions"]
    assert sorted(instructions) == sorted(t.replace("_", " ") for t in INSTRUCTIONS)
    provenance = json.loads(PROVENANCE.read_text())
    assert provenance["sha256"] == sha256_file(CKPT) and provenance["size_bytes"] == CKPT.stat().st_size
    assert "--config configs/libero/reference.yaml" in provenance["training"]["command"]
    assert len(provenance["shards"]["index_sha256"]) == 64
    assert provenance["evaluations"], "the measured success belongs in the provenance"
    for evaluation in provenance["evaluations"]:
        low, high = wilson_interval(evaluation["successes"], evaluation["trials"])
        assert (evaluation["low"], evaluation["high"]) == pytest.approx((low, high))
        assert evaluation["settings"]["base_tasks"] and evaluation["settings"]["weights"] == "ema"


def test_it_refuses_an_instruction_it_was_not_trained_on():
    from scvc_lightning.denoisers.reference import UnknownInstructionError
    from scvc_lightning.module import SCVCModule

    module = SCVCModule.load_for_inference(str(CKPT))
    module.denoiser.check_instructions({"pick up the milk and place it in the basket"})
    with pytest.raises(UnknownInstructionError, match="pick up the butter and place it in the basket"):
        module.denoiser.check_instructions({"pick up the butter and place it in the basket"})


def test_the_libero_grid_adopts_it():
    grid = REPO / "configs" / "experiment" / "grid_libero.yaml"
    reference = yaml.safe_load(grid.read_text())["reference"]["init"]
    assert (grid.parent / reference).resolve() == CKPT.resolve()


@pytest.mark.sim
@pytest.mark.slow
def test_the_shipped_policy_still_solves_libero_scenes(liberoplus_paths, tmp_path):
    from scvc_lightning.cli import main
    from scvc_lightning.evaluation.records import read_records

    out = tmp_path / "eval"
    assert main(["eval", "--config", str(REPO / "configs" / "libero" / "eval_nominal.yaml"), "--trials",
                 str(NUM_STATES), "--ckpt", str(CKPT), "--out", str(out), "--no-progress"]) == 0
    records = read_records(out / "episodes.jsonl")
    assert len(records) == NUM_STATES * len(INSTRUCTIONS)
    successes = sum(r.success for r in records)
    assert successes >= FLOOR, f"the shipped LIBERO policy solved {successes} of {len(records)} episodes"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["settings"]["trained_on"]["benchmark"] == "libero"
