"""End to end on the real benchmark: a LIBERO-layout HDF5 written from a LIBERO-Plus env -> same-state pairs under
carved cameras (9-frame wrist layout) -> a few `scvc fit` steps -> `scvc eval` on two official tasks (plain, and
as a two-part job array plus merge) -> `scvc compare`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from liberoplus_testing import DEMO_TASK, write_libero_demo_file

from scvc_lightning.cli import main

pytestmark = [pytest.mark.sim, pytest.mark.slow]

IMAGE_SIZE = 64  # the reference denoiser's default frame size
EVAL_TASKS = [f"{DEMO_TASK}_view_0_0_100_10_6_initstate_0", DEMO_TASK]  # one camera task and its base task


@pytest.fixture(scope="module")
def demo_file(liberoplus_paths, tmp_path_factory) -> Path:
    from scvc_lightning.sim.liberoplus.env import make_liberoplus_env

    env = make_liberoplus_env(DEMO_TASK, image_size=IMAGE_SIZE)
    try:
        return write_libero_demo_file(tmp_path_factory.mktemp("demos") / f"{DEMO_TASK}_demo.hdf5", env)
    finally:
        env.close()


def test_demo_file_reads_back_and_restored_states_rerender_the_recorded_frames(demo_file):
    import h5py

    from scvc_lightning.cameras import NOMINAL
    from scvc_lightning.sim.env import AGENTVIEW, WRIST, render, restore_state, set_agentview
    from scvc_lightning.sim.hdf5_demos import demo_episode, read_demo_file
    from scvc_lightning.sim.liberoplus.env import make_liberoplus_env

    info = read_demo_file(demo_file)
    assert (info.task, info.suite, info.num_demos) == (DEMO_TASK, "libero_goal", 3)
    env = make_liberoplus_env(DEMO_TASK, image_size=IMAGE_SIZE)
    try:
        episode = demo_episode(env, info, 1)
        with h5py.File(demo_file, "r") as f:
            group = f["data/demo_1"]
            assert episode.num_steps == group["states"].shape[0] - 1
            np.testing.assert_allclose(episode.proprio[:, :3], group["obs/ee_pos"][:], atol=1e-6)
            np.testing.assert_allclose(episode.proprio[:, 6:], group["obs/gripper_states"][:], atol=1e-6)
            for t in (0, 11, episode.num_steps):
                restore_state(env, episode.states[t])
                set_agentview(env, NOMINAL)  # the pair renderer's nominal camera is the benchmark's
                np.testing.assert_array_equal(render(env, AGENTVIEW), group["obs/agentview_rgb"][t][::-1, ::-1])
                np.testing.assert_array_equal(render(env, WRIST), group["obs/eye_in_hand_rgb"][t][::-1, ::-1])
    finally:
        env.close()


def test_pairs_fit_eval_merge_compare(demo_file, tmp_path):
    from scvc_lightning.data.shards import load_index
    from scvc_lightning.evaluation.records import read_records

    # ---- pairs from the demonstrations, 9-frame wrist layout -------------------------------------------------------
    render_config = tmp_path / "render.yaml"
    render_config.write_text(yaml.safe_dump({
        "seed": 0, "libero_demos": [str(demo_file)], "output_dir": str(tmp_path / "shards"),
        "work_dir": str(tmp_path / "work"), "render": {"image_size": IMAGE_SIZE, "wrist": True},
        "episodes": {"num_train": 2, "num_heldout": 1, "num_rollout": 0},
        "pairs": {"per_episode": 4, "episodes_per_shard": 1}, "cameras": {"carve": "default"}}))
    assert main(["render", "--config", str(render_config), "--no-progress"]) == 0
    index = load_index(tmp_path / "shards")
    assert sorted(e["name"] for e in index.entries()) == sorted(
        [f"{DEMO_TASK}-train-0000.tar", f"{DEMO_TASK}-train-0001.tar", f"{DEMO_TASK}-heldout-0000.tar"])
    assert main(["render", "--config", str(render_config), "--no-progress"]) == 0  # resumed: nothing to redo
    assert main(["protocol", "check", str(tmp_path / "shards")]) == 0

    # ---- a few fit steps of the wrist-enabled layout -----------------------------------------------------------------
    fit = tmp_path / "fit.yaml"
    fit.write_text(yaml.safe_dump({
        "seed_everything": 0,
        "trainer": {"accelerator": "cpu", "devices": 1, "max_steps": 3, "logger": False, "limit_val_batches": 0,
                    "enable_progress_bar": False, "enable_model_summary": False, "default_root_dir": str(tmp_path),
                    "callbacks": [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                                   "init_args": {"dirpath": str(tmp_path / "ckpt"), "filename": "last"}}]},
        "model": {"block_spec": "cosmos_wrist", "num_sample_steps": 2,
                  "optimizer": {"class_path": "torch.optim.AdamW", "init_args": {"lr": 0.01}}},
        "data": {"shards": str(tmp_path / "shards"), "batch_size": 4, "num_workers": 0, "shuffle_buffer": 0,
                 "include_wrist": True}}))
    assert main(["fit", "--config", str(fit)]) == 0
    ckpt = tmp_path / "ckpt" / "last.ckpt"
    assert ckpt.is_file()

    # ---- the benchmark: two official tasks, one trial each; then the same as a 2-part job array -----------------------
    config = Path(__file__).resolve().parents[3] / "configs" / "eval_liberoplus.yaml"
    args = ["eval", "--config", str(config), "--ckpt", str(ckpt), "--tasks", *EVAL_TASKS, "--max-steps", "20",
            "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "a"), "--videos", "1"]) == 0
    records = read_records(tmp_path / "a" / "episodes.jsonl")
    assert sorted(r.task_id for r in records) == [f"{DEMO_TASK}_view_0_0_100_0_0", f"{DEMO_TASK}_view_0_0_100_10_6"]
    assert {r.bucket for r in records} == {"nominal", "c3_endpoint/extrap"}
    assert all(r.extras["init_state"] == 0 and r.extras["num_plans"] >= 1 for r in records)
    assert list((tmp_path / "a" / "videos").glob("*.gif"))
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["num_episodes"] == 2
    assert main([*args, "--out", str(tmp_path / "a")]) == 0  # resumed: nothing left to run
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["settings"]["num_run_now"] == 0

    for part in (0, 1):
        assert main([*args, "--out", str(tmp_path / "b"), "--shard-index", str(part), "--num-shards", "2"]) == 0
    assert main([*args, "--out", str(tmp_path / "b"), "--merge", "--num-shards", "2"]) == 0
    as_set = lambda p: {json.dumps(r.to_dict(), sort_keys=True) for r in read_records(p / "episodes.jsonl")}  # noqa
    assert as_set(tmp_path / "b") == as_set(tmp_path / "a")  # an episode depends on its cell alone
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "cmp")]) == 0
    assert (tmp_path / "cmp" / "table.md").is_file()


def test_merge_refuses_missing_parts_and_bad_names(tmp_path, liberoplus_paths):
    from scvc_lightning.evaluation.config import EvalConfigError
    from scvc_lightning.evaluation.driver import merge
    from scvc_lightning.evaluation.liberoplus import LiberoEvalConfig, plan_cells
    from scvc_lightning.sim.liberoplus.tasks import UnknownTaskError

    ckpt = tmp_path / "x.ckpt"
    ckpt.write_bytes(b"not a checkpoint: merge only hashes it")
    config = LiberoEvalConfig(tasks=EVAL_TASKS)
    with pytest.raises(EvalConfigError, match="part-0000-of-0002: not run yet"):
        merge(config, ckpt, tmp_path / "out", 2)
    with pytest.raises(UnknownTaskError, match="closest official names"):
        plan_cells(LiberoEvalConfig(tasks=["put_the_bowl_on_top_of_the_cabinet_view_1_0_100_0_0_initstate_0"]))
    cells = plan_cells(LiberoEvalConfig(buckets="all"))
    assert len({c.name for c in cells}) == 1599 + 40
