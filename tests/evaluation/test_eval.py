"""`scvc eval` end to end on a real tiny checkpoint and robosuite Lift: records, summary, resume, determinism, masks.

The reference run evaluates 2 cameras (nominal, one official c2_azimuth/extrap tuple) x 2 trials with a 40-step
limit; the other tests rerun the same command in other ways and compare with it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from liberoplus_data import TASK_CLASSIFICATION as TASK_JSON
from PIL import Image
from test_policy import IMAGE_SIZE, build_tiny_checkpoint

from scvc_lightning.cameras import CameraParams
from scvc_lightning.cli import main
from scvc_lightning.evaluation.config import EvalConfig, EvalConfigError, EvalPlanError
from scvc_lightning.evaluation.masking import GRAY_LEVEL, MaskSpec, ObservationMask, fill_image
from scvc_lightning.evaluation.policy import Observation
from scvc_lightning.evaluation.records import read_records
from scvc_lightning.evaluation.robosuite import bucket_cameras, plan_cells
from scvc_lightning.evaluation.rollout import episode_seed, select_tuples, video_cells
from scvc_lightning.stats import wilson_interval

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "configs" / "eval.yaml"
MAX_STEPS = 40


def eval_args(ckpt: Path, out: Path, *extra: str) -> list[str]:
    return ["eval", "--config", str(CONFIG), "--ckpt", str(ckpt), "--out", str(out), "--official-tasks",
            str(TASK_JSON), "--buckets", "nominal", "c2_azimuth/extrap", "--tuples-per-bucket", "1", "--trials", "2",
            "--max-steps", str(MAX_STEPS), "--no-progress", *extra]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    return build_tiny_checkpoint(tmp_path_factory.mktemp("eval_ckpt"))


@pytest.fixture(scope="module")
def reference(ckpt, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("eval_reference")
    assert main(eval_args(ckpt, out, "--videos", "1")) == 0
    return out


def record_set(path: Path) -> set[str]:
    return {json.dumps(r.to_dict(), sort_keys=True) for r in read_records(path / "episodes.jsonl")}


# ---- no simulator --------------------------------------------------------------------------------------------------

def test_tuple_selection_seeds_and_video_choice():
    cams = [CameraParams(azimuth=a) for a in (70, -70, 63, -63, 75, -75)]
    assert select_tuples(cams, None) == sorted(cams, key=CameraParams.as_list)
    # strata midpoints of the sorted list [-75, -70, -63, 63, 70, 75]
    assert [c.azimuth for c in select_tuples(cams, 2)] == [-70, 70]
    assert [c.azimuth for c in select_tuples(cams, 3)] == [-70, 63, 75]
    cameras = {"nominal": [CameraParams()], "c2_azimuth/extrap": [CameraParams(azimuth=63)]}
    cells = plan_cells(["Lift", "Stack"], cameras, 3, base_seed=7)
    assert len(cells) == 2 * 2 * 3
    seeds = {(c.env_task, c.trial): set() for c in cells}
    for c in cells:
        seeds[(c.env_task, c.trial)].add(c.seed)
        assert c.seed == episode_seed(7, c.env_task, c.trial)
    assert all(len(s) == 1 for s in seeds.values())  # the same initial state under every camera
    assert len({next(iter(s)) for s in seeds.values()}) == 6  # and a different one per (task, trial)
    assert episode_seed(8, "Lift", 0) != episode_seed(7, "Lift", 0)
    assert video_cells(cells, 3) == {("Lift_view_0_0_100_0_0", 0), ("Lift_view_63_0_100_0_0", 0),
                                     ("Stack_view_0_0_100_0_0", 0)}
    # initial states per cell: every (task, camera, trial) its own seed, the shared plan's cells otherwise unchanged
    per_cell = plan_cells(["Lift", "Stack"], cameras, 3, base_seed=7, init_states="per_cell")
    assert [(c.key, c.bucket) for c in per_cell] == [(c.key, c.bucket) for c in cells]
    assert len({c.seed for c in per_cell}) == len(per_cell)
    assert all(c.seed == episode_seed(7, c.env_task, c.trial, c.camera) for c in per_cell)
    assert plan_cells(["Lift"], cameras, 3, base_seed=7, init_states="per_cell") == [
        c for c in per_cell if c.env_task == "Lift"]  # a function of the cell: the same in both arms
    with pytest.raises(EvalPlanError, match="init_states must be one of"):
        plan_cells(["Lift"], cameras, 1, base_seed=0, init_states="random")


def test_official_buckets_come_from_the_task_file():
    cams = bucket_cameras(["nominal", "c2_azimuth/interp", "c2_azimuth/extrap"], None, TASK_JSON)
    assert cams["nominal"] == [CameraParams()]
    interp = {c.azimuth for c in cams["c2_azimuth/interp"]}
    extrap = {c.azimuth for c in cams["c2_azimuth/extrap"]}
    assert interp and all(20 < abs(a) < 30 for a in interp)
    assert extrap and all(62 < abs(a) <= 75 for a in extrap)
    assert all(c.elevation == 0 and c.scale == 100 for c in cams["c2_azimuth/extrap"])
    # no file given: the packaged copy of the benchmark's task_classification.json, the same tuples
    assert bucket_cameras(["c2_azimuth/extrap"], None, None) == {"c2_azimuth/extrap": cams["c2_azimuth/extrap"]}
    with pytest.raises(EvalPlanError, match="does not exist"):
        bucket_cameras(["c2_azimuth/extrap"], 1, TASK_JSON.parent / "missing.json")
    with pytest.raises(EvalPlanError, match=r"unknown bucket\(s\) \['c9_zoom/extrap'\]"):
        bucket_cameras(["c9_zoom/extrap"], 1, TASK_JSON)


def test_shipped_config_parses_and_bad_values_are_named(tmp_path):
    config = EvalConfig.from_yaml(CONFIG)
    assert config.buckets == ["nominal", "c2_azimuth/interp", "c2_azimuth/extrap"] and config.trials == 10
    with pytest.raises(EvalConfigError, match=r"unknown key\(s\) \['trails'\]"):
        EvalConfig.from_dict({"trails": 3})
    with pytest.raises(EvalConfigError, match="max_steps.*add a step limit for \\['Stack'\\]"):
        EvalConfig(tasks=["Stack"], max_steps={"Lift": 10})
    with pytest.raises(EvalConfigError, match="fill='grey'"):
        EvalConfig(fill="grey")


def test_missing_task_file_fails_with_a_clear_message(tmp_path, capsys):
    ckpt = tmp_path / "fake.ckpt"
    ckpt.write_bytes(b"not used")
    rc = main(["eval", "--config", str(CONFIG), "--ckpt", str(ckpt), "--out", str(tmp_path / "out"),
               "--official-tasks", str(tmp_path / "missing.json")])
    assert rc == 2
    assert "missing.json' does not exist" in capsys.readouterr().err
    rc = main(["eval", "--config", str(CONFIG), "--ckpt", str(tmp_path / "none.ckpt"), "--out", str(tmp_path)])
    assert rc == 2 and "does not exist" in capsys.readouterr().err


def test_mask_fills():
    rng = np.random.default_rng(0)
    shape = (IMAGE_SIZE, IMAGE_SIZE, 3)
    assert not fill_image(shape, "black").any() and fill_image(shape, "black").dtype == np.uint8
    assert (fill_image(shape, "gray") == GRAY_LEVEL).all()
    noise = fill_image(shape, "noise", rng)
    assert noise.dtype == np.uint8 and noise.shape == shape
    assert noise.min() <= 5 and noise.max() >= 250  # the whole range of 0..255, not a narrow band
    assert noise.std() > 60  # uniform on 0..255 has std 73.9
    assert abs(float(noise.mean()) - 127.5) < 5
    scene = np.full(shape, 7, np.uint8)
    wrist = np.full(shape, 9, np.uint8)
    obs = Observation(scene=scene, proprio=np.zeros(8, np.float32), language="lift", wrist=wrist)
    for target, changed, kept in (("scene", "scene", "wrist"), ("wrist", "wrist", "scene")):
        for fill, expected in (("black", 0), ("gray", GRAY_LEVEL)):
            masked = ObservationMask(MaskSpec(target, fill))(obs)
            assert (getattr(masked, changed) == expected).all()
            assert getattr(masked, kept) is getattr(obs, kept)
        mask = ObservationMask(MaskSpec(target, "noise"))
        mask.reset(5)
        a = getattr(mask(obs), changed)
        b = getattr(mask(obs), changed)
        mask.reset(5)
        assert np.array_equal(getattr(mask(obs), changed), a)  # seeded: the same per episode seed
        assert not np.array_equal(a, b)  # fresh noise at every observation
        assert not np.array_equal(a, getattr(obs, changed)) and np.array_equal(scene, np.full(shape, 7))
    assert ObservationMask(MaskSpec())(obs) is obs
    with pytest.raises(ValueError, match="no wrist image"):
        ObservationMask(MaskSpec("wrist"))(Observation(scene, np.zeros(8, np.float32), "lift"))
    assert MaskSpec("scene", "noise").extras() == {"mask": "scene", "fill": "noise"}
    assert MaskSpec().extras() == {"mask": "none", "fill": None}


@pytest.mark.sim
def test_changed_settings_refuse_to_resume(ckpt, reference, capsys):
    rc = main(eval_args(ckpt, reference, "--seed", "1"))
    assert rc == 2 and "different settings (seed)" in capsys.readouterr().err


# ---- simulator -----------------------------------------------------------------------------------------------------

@pytest.mark.sim
def test_short_eval_writes_records_summary_and_video(reference):
    records = read_records(reference / "episodes.jsonl")
    assert sorted(r.cell for r in records) == [("Lift_view_0_0_100_0_0", 0), ("Lift_view_0_0_100_0_0", 1),
                                               ("Lift_view_63_0_100_0_0", 0), ("Lift_view_63_0_100_0_0", 1)]
    for r in records:
        assert r.seed == episode_seed(0, "Lift", r.trial)
        assert 1 <= r.steps <= MAX_STEPS and (r.success or r.steps == MAX_STEPS)
        assert r.bucket == ("nominal" if r.camera[0] == 0 else "c2_azimuth/extrap")
        assert r.extras["mask"] == "none" and r.extras["weights"] == "ema"
        assert r.extras["num_plans"] == -(-r.steps // 16)  # open loop over the full chunk of 16
    summary = json.loads((reference / "summary.json").read_text())
    for bucket, b in summary["buckets"].items():
        mine = [r for r in records if r.bucket == bucket]
        k = sum(r.success for r in mine)
        assert (b["successes"], b["trials"]) == (k, len(mine))
        assert (b["low"], b["high"]) == pytest.approx(wilson_interval(k, len(mine)))
    text = (reference / "summary.md").read_text()
    assert "Wilson 95%" in text and "| c2_azimuth/extrap |" in text and "mask: none" in text
    # one video (trial 0 of the first camera); frame 0 shows the nominal render beside a (black) no-plan-yet panel
    gif = Image.open(reference / "videos" / "Lift_view_0_0_100_0_0_trial000.gif")
    nominal = next(r for r in records if r.cell == ("Lift_view_0_0_100_0_0", 0))
    assert 1 < gif.n_frames <= nominal.steps + 1  # one frame per step (PIL merges identical consecutive ones)
    assert (reference / "videos" / "Lift_view_0_0_100_0_0_trial000.png").is_file()
    assert len(list((reference / "videos").iterdir())) == 2


@pytest.mark.sim
def test_the_camera_is_really_moved(ckpt, tmp_path):
    from scvc_lightning.evaluation.policy import SCVCPolicy
    from scvc_lightning.evaluation.robosuite import env_for
    from scvc_lightning.evaluation.rollout import observe, run_episode

    policy = SCVCPolicy.from_checkpoint(ckpt)
    env = env_for("Lift", IMAGE_SIZE)
    views = {}
    for azimuth in (0.0, 63.0):
        result = run_episode(env, policy, camera=CameraParams(azimuth=azimuth), seed=11, max_steps=1,
                             record_video=True)
        views[azimuth] = result.frames[0]
    assert (views[0.0] != views[63.0]).mean() > 0.2
    env.reset(11)
    assert np.array_equal(observe(env, False).scene, views[63.0][::4, : IMAGE_SIZE * 4 : 4])  # camera persists


@pytest.mark.sim
@pytest.mark.slow
def test_same_seed_same_results_with_any_number_of_workers(ckpt, reference, tmp_path):
    again = tmp_path / "again"
    assert main(eval_args(ckpt, again)) == 0
    assert (again / "episodes.jsonl").read_bytes() == (reference / "episodes.jsonl").read_bytes()
    parallel = tmp_path / "parallel"
    assert main(eval_args(ckpt, parallel, "--workers", "2")) == 0
    assert record_set(parallel) == record_set(reference)


@pytest.mark.sim
@pytest.mark.slow
def test_resume_after_a_kill_loses_and_repeats_nothing(ckpt, reference, tmp_path):
    out = tmp_path / "killed"
    results = out / "episodes.jsonl"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    # two lock-step batches of two cells, so that the kill lands between the first batch's records and the last
    proc = subprocess.Popen([sys.executable, "-m", "scvc_lightning.cli", *eval_args(ckpt, out, "--batch-size", "2")],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if results.is_file() and results.read_bytes().count(b"\n") >= 1:
            break
        time.sleep(0.02)
    proc.kill()
    _, stderr = proc.communicate(timeout=30)
    lines = results.read_bytes().count(b"\n")
    assert 1 <= lines < 4, f"the run should be cut off mid-way; it wrote {lines} records\n{stderr.decode()[-2000:]}"
    with open(results, "ab") as f:  # and as if the kill had landed in the middle of writing the next record
        f.write(b'{"task_id":"Lift_view_63_0_100_0_0","env_task":"Li')
    with pytest.warns(UserWarning, match="incomplete last line"):
        assert main(eval_args(ckpt, out)) == 0
    cells = [r.cell for r in read_records(results)]
    assert len(cells) == len(set(cells)) == 4
    assert record_set(out) == record_set(reference)


@pytest.mark.sim
def test_masking_audit_blanks_the_scene_and_says_so(ckpt, tmp_path, capsys):
    out = tmp_path / "masked"
    args = eval_args(ckpt, out, "--mask", "scene", "--fill", "gray", "--videos", "1")
    args[args.index("--trials") + 1] = "1"
    args[args.index("--buckets") + 1: args.index("--buckets") + 3] = ["nominal"]
    assert main(args) == 0
    [record] = read_records(out / "episodes.jsonl")
    assert record.extras["mask"] == "scene" and record.extras["fill"] == "gray"
    text = (out / "summary.md").read_text()
    assert "mask: scene stream blanked, fill gray" in text
    assert "scene stream blanked" in capsys.readouterr().out
    frame = np.asarray(Image.open(out / "videos" / "Lift_view_0_0_100_0_0_trial000.png").convert("RGB"))
    assert (frame[:, : frame.shape[0]] == GRAY_LEVEL).all()  # what the policy saw: the gray fill, no scene
    rc = main(eval_args(ckpt, tmp_path / "wrist", "--mask", "wrist"))
    assert rc == 2 and "never sees the wrist camera" in capsys.readouterr().err


def test_the_command_line_overrides_the_config_of_its_benchmark():
    from scvc_lightning.commands.eval import build_parser, config_from_args
    from scvc_lightning.evaluation.liberoplus import LiberoEvalConfig

    repo = Path(__file__).resolve().parents[2]

    def parsed(config: str, *extra: str):
        return config_from_args(build_parser().parse_args(["--config", str(repo / "configs" / config), "--ckpt", "x",
                                                           "--out", "y", *extra]))

    lift = parsed("lift/eval_nominal.yaml", "--num-execute-steps", "4", "--max-steps", "33")
    assert type(lift) is EvalConfig and lift.num_execute_steps == 4 and lift.max_steps == {"Lift": 33}
    libero = parsed("libero/eval_nominal.yaml", "--num-execute-steps", "4", "--max-steps", "90", "--buckets", "all")
    assert type(libero) is LiberoEvalConfig and libero.num_execute_steps == 4 and libero.buckets == "all"
    assert libero.max_steps == {"libero_object": 90, "libero_spatial": 90}  # one limit per suite evaluated
    assert parsed("libero/eval_nominal.yaml").num_execute_steps == 8  # as shipped
    with pytest.raises(EvalConfigError, match="--suites is not a setting of benchmark 'robosuite'"):
        parsed("eval.yaml", "--suites", "libero_goal")


@pytest.mark.sim
def test_job_array_parts_and_their_merge_give_the_one_shot_records(ckpt, reference, tmp_path, capsys):
    """`scvc eval --shard-index I --num-shards 2` twice, then `--merge --num-shards 2`: the merged run holds the
    records of the one-shot reference run, cell for cell; merging before every part ran is refused by name."""
    out = tmp_path / "array"
    assert main(eval_args(ckpt, out, "--shard-index", "0", "--num-shards", "2")) == 0
    capsys.readouterr()
    assert main(eval_args(ckpt, out, "--merge", "--num-shards", "2")) == 2
    assert "part-0001-of-0002: not run yet" in capsys.readouterr().err
    assert main(eval_args(ckpt, out, "--shard-index", "1", "--num-shards", "2")) == 0
    parts = [record_set(out / f"part-{i:04d}-of-0002") for i in (0, 1)]
    assert parts[0] and parts[1] and not parts[0] & parts[1]  # each (task, camera) cell in one part
    assert main(eval_args(ckpt, out, "--merge", "--num-shards", "2")) == 0
    assert record_set(out) == parts[0] | parts[1] == record_set(reference)
    assert main(eval_args(ckpt, out, "--merge", "--num-shards", "2")) == 0  # idempotent
    assert record_set(out) == record_set(reference)
    capsys.readouterr()
    assert main(eval_args(ckpt, tmp_path / "bad", "--shard-index", "0")) == 2
    assert "--shard-index needs --num-shards" in capsys.readouterr().err
