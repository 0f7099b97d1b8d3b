"""The experiment engine on Cosmos3 with native action tokens: configs/experiment/grid_smoke_cosmos3.yaml (the
shipped shards adopted, a single-view reference, lambda 0 and 2 x 3 seeds of 2 steps from it, one evaluation each,
the report), every job body run in this process in plan order as the executor's processes run them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from scvc_lightning.blocks import BlockSpec
from scvc_lightning.experiment import load_experiment, plan
from scvc_lightning.experiment.bodies import run_body
from scvc_lightning.jobs import describe

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "configs" / "experiment" / "grid_smoke_cosmos3.yaml"

pytestmark = [pytest.mark.sim, pytest.mark.slow, pytest.mark.usefixtures("cosmos_extra")]


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    config = load_experiment(CONFIG)
    jobs = plan(config)
    out = tmp_path_factory.mktemp("grid_cosmos3")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for job in jobs:
            run_body(job, out)
    finally:
        torch.set_num_threads(threads)
    return jobs, out


def test_every_job_runs_and_a_rerun_has_nothing_left(grid):
    jobs, out = grid
    assert sorted({j.kind for j in jobs}) == ["adopt_shards", "eval", "fit", "report"]
    assert sum(j.kind == "fit" for j in jobs) == 7 and sum(j.kind == "eval" for j in jobs) == 6
    summary = describe(jobs, out)
    assert all(c["done"] == sum(c.values()) for c in summary.counts.values()), summary.counts


def test_every_fit_is_cosmos3_on_the_blocks_and_its_guard_reads_the_video_block(grid):
    _, out = grid
    results = json.loads((out / "results.json").read_text())
    for lam in (0, 2):
        for seed in (0, 1, 2):
            run = f"fit/cosmos3/lambda{lam}/seed{seed}"
            ckpt = torch.load(out / run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
            assert ckpt["scvc"]["block_spec"] == BlockSpec.cosmos3_policy().to_dict()
            assert ckpt["hyper_parameters"]["denoiser"]["class_path"].endswith("Cosmos3Denoiser")
            assert ckpt["hyper_parameters"]["lambda_cv"] == float(lam)
            guard = results["guard"][run]
            assert 0 < guard["guard/covariant_ratio"] < 10 and "guard/invariant_disagreement/action" in guard
            assert guard["guard/reference"] == pytest.approx(1 / (1 + 4 * lam))
    assert results["buckets"] == ["c2_azimuth/extrap"] and (out / "report.md").is_file()
