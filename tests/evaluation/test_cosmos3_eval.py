"""`scvc eval` closed loop on a Cosmos3 checkpoint (native action tokens, configs/cosmos3/tiny.yaml fitted 2 steps on
the shipped shards): robosuite Lift under the nominal and a held-out camera, and one official LIBERO-Plus task. The
policy samples the packed blocks and executes the action block as the chunk."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from cosmos3_testing import fit_tiny_cosmos3
from liberoplus_data import TASK_CLASSIFICATION as TASK_JSON

from scvc_lightning.cli import main
from scvc_lightning.evaluation.records import read_records

REPO = Path(__file__).resolve().parents[2]
LIBERO_TASK = "put_the_bowl_on_top_of_the_cabinet"  # libero_goal, the base task of the LIBERO-Plus tests
MAX_STEPS = 20

pytestmark = [pytest.mark.sim, pytest.mark.slow, pytest.mark.usefixtures("cosmos_extra")]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    _, path = fit_tiny_cosmos3(tmp_path_factory.mktemp("cosmos3_eval_ckpt"))
    return path


def test_lift_closed_loop_under_two_cameras(ckpt, tmp_path):
    out = tmp_path / "lift"
    args = ["eval", "--config", str(REPO / "configs" / "eval.yaml"), "--ckpt", str(ckpt), "--out", str(out),
            "--official-tasks", str(TASK_JSON), "--buckets", "nominal", "c2_azimuth/extrap", "--tuples-per-bucket",
            "1", "--trials", "1", "--max-steps", str(MAX_STEPS), "--num-execute-steps", "8", "--no-progress"]
    assert main(args) == 0
    records = read_records(out / "episodes.jsonl")
    assert sorted(r.bucket for r in records) == ["c2_azimuth/extrap", "nominal"]
    for r in records:
        assert 1 <= r.steps <= MAX_STEPS and r.extras["num_plans"] == -(-r.steps // 8)  # replanned every 8 actions
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_episodes"] == 2
    assert main(args) == 0  # resumed: nothing left
    assert json.loads((out / "summary.json").read_text())["settings"]["num_run_now"] == 0


def test_a_liberoplus_task_closed_loop(ckpt, tmp_path):
    pytest.importorskip("liberoplus", reason="the liberoplus extra")
    from scvc_testing import missing_extra

    from scvc_lightning.sim.liberoplus.installation import LiberoPlusMissingError, ensure_liberoplus

    try:
        ensure_liberoplus()
    except LiberoPlusMissingError as exc:
        missing_extra("liberoplus", str(exc))
    out = tmp_path / "libero"
    args = ["eval", "--config", str(REPO / "configs" / "eval_liberoplus.yaml"), "--ckpt", str(ckpt), "--out",
            str(out), "--tasks", LIBERO_TASK, "--max-steps", str(MAX_STEPS), "--allow-mismatch", "--no-progress"]
    assert main(args) == 0  # trained on Lift's scenes: run anyway (--allow-mismatch)
    (record,) = read_records(out / "episodes.jsonl")
    assert record.task_id == f"{LIBERO_TASK}_view_0_0_100_0_0" and record.bucket == "nominal"
    assert 1 <= record.steps <= MAX_STEPS and record.extras["num_plans"] >= 1
