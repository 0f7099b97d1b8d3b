"""Every kind of job of ``scvc experiment``, run for real on the shipped data.

One tiny experiment (module fixture) adopts the shipped Lift shards and the shipped single-view reference, fits
3 seeds x 2 lambdas plus 3 A/A control seeds for 2 steps each, evaluates every fit on two camera cells in two
parts, merges the parts and writes the report; the tests below read what each job wrote, and check the bodies'
refusals (a leaking shard directory, a missing index, a reference that is not single-view, a missing part) on
copies. The render job and the reference fit run in ``configs/experiment/grid_smoke.yaml`` (README), and the
render body here too, at its smallest. The A/A comparison is checked on the real records of the two groups of
control seeds against a calculation from the episode files themselves.
"""

from __future__ import annotations

import io
import json
import shutil
import tarfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from scvc_lightning.evaluation import driver
from scvc_lightning.experiment import (Arm, ExperimentConfig, ExperimentError, JobContext, Layout, load_experiment,
                                       plan)
from scvc_lightning.experiment.bodies import BODIES, adopt_reference, merge, run_body
from scvc_lightning.jobs import Job, describe, outputs
from scvc_lightning.runs import sha256_file

REPO = Path(__file__).resolve().parents[2]
SHARDS = REPO / "shards"
REFERENCE = REPO / "checkpoints" / "lift_reference.ckpt"
BUCKET = "c2_azimuth/interp"
STEP = 2

pytestmark = [pytest.mark.sim, pytest.mark.slow]


def tiny_config(root: Path) -> Path:
    """The experiment of this module: everything at its smallest that still has records worth comparing (the
    reference lifts the cube in about 35 steps, so 40 steps leave room for successes and failures)."""
    (root / "small_buffer.yaml").write_text("data: {shuffle_buffer: 8}\n")  # the first batch without 256 rows read
    config = {
        "data": {"lift": {"shards": str(SHARDS)}},
        "reference": {"init": str(REFERENCE)},
        "arms": {"base": str(REPO / "configs" / "method.yaml"), "steps": STEP, "checkpoints": [STEP],
                 "batch_size": 2, "val_every": STEP, "limit_val_batches": 1, "guard_max_batches": 1,
                 "ema_decay": 0.9, "num_workers": 0},
        "grid": {"seeds": [0, 1, 2], "aa_seeds": [3, 4, 5],
                 "variants": {"v": {"overlays": ["small_buffer.yaml"], "lambdas": [0.0, 2.0]}}},
        "eval": {"base": str(REPO / "configs" / "eval.yaml"), "suites": ["buckets"], "parts": 2,
                 "settings": {"tasks": ["Lift"], "buckets": [BUCKET], "tuples_per_bucket": 2, "trials": 2,
                              "init_states": "per_cell", "max_steps": {"Lift": 40}, "num_execute_steps": 8,
                              "num_sample_steps": 2, "batch_size": 4}},
        "endpoints": {"primary": [BUCKET]},
        "stats": {"resamples": 500, "seed": 0},
    }
    path = root / "tiny.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


@dataclass(frozen=True)
class TinyRun:
    config: ExperimentConfig
    layout: Layout
    jobs: list[Job]
    out: Path

    def job(self, name: str) -> Job:
        return next(j for j in self.jobs if j.name == name)

    def done(self, name: str) -> dict:
        return outputs(self.out, name)

    def evaluation(self, arm: Arm):
        return self.layout.evaluation(arm, STEP, "buckets")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> TinyRun:
    root = tmp_path_factory.mktemp("tiny_experiment")
    config = load_experiment(tiny_config(root))
    jobs = plan(config)
    out = root / "out"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the executor's job processes run (arms.threads)
    try:
        for job in jobs:  # in plan order, in this process: the bodies the executor's processes run
            run_body(job, out)
    finally:
        torch.set_num_threads(threads)
    return TinyRun(config, Layout.of(config), jobs, out)


def read_episodes(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_the_tiny_plan_has_every_kind_but_render_and_is_done_after_one_pass(tiny):
    kinds = {j.kind for j in tiny.jobs}
    assert kinds == set(BODIES) - {"render"}  # render: test_render_writes_shards_the_leak_guard_accepts
    assert sum(j.kind == "fit" for j in tiny.jobs) == 9 and sum(j.kind == "merge" for j in tiny.jobs) == 9
    summary = describe(tiny.jobs, tiny.out)  # every job done with the settings planned: a rerun skips them all
    assert all(c["done"] == sum(c.values()) for c in summary.counts.values()), summary.counts


# ---- adopt_shards ---------------------------------------------------------------------------------------------


def test_adopt_shards_hashes_the_index_and_reruns_the_leak_guard(tiny):
    index = json.loads((SHARDS / "index.json").read_text())
    rows = {split: sum(e["num_samples"] for e in index["shards"] if e["split"] == split)
            for split in ("train", "heldout")}
    done = tiny.done("data/lift")
    assert done["index_sha256"] == sha256_file(SHARDS / "index.json") and done["num_rows"] == rows
    assert done["leak_guard"]["train_rows_checked"] == rows["train"] > 0


def _copy_with_a_leak(tmp_path: Path) -> tuple[Path, str]:
    """The shipped shards with one training row's perturbed camera moved into the azimuth hole (25 degrees)."""
    leaky = tmp_path / "leaky"
    leaky.mkdir()
    for path in SHARDS.iterdir():
        (leaky / path.name).symlink_to(path)
    name = next(e["name"] for e in json.loads((SHARDS / "index.json").read_text())["shards"] if e["split"] == "train")
    (leaky / name).unlink()
    moved = None
    with tarfile.open(SHARDS / name) as src, tarfile.open(leaky / name, "w") as dst:
        for member in src:
            data = src.extractfile(member).read() if member.isfile() else None
            if moved is None and member.name.endswith(".meta.json"):
                meta = json.loads(data)
                meta["camera_perturbed"] = [25.0, 0.0, 100.0, 0.0, 0.0]
                data, moved = json.dumps(meta).encode(), member.name[:-len(".meta.json")]
                member.size = len(data)
            dst.addfile(member, io.BytesIO(data) if data is not None else None)
    return leaky, f"{name}:{moved}"


def test_adopt_shards_refuses_a_leaking_directory_and_one_without_an_index(tmp_path):
    from scvc_lightning.protocol.leak import LeakError

    leaky, key = _copy_with_a_leak(tmp_path)
    with pytest.raises(LeakError, match=rf"{key}: camera_perturbed.azimuth = 25 is not trained .*region interp"):
        run_body(Job("data/leaky", "adopt_shards", {"shards": str(leaky)}), tmp_path / "out")
    assert not (tmp_path / "out" / "data" / "leaky" / "done.json").exists()

    bare = tmp_path / "no_index"
    bare.mkdir()
    shutil.copy(SHARDS / "render_config.json", bare)
    with pytest.raises(ExperimentError, match="has no index.json; render the shards"):
        run_body(Job("data/bare", "adopt_shards", {"shards": str(bare)}), tmp_path / "out")


# ---- render -----------------------------------------------------------------------------------------------------


def test_render_writes_shards_the_leak_guard_accepts(tmp_path):
    settings = {"render": str(REPO / "configs" / "render.yaml"), "workers": 1,
                "settings": {"episodes": {"num_train": 1, "num_heldout": 1, "num_rollout": 0, "max_steps": 60},
                             "pairs": {"per_episode": 2, "rollout_per_episode": 1, "episodes_per_shard": 1}}}
    out = tmp_path / "out"
    rendered = run_body(Job("data/tiny", "render", settings), out)
    shards = out / "data" / "tiny" / "shards"
    assert rendered["shards"] == str(shards) and rendered["num_pairs"] == 4  # 2 episodes x 2 pairs
    assert rendered["index_sha256"] == sha256_file(shards / "index.json")
    adopted = run_body(Job("data/again", "adopt_shards", {"shards": rendered["shards"]}), out)
    assert adopted["num_rows"] == {"train": 2, "heldout": 2} and adopted["index_sha256"] == rendered["index_sha256"]


# ---- adopt_reference --------------------------------------------------------------------------------------------


def test_adopt_reference_accepts_the_shipped_single_view_reference(tiny):
    done = tiny.done("reference")
    stored = torch.load(REFERENCE, map_location="cpu", weights_only=True)
    assert stored["hyper_parameters"]["single_view"] is True
    assert done == {"ckpt": str(REFERENCE), "ckpt_sha256": sha256_file(REFERENCE),
                    "global_step": int(stored["global_step"])}


def test_adopt_reference_refuses_an_arm_checkpoint_and_a_changed_file(tiny, tmp_path):
    arm_ckpt = tiny.done(Arm("v", 0.0, 0).fit_job)["ckpt"]  # a two-view fit: model.single_view false
    context = JobContext(tmp_path, tmp_path / "reference", {})
    with pytest.raises(ExperimentError, match="not a single-view reference"):
        adopt_reference(Job("reference", "adopt_reference", {"ckpt": arm_ckpt, "sha256": sha256_file(arm_ckpt)}),
                        context)
    with pytest.raises(ExperimentError, match="changed since the experiment was planned"):
        adopt_reference(Job("reference", "adopt_reference", {"ckpt": str(REFERENCE), "sha256": "0" * 64}), context)


# ---- fit --------------------------------------------------------------------------------------------------------


def test_each_fit_trains_its_recipe_from_the_reference(tiny):
    from scvc_lightning.experiment import arm_recipe
    from scvc_lightning.mappings import flatten

    for arm in (Arm("v", 2.0, 1), Arm("v", 0.0, 4)):
        done = tiny.done(arm.fit_job)
        run_dir = tiny.out / arm.fit_job
        assert done["checkpoints"][str(STEP)]["sha256"] == sha256_file(done["checkpoints"][str(STEP)]["path"])
        assert torch.load(done["ckpt"], map_location="cpu", weights_only=True)["global_step"] == STEP
        saved = flatten(yaml.safe_load((Path(done["metrics"]).parent / "config.yaml").read_text()))
        # what the one recipe says reached LightningCLI (the logger list aside: LightningCLI expands it)
        overlay = flatten(arm_recipe(tiny.config, arm).overlay(run_dir, shards=str(SHARDS),
                                                               init_weights=str(REFERENCE)))
        assert {k: saved[k] for k in overlay if k != "trainer.logger"} == \
            {k: v for k, v in overlay.items() if k != "trainer.logger"}
        assert saved["model.lambda_cv"] == arm.lambda_cv and saved["seed_everything"] == arm.seed
        assert saved["data.shuffle_buffer"] == 8  # the variant's overlay
        assert "guard/covariant_ratio" in Path(done["metrics"]).read_text()  # the guard ran at validation


# ---- eval and merge ---------------------------------------------------------------------------------------------


def test_the_parts_split_the_cells_and_the_merge_joins_them(tiny):
    ev = tiny.evaluation(Arm("v", 0.0, 2))
    run = ev.run_dir(tiny.out)
    parts = []
    for i, name in enumerate(ev.part_jobs):
        done = tiny.done(name)
        assert done["run"] == str(driver.part_dir(run, i, 2))
        assert done["episodes_sha256"] == sha256_file(Path(done["run"]) / "episodes.jsonl")
        parts.append(read_episodes(Path(done["run"]) / "episodes.jsonl"))
    cells = [{r["task_id"] for r in p} for p in parts]
    assert [len(c) for c in cells] == [1, 1] and not cells[0] & cells[1]  # one camera cell each
    assert all(sorted(r["trial"] for r in p) == [0, 1] for p in parts)
    merged = tiny.done(ev.merge_job)
    assert merged["run"] == str(run) and ev.result_job == ev.merge_job
    episodes = read_episodes(run / "episodes.jsonl")
    key = lambda r: (r["task_id"], r["trial"], r["seed"], r["success"], r["steps"])  # noqa: E731
    assert sorted(map(key, episodes)) == sorted(key(r) for p in parts for r in p)
    assert merged["buckets"] == {BUCKET: {"successes": sum(r["success"] for r in episodes), "trials": 4}}


def test_the_merge_refuses_while_a_part_is_missing(tiny, tmp_path):
    ev = tiny.evaluation(Arm("v", 2.0, 0))
    run = ev.run_dir(tmp_path)  # a copy of the evaluation under another root: the fixture's stays whole
    shutil.copytree(ev.run_dir(tiny.out), run)
    for leftover in ("episodes.jsonl", "summary.json", "summary.md"):
        (run / leftover).unlink(missing_ok=True)
    shutil.rmtree(driver.part_dir(run, 1, 2))
    job = tiny.job(ev.merge_job)
    context = JobContext(tmp_path, tmp_path / job.name, {n: tiny.done(n) for n in job.needs})
    with pytest.raises(ValueError, match="part-0001-of-0002: not run yet"):
        merge(job, context)


# ---- report -----------------------------------------------------------------------------------------------------


def test_the_report_covers_every_fit_and_what_each_kind_cost(tiny):
    done = tiny.done("report")
    assert Path(done["report"]) == tiny.out / "report.md"
    for key in ("results", "dose_response", "endpoints"):
        assert Path(done[key]).is_file() and Path(done[key]).stat().st_size > 0
    results = json.loads((tiny.out / "results.json").read_text())
    assert set(results["guard"]) == {arm.fit_job for arm in tiny.layout.arms}
    assert all(np.isfinite(g["guard/covariant_ratio"]) for g in results["guard"].values())
    assert {k: v["jobs"] for k, v in results["costs"].items()} == {
        "adopt_shards": 1, "adopt_reference": 1, "fit": 9, "eval (buckets)": 18, "merge (buckets)": 9}
    assert results["configs_checked"] == {"v": 9}  # the saved configs of all nine fits compared
    text = (tiny.out / "report.md").read_text()
    assert "## v: lambda 2.0 against lambda 0" in text and "## A/A: the control against itself" in text


def test_the_report_refuses_a_config_changed_since_the_plan(tiny, tmp_path):
    job = tiny.job("report")
    planned = json.loads(json.dumps(job.settings["experiment"]))
    planned["stats"]["resamples"] = 501
    with pytest.raises(ExperimentError, match="changed since the experiment was planned"):
        BODIES["report"](Job("report", "report", {"experiment": planned}), JobContext(tmp_path, tmp_path, {}))


# ---- the A/A check on real records ------------------------------------------------------------------------------


def success_by_seed(tiny: TinyRun, runs: dict[int, Path]) -> np.ndarray:
    """Percent success per seed, straight from the episode files (4 episodes per seed: 2 cells x 2 trials)."""
    rates = []
    for seed, path in runs.items():
        episodes = [r for r in read_episodes(path) if r["bucket"] == BUCKET]
        assert len(episodes) == 4, (seed, path)
        rates.append(100.0 * np.mean([r["success"] for r in episodes]))
    return np.array(rates)


def test_the_aa_check_on_real_records_of_two_groups_of_control_seeds(tiny, tmp_path):
    """The report's A/A row (control seeds 0-2 against control seeds 3-5, same recipe, same lambda 0) equals the
    difference computed from the episode files, pairs seed i with A/A seed i, and its interval covers 0; the
    same check on A/A records that differ systematically (every episode a success, or every one a failure when the
    control already succeeds half the time) finds the difference: its interval excludes 0."""
    from scvc_lightning.report.experiment import analyse

    seeds, aa_seeds = tiny.config.grid.seeds, tiny.config.grid.aa_seeds
    run_of = {s: tiny.evaluation(Arm("v", 0.0, s)).run_dir(tiny.out) / "episodes.jsonl" for s in (*seeds, *aa_seeds)}
    control = success_by_seed(tiny, {s: run_of[s] for s in seeds})
    aa = success_by_seed(tiny, {s: run_of[s] for s in aa_seeds})
    method = success_by_seed(tiny, {s: tiny.evaluation(Arm("v", 2.0, s)).run_dir(tiny.out) / "episodes.jsonl"
                                    for s in seeds})

    row = json.loads((tiny.out / "results.json").read_text())["aa"][BUCKET]
    assert row["control"] == pytest.approx(control.mean()) and row["method"] == pytest.approx(aa.mean())
    assert [p["control_seed"] for p in row["per_seed"]] == list(seeds)
    assert [p["method_seed"] for p in row["per_seed"]] == list(aa_seeds)
    assert [p["control"] for p in row["per_seed"]] == pytest.approx(list(control))
    assert [p["method"] for p in row["per_seed"]] == pytest.approx(list(aa))
    hier = row["hierarchical"]
    assert hier["delta"] == pytest.approx(aa.mean() - control.mean())
    assert hier["low"] <= 0.0 <= hier["high"], hier  # identical recipes: the A/A interval covers zero
    lam2 = json.loads((tiny.out / "results.json").read_text())["variants"]["v"]["2.0"]["rows"][BUCKET]
    assert lam2["method"] == pytest.approx(method.mean())  # the lambda row reads the lambda-2 fits, the A/A row not

    # the same A/A groups, the second one's records made to differ systematically from the first
    shifted = bool(control.mean() < 50.0)
    inputs = {name: tiny.done(name) for name in tiny.job("report").needs}
    for s in aa_seeds:
        ev = tiny.evaluation(Arm("v", 0.0, s))
        copy = tmp_path / f"aa{s}" / "episodes.jsonl"
        copy.parent.mkdir()
        copy.write_text("".join(json.dumps({**r, "success": shifted}) + "\n" for r in read_episodes(run_of[s])))
        inputs[ev.result_job] = {**inputs[ev.result_job], "run": str(copy.parent)}
    moved = analyse(tiny.config, tiny.layout, inputs)["aa"][BUCKET]
    expected = (100.0 if shifted else 0.0) - control.mean()
    assert moved["hierarchical"]["delta"] == pytest.approx(expected) and abs(expected) >= 50.0
    assert not moved["hierarchical"]["low"] <= 0.0 <= moved["hierarchical"]["high"], moved["hierarchical"]


# ---- power before running, from this pilot's records ------------------------------------------------------------


def test_power_reads_the_pilots_records_and_prices_designs_from_its_jobs(tiny, tmp_path, capsys):
    """``scvc experiment power`` on this experiment as a pilot: its differences are the episode files' (method seed
    s minus control seed s, cell by cell, trial by trial), its costs the done.json seconds, its choice one of the
    candidates; a lambda the pilot did not train is refused by name."""
    from scvc_lightning.commands.experiment import main
    from scvc_lightning.report.power import estimate_components

    config_path = tiny.out.parent / "tiny.yaml"
    report = tmp_path / "power"
    assert main(["power", str(config_path), "--out", str(tiny.out), "--bucket", BUCKET, "--lambda", "2",
                 "--seeds", "3,6", "--cells", "2,4", "--trials", "2", "--checkpoints", "1", "--budget-hours", "100",
                 "--simulations", "20", "--resamples", "200", "--report-dir", str(report)]) == 0
    assert "chosen:" in capsys.readouterr().out
    summary = json.loads((report / "power.json").read_text())

    def outcomes(lam: float) -> np.ndarray:  # (S, C, K) from the episode files
        rows = []
        for s in tiny.config.grid.seeds:
            episodes = read_episodes(tiny.evaluation(Arm("v", lam, s)).run_dir(tiny.out) / "episodes.jsonl")
            cells = sorted({r["task_id"] for r in episodes})
            rows.append([[float(r["success"]) for r in sorted((e for e in episodes if e["task_id"] == c),
                                                                 key=lambda e: e["trial"])] for c in cells])
        return np.array(rows)

    d = 100.0 * (outcomes(2.0) - outcomes(0.0))
    assert d.shape == (3, 2, 2)
    expected = estimate_components(d[None]).to_dict()
    assert summary["components"].pop("pilot_shape") == expected.pop("pilot_shape") == {
        "checkpoints": 1, "seeds": 3, "cells": 2, "trials": 2}
    assert summary["components"] == pytest.approx(expected)
    fit_seconds = [json.loads((tiny.out / a.fit_job / "done.json").read_text())["seconds"] for a in tiny.layout.arms]
    assert summary["costs"]["fit_seconds"] == pytest.approx(float(np.median(fit_seconds)))
    assert summary["costs"]["arms"] == 2 and summary["costs"]["buckets"] == 1
    assert {(r["seeds"], r["cells"]) for r in summary["choice"]["designs"]} == {(3, 2), (3, 4), (6, 2), (6, 4)}
    assert summary["choice"]["chosen"] in summary["choice"]["designs"]
    assert (report / "power.md").read_text().count("**chosen**") == 1 and (report / "power.png").stat().st_size > 0
    assert main(["power", str(config_path), "--out", str(tiny.out), "--lambda", "0.5"]) == 2
    assert "lambda 0.5" in capsys.readouterr().err
