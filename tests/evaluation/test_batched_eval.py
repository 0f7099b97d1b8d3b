"""Batched (lock-step) evaluation against the one-at-a-time path: plans, closed-loop episodes, `scvc eval` records.

The reference is the unbatched path (``SCVCPolicy.plan`` and ``run_episode``, as before batching existed). What must
hold per (task, camera, trial) cell: the same success, steps and number of plans, and the same actions up to the
batched sampler's float rounding. Tolerance for actions: 1e-5 of the chunk's largest magnitude (at least 1e-5
absolute). The denoiser's matrix products are blocked differently for other batch shapes, so each of the
sampler's 15 denoiser calls rounds a little differently and the integration carries it along: measured on CPU
(``PYTHONPATH=src`` and a fixed set of 12 observations, batches of 2, 5 and 12 rows against one at a time) the
largest difference was 1.1e-6 of the chunk's scale on the untrained tiny model (actions up to 67) and 8e-7 on the
config-size model (actions up to 2), about 8 to 16 float32 ulps; the tolerance leaves a factor of ten. That holds
for every plan made from the same observation, i.e. the first chunk of an episode. Closed loop, the difference
moves the simulated state by a similar relative amount, which can flip a few pixels of a later render (measured:
at most 4 of the 4,096 pixels of a 64x64 frame in these episodes), so later chunks are planned from marginally
different images; for them the check is 1e-3 of the chunk's scale, and success, steps and plans must be equal.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from test_eval import CONFIG, TASK_JSON, eval_args, record_set
from test_policy import IMAGE_SIZE, build_tiny_checkpoint, observation

from scvc_lightning.cameras import NOMINAL, CameraParams
from scvc_lightning.cli import main
from scvc_lightning.evaluation.config import EvalConfig, EvalConfigError, EvalPlanError
from scvc_lightning.evaluation.masking import MaskSpec, ObservationMask
from scvc_lightning.evaluation.policy import SCVCPolicy
from scvc_lightning.evaluation.records import read_records
from scvc_lightning.evaluation.robosuite import EvalCell, batch_cells
from scvc_lightning.evaluation.rollout import episode_seed



def assert_actions_close(actual: np.ndarray, expected: np.ndarray, relative: float = 1e-5) -> None:
    atol = relative * max(1.0, float(np.abs(expected).max()))
    np.testing.assert_allclose(actual, expected, rtol=0, atol=atol)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    return build_tiny_checkpoint(tmp_path_factory.mktemp("batched_ckpt"))


def test_plan_batch_rows_equal_one_at_a_time_plans(ckpt):
    policy = SCVCPolicy.from_checkpoint(ckpt)
    seeds = [3, 11, 3, 42, 7]  # a repeated seed with another observation: rows must not share noise state
    observations = [observation(i) for i in range(len(seeds))]
    alone = []
    for seed, obs in zip(seeds, observations):
        policy.reset(seed)
        alone.append(policy.plan(obs))
    generators = [torch.Generator().manual_seed(s) for s in seeds]
    together = policy.plan_batch(observations, generators)
    for a, b in zip(alone, together):
        assert_actions_close(b.actions, a.actions)
        assert b.actions.shape == a.actions.shape and b.actions.dtype == np.float32
        assert np.abs(b.future_scene.astype(int) - a.future_scene.astype(int)).max() <= 1  # uint8 rounding
        assert b.value == pytest.approx(a.value, rel=0, abs=1e-5 * max(1.0, abs(a.value)))
    assert not np.allclose(together[0].actions, together[2].actions, atol=1e-3)  # same seed, other observation
    # each generator advanced as far as one plan alone advances it
    policy.reset(seeds[0])
    policy.plan(observations[0])
    assert torch.equal(torch.randn(3, generator=generators[0]), torch.randn(3, generator=policy._generator))
    # reordering the rows reorders the plans (nothing leaks between rows)
    reversed_plans = policy.plan_batch(observations[::-1], [torch.Generator().manual_seed(s) for s in seeds[::-1]])
    for a, b in zip(together[::-1], reversed_plans):
        assert_actions_close(b.actions, a.actions)
    with pytest.raises(ValueError, match="one generator per observation"):
        policy.plan_batch(observations, generators[:2])


@pytest.mark.sim
def test_lock_step_episodes_equal_one_at_a_time_episodes(ckpt):
    """Four episodes with different step limits (so they leave the batch at different steps), one recording a
    video, then two with a seeded noise mask: per episode the same steps, plans, actions and frames."""
    from scvc_lightning.evaluation.robosuite import env_for
    from scvc_lightning.evaluation.rollout import EpisodeSpec, run_episode, run_episodes

    policy = SCVCPolicy.from_checkpoint(ckpt)
    cases = [(NOMINAL, 5, 18, False), (CameraParams(azimuth=63.0), 5, 40, True), (NOMINAL, 9, 33, False),
             (CameraParams(azimuth=-25.0, elevation=10.0), 12, 17, False)]
    for mask_spec, chosen in ((MaskSpec(), cases), (MaskSpec("scene", "noise"), cases[:2])):
        reference = [run_episode(env_for("Lift", IMAGE_SIZE), policy, camera=camera, seed=seed, max_steps=limit,
                                 mask=ObservationMask(mask_spec), record_video=video, env_step="robosuite")
                     for camera, seed, limit, video in chosen]
        finished: list[int] = []
        specs = [EpisodeSpec(env=env_for("Lift", IMAGE_SIZE, lane=i), camera=camera, seed=seed, max_steps=limit,
                             mask=ObservationMask(mask_spec), record_video=video, renderer=env_for("Lift", IMAGE_SIZE))
                 for i, (camera, seed, limit, video) in enumerate(chosen)]
        assert not any(s.env.render_enabled for s in specs)  # the lanes borrow the rendering env's context
        batched = run_episodes(policy, specs, on_done=lambda i, _: finished.append(i))
        # episodes left the batch as they ended: shortest step limit first
        assert finished == sorted(range(len(chosen)), key=lambda i: chosen[i][2])
        for (camera, seed, limit, video), a, b in zip(chosen, reference, batched):
            assert (b.success, b.steps, b.num_plans) == (a.success, a.steps, a.num_plans) == (False, limit,
                                                                                              -(-limit // 16))
            chunk = policy.num_execute_steps
            assert_actions_close(np.stack(b.actions[:chunk]), np.stack(a.actions[:chunk]))  # the first chunk
            assert_actions_close(np.stack(b.actions), np.stack(a.actions), relative=1e-3)
            assert len(b.frames) == len(a.frames) == (limit + 1 if video else 0)
            for t, (fa, fb) in enumerate(zip(a.frames, b.frames)):
                seen_a, seen_b = fa[::4, : fa.shape[1] // 2 : 4], fb[::4, : fb.shape[1] // 2 : 4]  # (H, W, 3) renders
                assert np.array_equal(seen_a, seen_b) if t == 0 else (seen_a != seen_b).any(-1).mean() <= 0.01
    with pytest.raises(ValueError, match="one env per episode"):
        run_episodes(policy, [specs[0], specs[0]])


def test_batches_group_consecutive_cells_of_one_task():
    cells = [EvalCell(task, NOMINAL, "nominal", trial, episode_seed(0, task, trial))
             for task, trial in [("Lift", 0), ("Lift", 1), ("Lift", 2), ("Stack", 0), ("Stack", 1), ("Lift", 3)]]
    batches = batch_cells(cells, 2)
    assert [[(c.env_task, c.trial) for c in b] for b in batches] == [
        [("Lift", 0), ("Lift", 1)], [("Lift", 2)], [("Stack", 0), ("Stack", 1)], [("Lift", 3)]]
    assert [len(b) for b in batch_cells(cells, 8)] == [3, 2, 1] and len(batch_cells(cells, 1)) == 6
    with pytest.raises(EvalPlanError, match="batch_size must be >= 1"):
        batch_cells(cells, 0)
    with pytest.raises(EvalConfigError, match="batch_size=0"):
        EvalConfig(batch_size=0)
    with pytest.raises(EvalConfigError, match="env_step='fast' is invalid; use one of \\('lean', 'robosuite'\\)"):
        EvalConfig(env_step="fast")
    assert "env_step" in EvalConfig.NON_RESULT_KEYS  # the same results either way
    assert EvalConfig.from_yaml(CONFIG).batch_size == 8
    assert "batch_size" in EvalConfig.NON_RESULT_KEYS  # a rerun with another batch size resumes the same run


@pytest.mark.sim
def test_eval_records_do_not_depend_on_the_batch_size(ckpt, tmp_path):
    one = tmp_path / "one"  # the path before batching: one at a time, robosuite's own env.step
    assert main(eval_args(ckpt, one, "--batch-size", "1", "--videos", "1", "--env-step", "robosuite")) == 0
    lean = tmp_path / "lean"  # one at a time with the lean step: the same MuJoCo states, so the same records
    assert main(eval_args(ckpt, lean, "--batch-size", "1")) == 0
    assert (lean / "episodes.jsonl").read_bytes() == (one / "episodes.jsonl").read_bytes()
    three = tmp_path / "three"  # four cells: a batch of three, then one
    assert main(eval_args(ckpt, three, "--batch-size", "3", "--videos", "1")) == 0
    assert (three / "episodes.jsonl").read_bytes() == (one / "episodes.jsonl").read_bytes()  # same order, too
    video = "Lift_view_0_0_100_0_0_trial000.png"
    assert sorted(p.name for p in (three / "videos").iterdir()) == sorted(p.name for p in (one / "videos").iterdir())
    assert (three / "videos" / video).is_file()
    # resuming a run with another batch size completes it without repeating a cell
    partial = tmp_path / "partial"
    assert main(eval_args(ckpt, partial, "--batch-size", "2")) == 0
    lines = (partial / "episodes.jsonl").read_text().splitlines()
    (partial / "episodes.jsonl").write_text("\n".join(lines[:1]) + "\n")
    assert main(eval_args(ckpt, partial, "--batch-size", "4")) == 0
    assert record_set(partial) == record_set(one)
    summary = json.loads((three / "summary.json").read_text())
    assert summary["settings"]["batch_size"] == 3 and summary["num_episodes"] == 4


@pytest.mark.sim
@pytest.mark.slow
def test_batched_workers_give_the_same_records(ckpt, tmp_path):
    one = tmp_path / "one"
    assert main(eval_args(ckpt, one, "--batch-size", "1")) == 0
    pooled = tmp_path / "pooled"
    assert main(eval_args(ckpt, pooled, "--batch-size", "2", "--workers", "2")) == 0
    assert record_set(pooled) == record_set(one)
    assert len(read_records(pooled / "episodes.jsonl")) == 4
    assert TASK_JSON.is_file()


# ---- LIBERO-Plus -----------------------------------------------------------------------------------------------------

LIBERO_TASKS = ["put_the_bowl_on_top_of_the_cabinet_view_0_0_100_10_6_initstate_0",  # libero_goal
                "put_the_bowl_on_top_of_the_cabinet_view_61_0_100_0_0_initstate_0",
                "pick_up_the_alphabet_soup_and_place_it_in_the_basket_view_0_0_100_2_350_initstate_0"]  # libero_object


def test_liberoplus_lane_batches_keep_one_task_per_lane():
    from scvc_lightning.evaluation.liberoplus import LiberoCell, lane_batches

    cells = [LiberoCell(name, "libero_goal", "base", NOMINAL, "nominal", trial, trial)
             for name, trials in (("a", 3), ("b", 1), ("c", 2), ("d", 2)) for trial in range(trials)]
    groups = lane_batches(cells, 2)
    as_names = [[[(c.name, c.trial) for c in batch] for batch in group] for group in groups]
    assert as_names == [[[("a", 0), ("b", 0)], [("a", 1)], [("a", 2)]],  # lane 0 keeps a, lane 1 keeps b
                        [[("c", 0), ("d", 0)], [("c", 1), ("d", 1)]]]
    flat = [c for g in groups for b in g for c in b]
    assert len(flat) == len(cells) and set(flat) == set(cells)  # every cell once
    assert [len(g) for g in lane_batches(cells, 1)] == [3, 1, 2, 2]
    with pytest.raises(EvalPlanError, match="batch_size must be >= 1"):
        lane_batches(cells, 0)


@pytest.mark.sim
def test_liberoplus_lock_step_records_equal_one_at_a_time_records(ckpt, tmp_path, monkeypatch):
    """Three official tasks (two suites, so two scenes) x two trials: lock-step lanes of two tasks with the lean
    step give the records of one-at-a-time episodes with robosuite's step, and the same videos; so do two
    spawned workers."""
    import os

    from scvc_lightning.sim.liberoplus.installation import LiberoPlusMissingError, ensure_liberoplus

    try:
        ensure_liberoplus()
    except LiberoPlusMissingError as exc:
        if os.environ.get("CI"):
            pytest.fail(f"CI must install the liberoplus extra: {exc}")
        pytest.skip(f"the liberoplus extra is not installed here: {exc}")
    config = Path(__file__).resolve().parents[2] / "configs" / "eval_liberoplus.yaml"
    args = ["eval", "--config", str(config), "--ckpt", str(ckpt), "--tasks", *LIBERO_TASKS, "--trials", "2",
            "--max-steps", "12", "--videos", "2", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "one"), "--env-step", "robosuite"]) == 0
    import scvc_lightning.sim.liberoplus.env as libero_env

    built = []
    make = libero_env.make_liberoplus_env
    monkeypatch.setattr(libero_env, "make_liberoplus_env", lambda name, **kw: built.append(name) or make(name, **kw))
    assert main([*args, "--out", str(tmp_path / "lanes"), "--batch-size", "2"]) == 0
    assert sorted(built) == sorted(LIBERO_TASKS)  # one env per task, kept by its lane for both trials
    monkeypatch.undo()
    one, lanes = record_set(tmp_path / "one"), record_set(tmp_path / "lanes")
    assert len(one) == 6 and lanes == one
    # two spawned workers, one group of lanes each (tasks 1-2 and task 3)
    assert main([*args, "--out", str(tmp_path / "workers"), "--batch-size", "2", "--workers", "2"]) == 0
    assert record_set(tmp_path / "workers") == one
    videos = {p: sorted(x.name for x in (tmp_path / p / "videos").iterdir()) for p in ("one", "lanes")}
    assert videos["one"] == videos["lanes"] and len(videos["one"]) == 4  # a GIF and a strip per video
    summary = json.loads((tmp_path / "lanes" / "summary.json").read_text())
    assert summary["settings"]["batch_size"] == 2 and summary["num_episodes"] == 6
