"""Which demonstration layout a file is in, read from its members alone (no simulator): LIBERO's, the
LIBERO-Cosmos-Policy one, or neither (refused, naming both)."""

from __future__ import annotations

import numpy as np
import pytest
from scvc_testing import require_extra

from scvc_lightning.sim.hdf5_demos import DemoFileError, read_demo_file, task_of_file_name

TASK = "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it"  # a libero_10 name, scene prefix and all


def write(path, cosmos: bool = True):
    h5py = require_extra("h5py", "liberoplus")
    with h5py.File(path, "w") as f:
        demo = f.create_group("data").create_group("demo_0")
        demo.create_dataset("states", data=np.zeros((3, 5)))
        demo.create_dataset("actions", data=np.zeros((3, 7)))
        if cosmos:
            demo.create_dataset("robot_states", data=np.zeros((3, 9)))
            obs = demo.create_group("obs")
            vlen = h5py.vlen_dtype(np.dtype("uint8"))
            for name in ("agentview_rgb_jpeg", "eye_in_hand_rgb_jpeg"):
                frames = obs.create_dataset(name, (3,), dtype=vlen)
                for t in range(3):
                    frames[t] = np.zeros(4 + t, np.uint8)
    return path


def test_the_cosmos_policy_layout_is_named_by_its_file(tmp_path):
    suite = tmp_path / "libero_10_no_noops"
    suite.mkdir()
    info = read_demo_file(write(suite / f"{TASK}_demo.hdf5"))
    assert (info.layout, info.task, info.suite) == ("cosmos_policy", TASK, "libero_10")
    assert info.language == "turn on the stove and put the moka pot on it"  # the release's rule: the scene dropped
    with pytest.raises(DemoFileError, match="named <task>_demo.hdf5"):
        read_demo_file(write(tmp_path / f"{TASK}.hdf5"))
    assert task_of_file_name(suite / f"{TASK}_demo.hdf5") == TASK


def test_a_file_in_neither_layout_is_refused_naming_both(tmp_path):
    with pytest.raises(DemoFileError, match="bddl_file_name.*LIBERO-Cosmos-Policy layout either"):
        read_demo_file(write(tmp_path / f"{TASK}_demo.hdf5", cosmos=False))
