"""The leak guard: clean manifests pass, a single planted held-out value fails with its row named."""

from __future__ import annotations

import io
import json
import tarfile

import numpy as np
import pytest

from scvc_lightning.data.samples import encode_sample
from scvc_lightning.data.shards import update_index, write_shard_atomic
from scvc_lightning.protocol import (LeakError, ManifestError, assert_no_leak, check_rows, read_rows, scan_rows,
                                     sample_heldout_cameras, sample_training_cameras)

NOMINAL = [0.0, 0.0, 100.0, 0.0, 0.0]


def _row(key, camera, split="train"):
    return {"key": key, "split": split, "camera_nominal": NOMINAL,
            "camera_perturbed": None if camera is None else list(camera)}


@pytest.fixture(scope="module")
def clean_rows(carve):
    train = [_row(f"p{i}", c.as_list()) for i, c in enumerate(sample_training_cameras(carve, 400, seed=0))]
    rollout = [_row(f"r{i}", None) for i in range(5)]
    heldout = [_row(f"h{i}", c.as_list(), "heldout") for i, c in enumerate(sample_heldout_cameras(carve, 50, 0))]
    return train + rollout + heldout


def test_clean_manifest_passes_and_counts_rollouts(carve, clean_rows):
    report = assert_no_leak(carve, clean_rows)
    assert report.ok and check_rows(carve, clean_rows) == []
    assert (report.num_rows, report.num_train, report.num_train_rollout, report.num_heldout) == (455, 405, 5, 50)


@pytest.mark.parametrize("camera, field, region", [
    ([25, 0, 100, 0, 0], "azimuth", "interp"),
    ([20.000001, 0, 100, 0, 0], "azimuth", "interp"),
    ([-63, 0, 100, 0, 0], "azimuth", "extrap"),
    ([335, 0, 100, 0, 0], "azimuth", "interp"),
    ([80, 0, 100, 0, 0], "azimuth", "outside_train"),
    ([0, 15, 100, 0, 0], "elevation", "extrap"),
    ([0, 0, 129, 0, 0], "scale", "interp"),
    ([0, 0, 176, 0, 0], "scale", "extrap"),
    ([0, 0, 100, 3, 4], "endpoint_pitch", "interp"),
    ([0, 0, 100, -10, 3], "endpoint_yaw", "extrap"),
    ([0, 0, 100, 2, 0], "endpoint_yaw", "pm2"),
    ([0, 0, 100, 9, 0], "endpoint_yaw", "outside_train"),
])
def test_one_planted_heldout_row_is_caught(carve, clean_rows, camera, field, region):
    rows = clean_rows[:200] + [_row("planted", camera)] + clean_rows[200:]
    violations = check_rows(carve, rows)
    assert [(v.key, v.column, v.field, v.region) for v in violations] == [("planted", "camera_perturbed", field,
                                                                           region)]
    with pytest.raises(LeakError, match=rf"planted: camera_perturbed\.{field} = .* \(axis \w+, region {region}\)"):
        assert_no_leak(carve, rows)


@pytest.mark.parametrize("camera", [[20, 0, 100, 0, 0], [30, 8, 128, 0, 0], [-62, 0, 142, 0, 0],
                                    [0, 0, 175, -7, 5], [340, 0, 100, 0, 0]])
def test_trained_edges_pass(carve, camera):
    assert check_rows(carve, [_row("edge", camera)]) == []


def test_heldout_rows_may_carry_heldout_cameras_and_nominal_cameras_are_checked(carve):
    assert check_rows(carve, [_row("h", [25, 15, 190, 4, 8], "heldout")]) == []
    row = {"key": "n", "split": "train", "camera_nominal": [25, 0, 100, 0, 0], "camera_perturbed": None}
    assert [(v.column, v.region) for v in check_rows(carve, [row])] == [("camera_nominal", "interp")]


@pytest.mark.parametrize("row, message", [
    ({"key": "a", "split": "val", "camera_perturbed": NOMINAL}, "a: split must be one of"),
    ({"key": "b", "camera_perturbed": NOMINAL}, "b: split must be one of"),
    ({"key": "c", "split": "train"}, "c: training row has no 'camera_perturbed'"),
    ({"key": "d", "split": "train", "camera_perturbed": [1, 2]}, "d: camera_perturbed must be 5 numbers"),
    ({"key": "e", "split": "train", "camera_perturbed": [1, 0, "100", 0, 0]}, "e: camera_perturbed must hold finite"),
    ({"split": "train", "camera_perturbed": [0, 0, -5, 0, 0]}, "row 0: camera_perturbed: CameraParams.scale"),
])
def test_unreadable_rows_are_errors_not_skips(carve, row, message):
    with pytest.raises(ManifestError, match=message):
        scan_rows(carve, [row])


def test_manifest_rows_without_a_key_are_named_by_line(carve, tmp_path):
    path = tmp_path / "pairs.jsonl"
    path.write_text(json.dumps({"split": "train", "camera_perturbed": [10, 0, 100, 0, 0]}) + "\n\n"
                    + json.dumps({"split": "train", "camera_perturbed": [22, 0, 100, 0, 0]}) + "\n")
    assert [v.key for v in check_rows(carve, read_rows(path))] == ["pairs.jsonl:3"]
    path.write_text("{broken\n")
    with pytest.raises(ManifestError, match="pairs.jsonl:1: not valid JSON"):
        list(read_rows(path))


def _sample(key, split, camera):
    rng = np.random.default_rng(0)
    image = lambda: rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)  # noqa: E731
    meta = {"task": "lift", "language": "lift the red cube", "episode": 0, "timestep": 0,
            "kind": "demo" if camera is not None else "rollout", "split": split,
            "camera_nominal": NOMINAL, "camera_perturbed": camera}
    pair = {"perturbed_current": image(), "perturbed_future": image()} if camera is not None else {}
    return encode_sample(key, nominal_current=image(), nominal_future=image(), proprio=np.zeros(8),
                         proprio_future=np.zeros(8), actions=np.zeros((4, 7)), value=0.0, meta=meta, **pair)


def _shards(tmp_path, train_cameras, heldout_cameras):
    for name, split, cameras in (("train-000.tar", "train", train_cameras), ("heldout-000.tar", "heldout",
                                                                             heldout_cameras)):
        samples = [_sample(f"{split}{i:03d}", split, c) for i, c in enumerate(cameras)]
        update_index(tmp_path, write_shard_atomic(tmp_path / name, samples, split))
    return tmp_path


def test_shard_directory_guard_reads_only_training_meta(carve, tmp_path):
    shards = _shards(tmp_path, [[10, 0, 100, 0, 0], None, [25, 0, 100, 0, 0]], [[25, 15, 190, 4, 8]])
    report = scan_rows(carve, read_rows(shards))
    assert (report.num_rows, report.num_train, report.num_train_rollout) == (3, 3, 1)
    assert [(v.key, v.field, v.region) for v in report.violations] == [("train-000.tar:train002", "azimuth",
                                                                        "interp")]


def test_shard_with_fewer_samples_than_its_index_is_refused(carve, tmp_path):
    shards = _shards(tmp_path, [[10, 0, 100, 0, 0], [12, 0, 100, 0, 0]], [[25, 0, 100, 0, 0]])
    index = json.loads((shards / "index.json").read_text())
    # Rewrite the train shard with only its first sample: what a corrupted mid-shard header looks like to tarfile.
    with tarfile.open(shards / "train-000.tar") as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar if m.name.startswith("train000.")]
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for member, data in members:
            tar.addfile(member, io.BytesIO(data))
    (shards / "train-000.tar").write_bytes(buf.getvalue())
    assert [e["num_samples"] for e in index["shards"] if e["split"] == "train"] == [2]
    with pytest.raises(ManifestError, match="lists 2 samples but 1 meta.json were read"):
        list(read_rows(shards))


def test_missing_sources_are_errors(tmp_path):
    with pytest.raises(ManifestError, match="does not exist"):
        read_rows(tmp_path / "nothing.jsonl")
    with pytest.raises(ManifestError, match="no index.json"):
        list(read_rows(tmp_path))
