"""``scvc render``: config checks, the camera seam and leak guard, resumable and partition-independent shards."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
TRAIN_CAMERAS = [[10.0, 0.0, 100.0, 0.0, 0.0], [-40.0, 8.0, 100.0, 0.0, 0.0], [0.0, 0.0, 150.0, 0.0, 0.0]]
HELDOUT_CAMERAS = [[70.0, 0.0, 100.0, 0.0, 0.0], [0.0, 0.0, 190.0, 0.0, 0.0]]


def tiny_config(root: Path, **cameras) -> dict:
    """2 training + 1 held-out demo episodes and 1 rollout episode of Lift (3 shards, 3 + 2 rows each), 32 px."""
    return {
        "seed": 0, "tasks": ["Lift"], "output_dir": str(root / "shards"), "work_dir": str(root / "work"),
        "render": {"image_size": 32},
        "episodes": {"num_train": 2, "num_heldout": 1, "num_rollout": 1, "max_steps": 80},
        "pairs": {"per_episode": 3, "rollout_per_episode": 2, "episodes_per_shard": 1},
        "cameras": {"carve": "default", "explicit": {"train": TRAIN_CAMERAS, "heldout": HELDOUT_CAMERAS},
                    **cameras},
    }


def _load(data: dict):
    from scvc_lightning.sim.render import load_config

    return load_config(None, data)


def _digest(shard_dir: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(shard_dir.glob("*.tar"))}


def test_plan_shards_splits_by_episode_and_covers_every_episode():
    from scvc_lightning.sim.render import assigned_shards, load_config, plan_shards

    config = load_config(None, {"cameras": {"carve": "default"},
                                "episodes": {"num_train": 7, "num_heldout": 3, "num_rollout": 5},
                                "pairs": {"episodes_per_shard": 3}})
    plans = plan_shards(config)
    assert [p.name for p in plans] == ["lift-train-0000.tar", "lift-train-0001.tar", "lift-train-0002.tar",
                                       "lift-heldout-0000.tar"]
    train = [e for p in plans if p.split == "train" for e in p.episodes]
    heldout = [e for p in plans if p.split == "heldout" for e in p.episodes]
    assert sorted(i for k, i in train if k == "demo") == list(range(7))
    assert sorted(i for k, i in train if k == "rollout") == list(range(5))
    assert heldout == [("demo", 7), ("demo", 8), ("demo", 9)]
    parts = [assigned_shards(plans, i, 3) for i in range(3)]
    assert sorted(p.name for part in parts for p in part) == sorted(p.name for p in plans)


@pytest.mark.parametrize("bad,match", [
    ({"tasks": ["Door"]}, "unknown task"),
    ({"pairs": {"per_episode": 0}}, "pairs.per_episode"),
    ({"episodes": {"num_trian": 3}}, "unknown key"),
    ({"cameras": {"carve": None, "explicit": None}}, "cameras"),
    ({"cameras": {"carve": None, "explicit": {"train": [[1, 2, 3]]}}}, "5 numbers"),
    ({"render": {"jpeg_quality": 0}}, "jpeg_quality=0 is invalid"),
    ({"render": {"image_size": 32, "source_size": 16}}, "source_size=16 is smaller than render.image_size=32"),
    ({"render": {"orientation": "sideways"}}, "orientation='sideways' is invalid"),
    ({"render": {"proprio": "joints"}}, r"render.proprio='joints'; use one of \('scvc', 'cosmos_policy'\)"),
])
def test_bad_config_names_the_key(bad, match):
    from scvc_lightning.sim.render import RenderConfigError, load_config

    with pytest.raises(RenderConfigError, match=match):
        load_config(None, bad)


def test_resuming_with_another_render_config_is_refused_naming_the_setting(tmp_path):
    from scvc_lightning.sim.render import RenderConfigError, render_dataset

    dirs = {"output_dir": str(tmp_path / "out"), "work_dir": str(tmp_path / "work")}
    render_dataset(_load({**dirs, "cameras": {"carve": "default"}}), max_shards=0, show_progress=False)
    stored = (tmp_path / "out" / "render_config.json").read_text()
    with pytest.raises(RenderConfigError, match=r"different render config \(episodes.num_train: \d+ -> 99\)"):
        render_dataset(_load({**dirs, "cameras": {"carve": "default"}, "episodes": {"num_train": 99}}),
                       max_shards=0, show_progress=False)
    assert (tmp_path / "out" / "render_config.json").read_text() == stored


def test_plan_cameras_guards_training_rows_against_heldout_values(tmp_path):
    from scvc_lightning.protocol import LeakError
    from scvc_lightning.sim.render import plan_cameras

    rows = [{"key": f"k{i}", "task": "Lift", "kind": "demo", "episode": 0, "split": "train",
             "camera_nominal": [0, 0, 100, 0, 0], "camera_perturbed": None} for i in range(4)]
    rows.append({**rows[0], "key": "roll", "kind": "rollout"})
    clean = plan_cameras(_load(tiny_config(tmp_path)), rows)
    assert all(r["camera_perturbed"] in TRAIN_CAMERAS for r in clean[:4]) and clean[4]["camera_perturbed"] is None
    assert clean == plan_cameras(_load(tiny_config(tmp_path)), rows)  # seeded
    leaky = tiny_config(tmp_path)
    leaky["cameras"]["explicit"]["train"] = [[25.0, 0.0, 100.0, 0.0, 0.0]]  # azimuth in the interpolation hole
    with pytest.raises(LeakError):
        plan_cameras(_load(leaky), rows)
    # the injected source seam: any callable (split, num, seed) -> cameras
    from scvc_lightning.cameras import CameraParams

    injected = plan_cameras(_load(tiny_config(tmp_path)), rows, lambda split, n, seed: [CameraParams(azimuth=5)] * n)
    assert all(r["camera_perturbed"] == [5.0, 0.0, 100.0, 0.0, 0.0] for r in injected[:4])


def test_render_config_narrows_training_cameras_and_keeps_old_fingerprints(tmp_path):
    from scvc_lightning.sim.render import RenderConfigError, load_config, plan_cameras

    rows = [{"key": f"k{i}", "task": "Lift", "kind": "demo", "episode": e, "split": split,
             "camera_nominal": [0, 0, 100, 0, 0], "camera_perturbed": None}
            for e, split in ((0, "train"), (1, "train"), (2, "heldout")) for i in range(40)]
    mild = load_config(None, {"cameras": {"carve": "default", "train_families": ["azimuth", "azimuth+elevation"],
                                          "train_max_offset": {"azimuth": 15}}})
    planned = plan_cameras(mild, rows)
    train = [r["camera_perturbed"] for r in planned if r["split"] == "train"]
    assert all(abs(h) <= 15 and v in (0, 8) and s == 100 and er == ev == 0 for h, v, s, er, ev in train)
    plain = plan_cameras(load_config(None, {"cameras": {"carve": "default"}}), rows)
    assert [r["camera_perturbed"] for r in planned if r["split"] == "heldout"] == \
        [r["camera_perturbed"] for r in plain if r["split"] == "heldout"]  # held-out rows unchanged
    assert "train_families" not in load_config(None, {"cameras": {"carve": "default"}}).fingerprint()["cameras"]
    assert mild.fingerprint()["cameras"]["train_max_offset"] == {"azimuth": 15}
    with pytest.raises(RenderConfigError, match="do not apply to cameras.explicit"):
        load_config(None, tiny_config(tmp_path, train_families=["azimuth"]))
    with pytest.raises(RenderConfigError, match="cameras.train_families must be a non-empty list"):
        load_config(None, {"cameras": {"carve": "default", "train_families": []}})
    with pytest.raises(RenderConfigError, match=r"cameras.train_families \['dolly'\] are not in the official marginal"):
        load_config(None, {"cameras": {"carve": "default", "train_families": ["dolly"]}})
    with pytest.raises(RenderConfigError, match="cameras.train_max_offset: 'tilt' is not a camera field"):
        load_config(None, {"cameras": {"carve": "default", "train_max_offset": {"tilt": 5}}})


def test_carve_sampler_cameras_pass_the_guard():
    from scvc_lightning.protocol import CarveSpec
    from scvc_lightning.sim.render import sample_cameras

    carve = CarveSpec.default()
    train = sample_cameras("train", 50, seed=3)
    assert all(carve.is_trained(c) for c in train)
    assert not any(carve.is_trained(c) for c in sample_cameras("heldout", 20, seed=3))


@pytest.mark.sim
@pytest.mark.slow
def test_interrupted_render_resumes_to_identical_shards(tmp_path):
    from scvc_lightning.data.samples import decode_sample
    from scvc_lightning.data.shards import iter_raw_samples, load_index, verify_shards
    from scvc_lightning.sim.render import render_dataset

    whole = _load(tiny_config(tmp_path / "whole"))
    summary = render_dataset(whole, show_progress=False)
    assert summary["num_built"] == 3 and summary["num_pairs"] == 2 * 3 + 2 + 3

    cut = _load(tiny_config(tmp_path / "cut"))
    first = render_dataset(cut, max_shards=1, show_progress=False)  # "killed" after one shard
    assert first["num_built"] == 1 and "manifest" not in first
    out = Path(cut.output_dir)
    (out / ".lift-train-0001.tar.123.dead.tmp").write_bytes(b"half a shard")  # debris of a killed writer
    assert {e["name"] for e in load_index(out).entries()} == {"lift-train-0000.tar"}
    second = render_dataset(cut, show_progress=False)
    assert second["num_built"] == 2 and second["num_already_done"] == 1
    third = render_dataset(cut, show_progress=False)
    assert third["num_built"] == 0  # nothing is rebuilt or duplicated

    assert _digest(out) == _digest(Path(whole.output_dir))
    assert json.loads((out / "index.json").read_text()) == json.loads(
        (Path(whole.output_dir) / "index.json").read_text())
    manifest = (out / "manifest.jsonl").read_text()
    assert manifest == (Path(whole.output_dir) / "manifest.jsonl").read_text()
    assert verify_shards(out, level="full").ok

    rows = {r["key"]: r for r in map(json.loads, manifest.splitlines())}
    assert len(rows) == 11
    for entry in load_index(out).entries():
        for raw in iter_raw_samples(out / entry["name"]):
            sample = decode_sample(raw)
            row = rows[sample["key"]]
            meta = sample["meta"]
            assert (meta["split"], meta["kind"], meta["timestep"]) == (row["split"], row["kind"], row["timestep"])
            assert meta["camera_perturbed"] == row["camera_perturbed"] and row["shard"] == entry["name"]
            assert sample["nominal_current"].shape == (32, 32, 3) and sample["actions"].shape == (16, 7)
            assert -1.0 <= float(sample["value"][0]) <= 1.0
            if meta["kind"] == "demo":
                assert meta["camera_perturbed"] in (TRAIN_CAMERAS if meta["split"] == "train" else HELDOUT_CAMERAS)
                assert not np.array_equal(sample["perturbed_current"], sample["nominal_current"])
            else:
                assert meta["camera_perturbed"] is None and "perturbed_current" not in sample


@pytest.mark.sim
@pytest.mark.slow
def test_cli_with_workers_and_job_array_matches_serial(tmp_path):
    from scvc_lightning.cli import main as scvc
    from scvc_lightning.sim.render import load_config, render_dataset

    serial = _load(tiny_config(tmp_path / "serial"))
    render_dataset(serial, show_progress=False)

    config_path = tmp_path / "render.yaml"
    config_path.write_text(yaml.safe_dump(tiny_config(tmp_path / "array")))
    # a 2-task job array; task 0 builds its shards with 2 spawned workers
    assert scvc(["render", "--config", str(config_path), "--shard-index", "0", "--num-shards", "2",
                 "--workers", "2", "--no-progress"]) == 0
    assert scvc(["render", "--config", str(config_path), "--shard-index", "1", "--num-shards", "2",
                 "--no-progress"]) == 0
    array = load_config(config_path)
    assert _digest(Path(array.output_dir)) == _digest(Path(serial.output_dir))
    assert (Path(array.output_dir) / "manifest.jsonl").read_text() == (
        Path(serial.output_dir) / "manifest.jsonl").read_text()

    changed = tiny_config(tmp_path / "array")
    changed["pairs"]["per_episode"] = 4
    config_path.write_text(yaml.safe_dump(changed))
    assert scvc(["render", "--config", str(config_path), "--no-progress"]) == 2  # refuses to mix two datasets


def test_shipped_render_config_matches_shipped_shards():
    from scvc_lightning.data.shards import load_index
    from scvc_lightning.sim.render import load_config, plan_shards

    config = load_config(REPO / "configs" / "render.yaml")
    assert config.output_dir == "shards" and config.tasks == ("Lift",)
    plans = plan_shards(config)
    assert {p.split for p in plans} == {"train", "heldout"}
    shards = REPO / config.output_dir
    if not (shards / "index.json").is_file():
        pytest.fail(f"{shards} has no index.json; build it with `scvc render --config configs/render.yaml`")
    index = load_index(shards)
    assert [e["name"] for e in index.entries()] == sorted(p.name for p in plans)
    assert json.loads((shards / "render_config.json").read_text()) == config.fingerprint()
    total = sum(p.stat().st_size for p in shards.iterdir() if p.is_file())
    assert total <= 25_000_000, f"shipped shards are {total / 1e6:.1f} MB, over the 25 MB budget"


def test_the_image_convention_keeps_old_fingerprints_and_records_new_settings():
    from scvc_lightning.data.conventions import ImageConvention
    from scvc_lightning.sim.render import load_config

    plain = load_config(None, {"cameras": {"carve": "default"}})
    assert not {"orientation", "source_size", "jpeg_quality", "proprio"} & set(plain.fingerprint()["render"])
    assert plain.render.convention.is_identity
    from scvc_lightning.sim.render import RenderConfigError

    with pytest.raises(RenderConfigError, match="pattern 'LIBERO-Cosmos-Policy/success_only/.*matches no file"):
        load_config(REPO / "configs" / "cosmos" / "render_libero.yaml")
    cosmos = load_config(REPO / "configs" / "cosmos" / "render_libero.yaml", {"libero_demos": []})
    assert cosmos.render.convention == ImageConvention.cosmos_policy()  # the release's, without the eval crop
    assert (cosmos.render.image_size, cosmos.render.proprio, cosmos.pairs.chunk) == (224, "cosmos_policy", 16)
    assert cosmos.fingerprint()["render"]["source_size"] == 256
