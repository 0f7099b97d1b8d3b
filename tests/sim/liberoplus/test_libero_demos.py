"""Scripted LIBERO demonstrations: the expert against the benchmark's own success predicate, LIBERO's file format,
a replay in the benchmark's own environment, resuming, and pairs rendered from the file (long task names)."""

from __future__ import annotations

import json
import tarfile
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.sim, pytest.mark.slow]

OBJECT_TASK = "pick_up_the_tomato_sauce_and_place_it_in_the_basket"
SPATIAL_TASK = "pick_up_the_black_bowl_on_the_ramekin_and_place_it_on_the_plate"  # 64 characters: long keys


def test_the_expert_solves_official_initial_states_after_releasing(liberoplus_paths):
    """From the benchmark's initial states 0 and 1 of a libero_object and a libero_spatial task; the success
    predicate of "in the basket" already holds while the object is held, so it is read after the release."""
    from scvc_lightning.sim.liberoplus.demos import measure_expert

    assert measure_expert(OBJECT_TASK, 2) == [True, True]
    assert measure_expert(SPATIAL_TASK, 2) == [True, True]


def test_demos_in_liberos_format_replay_in_the_benchmarks_env_and_resume(liberoplus_paths, tmp_path):
    import h5py
    from liberoplus.liberoplus.envs import OffScreenRenderEnv

    from scvc_lightning.sim.hdf5_demos import apply_fixture_poses, fixture_poses, read_demo_file
    from scvc_lightning.sim.liberoplus.demos import DemoSpec, write_demo_file

    out = tmp_path / "libero_spatial" / f"{SPATIAL_TASK}_demo.hdf5"
    summary = write_demo_file(DemoSpec(SPATIAL_TASK, num_demos=2, seed=3), out, tmp_path / "work")
    assert summary["num_demos"] == 2 and summary["recorded_now"] == 2
    demo_file = read_demo_file(out)
    assert demo_file.task == SPATIAL_TASK and demo_file.suite == "libero_spatial"
    assert demo_file.language == "pick up the black bowl on the ramekin and place it on the plate"
    with h5py.File(out, "r") as f:
        data = f["data"]
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_kwargs"]["controller"] == "OSC_POSE" and data.attrs["bddl_file_content"]
        demo = data["demo_0"]
        assert set(demo) >= {"states", "actions", "intended_actions", "rewards", "dones", "obs"}
        assert demo["states"].shape[0] == demo["actions"].shape[0] == demo.attrs["num_samples"]
        np.testing.assert_array_equal(demo.attrs["init_state"], demo["states"][0])
        # DART: the labels are the expert's own actions; the robot executed them with noise
        assert np.abs(demo["actions"][()] - demo["intended_actions"][()]).max() > 0.01
        replays = []
        bddl = liberoplus_paths.bddl_files / "libero_spatial" / f"{SPATIAL_TASK}.bddl"
        env = OffScreenRenderEnv(bddl_file_name=str(bddl), use_camera_obs=False, camera_heights=64,
                                 camera_widths=64)
        try:
            env.seed(0)
            for name in ("demo_0", "demo_1"):  # the benchmark's env, the recorded scene and init state
                demo = data[name]
                env.reset()
                apply_fixture_poses(env, fixture_poses(demo.attrs["model_file"]))
                env.set_init_state(demo.attrs["init_state"])
                for action in demo["actions"]:
                    env.step(action)
                replays.append(bool(env.check_success()))
        finally:
            context = env.sim._render_context_offscreen
            context.con.free()
            context.gl_ctx.free()
            env.close()
    assert replays == [True, True]
    before = out.read_bytes()
    out.unlink()
    again = write_demo_file(DemoSpec(SPATIAL_TASK, num_demos=2, seed=3), out, tmp_path / "work")
    assert again["recorded_now"] == 0 and out.read_bytes() == before  # resumed from the saved demos


def test_pairs_render_from_the_demo_file_with_long_names(liberoplus_paths, tmp_path):
    """The existing HDF5 pair path renders the experts' file unchanged; member names of a libero_spatial task
    exceed the 100 characters of ustar, so the shards carry pax headers; a rollout row comes from the expert."""
    import yaml

    from scvc_lightning.data.shards import iter_raw_samples, load_index
    from scvc_lightning.protocol import CarveSpec
    from scvc_lightning.protocol.leak import assert_no_leak, read_shard_rows
    from scvc_lightning.sim.liberoplus.demos import DemoSpec, write_demo_file
    from scvc_lightning.sim.render import load_config, render_dataset

    repo = Path(__file__).resolve().parents[3]
    demos = tmp_path / f"{SPATIAL_TASK}_demo.hdf5"
    write_demo_file(DemoSpec(SPATIAL_TASK, num_demos=2, seed=5), demos, tmp_path / "work")
    config = {"seed": 0, "libero_demos": [str(demos)], "output_dir": str(tmp_path / "shards"),
              "work_dir": str(tmp_path / "render_work"), "render": {"image_size": 32},
              "episodes": {"num_train": 1, "num_heldout": 1, "num_rollout": 1, "max_steps": 300},
              "pairs": {"per_episode": 3, "rollout_per_episode": 2, "episodes_per_shard": 1},
              "cameras": {"carve": str(repo / "configs" / "protocol" / "carve.yaml")}}
    (tmp_path / "render.yaml").write_text(yaml.safe_dump(config))
    render_dataset(load_config(tmp_path / "render.yaml"), workers=1)
    index = load_index(tmp_path / "shards")
    assert index.num_samples("train") == 3 + 2 and index.num_samples("heldout") == 3
    samples = [s for entry in index.entries("train") for s in iter_raw_samples(index.path(entry))]
    with tarfile.open(index.path(index.entries("train")[0])) as tar:
        assert max(len(name) for name in tar.getnames()) > 100  # beyond ustar's name field
    assert all(s["__key__"].startswith(SPATIAL_TASK) for s in samples)
    kinds = [json.loads(s["meta.json"])["kind"] for s in samples]
    assert kinds.count("rollout") == 2 and kinds.count("demo") == 3
    assert_no_leak(CarveSpec.default(), read_shard_rows(tmp_path / "shards"))


def test_scvc_demos_records_measures_and_refuses_bad_configs(liberoplus_paths, tmp_path):
    """The installed command: one demo of one task into LIBERO's layout, the expert on one official state (the
    table and expert_success.json), and a config key it does not know named."""
    import shutil
    import subprocess

    import yaml

    scvc = shutil.which("scvc")
    assert scvc, "the scvc entry point is not installed (pip install -e .)"
    config = tmp_path / "demos.yaml"
    config.write_text(yaml.safe_dump({"out": str(tmp_path / "demos"), "work": str(tmp_path / "work"),
                                      "num_demos": 1, "measure_states": 1, "tasks": [OBJECT_TASK]}))
    run = subprocess.run([scvc, "demos", "--config", str(config), "--no-progress"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert (tmp_path / "demos" / "libero_object" / f"{OBJECT_TASK}_demo.hdf5").is_file()
    assert json.loads(run.stdout)[0]["num_demos"] == 1
    run = subprocess.run([scvc, "demos", "--config", str(config), "--measure"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert f"| {OBJECT_TASK} | 1/1 |" in run.stdout
    assert json.loads((tmp_path / "demos" / "expert_success.json").read_text())[0]["successes"] == 1
    config.write_text(yaml.safe_dump({"tasks": [OBJECT_TASK], "num_demo": 3}))
    run = subprocess.run([scvc, "demos", "--config", str(config)], capture_output=True, text=True)
    assert run.returncode == 2 and "unknown key(s) ['num_demo']" in run.stderr
