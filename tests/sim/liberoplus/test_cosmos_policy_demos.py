"""The LIBERO-Cosmos-Policy demonstration layout, written by the benchmark's own environment: read back, proprio
in the release's 9-d layout equal to the benchmark's observables, and pairs rendered with Cosmos Policy's image
convention (upright, rendered larger, JPEG 95, resized), each checked against an independent computation."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from liberoplus_testing import jpeg_bytes as write_jpeg, write_cosmos_policy_demo_file

pytestmark = [pytest.mark.sim, pytest.mark.slow]

TASK = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"  # libero_object
SIZE = 32  # stored image size
SOURCE = 48  # render size of the convention


@pytest.fixture(scope="module")
def cosmos_file(liberoplus_paths, tmp_path_factory) -> Path:
    from scvc_lightning.sim.liberoplus.env import make_liberoplus_env

    env = make_liberoplus_env(TASK, image_size=SOURCE)
    try:
        return write_cosmos_policy_demo_file(tmp_path_factory.mktemp("cosmos") / f"{TASK}_demo.hdf5", env,
                                             num_demos=2, num_steps=12)
    finally:
        env.close()


def decode_jpeg(data) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(np.asarray(data).tobytes())).convert("RGB"))


def test_the_file_reads_back_with_the_releases_proprio(cosmos_file, tmp_path):
    import h5py

    from scvc_lightning.cameras import NOMINAL
    from scvc_lightning.sim.env import AGENTVIEW, render, restore_state, set_agentview
    from scvc_lightning.sim.hdf5_demos import demo_episode, read_demo_file
    from scvc_lightning.sim.liberoplus.env import make_liberoplus_env

    info = read_demo_file(cosmos_file)
    assert (info.layout, info.task, info.num_demos) == ("cosmos_policy", TASK, 2)
    assert info.language == "pick up the alphabet soup and place it in the basket" and info.suite is None
    suite_dir = tmp_path / "libero_object_no_noops"  # the release's folders are named after the suite
    suite_dir.mkdir()
    assert read_demo_file(shutil.copy(cosmos_file, suite_dir)).suite == "libero_object"
    env = make_liberoplus_env(TASK, image_size=SOURCE)
    try:
        episode = demo_episode(env, info, 1, proprio_layout="cosmos_policy")
        with h5py.File(cosmos_file, "r") as f:
            group = f["data/demo_1"]
            assert episode.num_steps == group["states"].shape[0] - 1
            # the benchmark's robot0_gripper_qpos, robot0_eef_pos, robot0_eef_quat, read back from each state
            np.testing.assert_allclose(episode.proprio, group["robot_states"][()], atol=1e-6)
            env.orientation = "upright"
            restore_state(env, episode.states[5])
            set_agentview(env, NOMINAL)
            image = render(env, AGENTVIEW)
            stored = decode_jpeg(group["obs/agentview_rgb_jpeg"][5])
            assert stored.shape == image.shape  # the recorded state re-renders the recorded frame (JPEG 95 of it)
            np.testing.assert_array_equal(stored, decode_jpeg(write_jpeg(image)))
    finally:
        env.close()


def test_pairs_render_with_the_cosmos_policy_convention(cosmos_file, tmp_path):
    """Stored images are upright renders at 48 px, JPEG 95 and resized to 32 px (recomputed here with PIL from
    a render of the recorded state); proprio is the file's robot_states."""
    import h5py
    from PIL import Image

    from scvc_lightning.cameras import NOMINAL
    from scvc_lightning.data.samples import decode_sample
    from scvc_lightning.data.shards import iter_raw_samples, load_index
    from scvc_lightning.sim.env import AGENTVIEW, WRIST, render, restore_state, set_agentview
    from scvc_lightning.sim.liberoplus.env import make_liberoplus_env
    from scvc_lightning.sim.render import load_config, render_dataset

    config = {"seed": 0, "libero_demos": [str(cosmos_file)], "output_dir": str(tmp_path / "shards"),
              "work_dir": str(tmp_path / "work"),
              "render": {"image_size": SIZE, "source_size": SOURCE, "orientation": "upright", "jpeg_quality": 95,
                         "wrist": True, "proprio": "cosmos_policy"},
              "episodes": {"num_train": 1, "num_heldout": 1, "num_rollout": 0},
              "pairs": {"per_episode": 2, "episodes_per_shard": 1}, "cameras": {"carve": "default"}}
    (tmp_path / "render.yaml").write_text(yaml.safe_dump(config))
    render_dataset(load_config(tmp_path / "render.yaml"), workers=1, show_progress=False)
    index = load_index(tmp_path / "shards")
    assert index.num_samples("train") == 2 and index.num_samples("heldout") == 2
    stored = json.loads((tmp_path / "shards" / "render_config.json").read_text())
    assert stored["render"]["source_size"] == SOURCE and stored["render"]["proprio"] == "cosmos_policy"
    sample = decode_sample(next(iter_raw_samples(index.path(index.entries("train")[0]))))
    t = sample["meta"]["timestep"]
    with h5py.File(cosmos_file, "r") as f:
        np.testing.assert_allclose(sample["proprio"], f["data/demo_0/robot_states"][t], atol=1e-6)
    env = make_liberoplus_env(TASK, image_size=SOURCE)
    try:
        from scvc_lightning.sim.hdf5_demos import load_demo, read_demo_file

        states, _, _ = load_demo(read_demo_file(cosmos_file), 0)
        env.orientation = "upright"
        restore_state(env, states[t])
        set_agentview(env, NOMINAL)
        for camera, member in ((AGENTVIEW, "nominal_current"), (WRIST, "wrist_current")):
            buffer = io.BytesIO()
            Image.fromarray(render(env, camera)).save(buffer, format="JPEG", quality=95)
            expected = np.asarray(Image.open(buffer).convert("RGB").resize((SIZE, SIZE), Image.BICUBIC))
            assert sample[member].shape == (SIZE, SIZE, 3)
            np.testing.assert_array_equal(sample[member], expected)
    finally:
        env.close()
