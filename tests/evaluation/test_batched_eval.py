"""Batched (lock-step) evaluation against the one-at-a-time path: plans, closed-loop episodes, `scvc eval` records.

The reference is the unbatched path (``SCVCPolicy.plan`` and ``run_episode``, as before batching existed). A plan
made in a batch equals the plan made alone from the same observation within 1e-5 of the chunk's largest magnitude
(at least 1e-5 absolute): the denoiser's matrix products are blocked differently for other batch shapes, so each of
the sampler's denoiser calls rounds a little differently (measured on CPU with a fixed set of 12 observations,
batches of 2, 5 and 12 rows against one at a time: at most 1.1e-6 of the chunk's scale on the untrained tiny model
and 8e-7 on the config-size model, about 8 to 16 float32 ulps). Closed-loop episodes are compared by
``equivalence.py`` on policies that succeed in some episodes and fail in others (the shipped references), step by
step, and every such check is shown to fail on a run whose lanes swap their plans.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from equivalence import (assert_actions_close, assert_same_episodes, assert_same_runs, lanes_swapped, outcomes,
                         records)
from test_eval import CONFIG
from test_policy import build_tiny_checkpoint, observation

from scvc_lightning.cameras import NOMINAL, CameraParams
from scvc_lightning.cli import main
from scvc_lightning.evaluation.config import EvalConfig, EvalConfigError, EvalPlanError
from scvc_lightning.evaluation.masking import MaskSpec, ObservationMask
from scvc_lightning.evaluation.policy import SCVCPolicy
from scvc_lightning.evaluation.records import read_records
from scvc_lightning.evaluation.robosuite import EvalCell, batch_cells
from scvc_lightning.evaluation.rollout import episode_seed



REPO = Path(__file__).resolve().parents[2]
SHIPPED_LIFT = REPO / "checkpoints" / "lift_reference.ckpt"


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
def test_lock_step_episodes_equal_one_at_a_time_episodes(monkeypatch):
    """The shipped Lift reference, six episodes that succeed and fail at different steps (so they leave the batch at
    different steps), two with videos, then two with a seeded noise mask: per episode the same outcome, steps and
    plans, per-step actions and renders (equivalence.py); the same check fails on a run with swapped lanes."""
    from scvc_lightning.evaluation.robosuite import env_for
    from scvc_lightning.evaluation.rollout import EpisodeSpec, run_episode, run_episodes

    policy = SCVCPolicy.from_checkpoint(SHIPPED_LIFT, num_execute_steps=8)
    size = policy.image_size[0]
    cases = [(NOMINAL, episode_seed(0, "Lift", 0), 60, True), (NOMINAL, episode_seed(0, "Lift", 2), 45, True),
             (CameraParams(azimuth=25.0), episode_seed(0, "Lift", 1), 60, False),
             (CameraParams(azimuth=25.0), episode_seed(0, "Lift", 3), 50, False),
             (NOMINAL, episode_seed(0, "Lift", 3), 60, False), (CameraParams(azimuth=25.0), 0, 40, False)]

    def lock_step(mask_spec, chosen, on_done=None):
        specs = [EpisodeSpec(env=env_for("Lift", size, lane=i), camera=camera, seed=seed, max_steps=limit,
                             mask=ObservationMask(mask_spec), record_video=video, renderer=env_for("Lift", size))
                 for i, (camera, seed, limit, video) in enumerate(chosen)]
        assert not any(s.env.render_enabled for s in specs)  # the lanes borrow the rendering env's context
        return run_episodes(policy, specs, on_done=on_done), specs

    for mask_spec, chosen in ((MaskSpec(), cases), (MaskSpec("scene", "noise"), cases[:2])):
        reference = [run_episode(env_for("Lift", size), policy, camera=camera, seed=seed, max_steps=limit,
                                 mask=ObservationMask(mask_spec), record_video=video, env_step="robosuite")
                     for camera, seed, limit, video in chosen]
        finished: list[int] = []
        batched, specs = lock_step(mask_spec, chosen, on_done=lambda i, _: finished.append(i))
        assert_same_episodes(reference, batched, policy.num_execute_steps)
        assert finished == sorted(range(len(chosen)), key=lambda i: reference[i].steps)  # they left as they ended
        if mask_spec.target is None:
            assert 0 < sum(r.success for r in reference) < len(reference)  # some succeed, some fail
            with lanes_swapped(monkeypatch):
                faulty, _ = lock_step(mask_spec, chosen)
            with pytest.raises(AssertionError):
                assert_same_episodes(reference, faulty, policy.num_execute_steps)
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


def shipped_args(out: Path, *extra: str) -> list[str]:
    """`scvc eval` of the shipped Lift reference: six episodes (nominal and one interpolation camera, three trials,
    60 steps) that succeed and fail, each with its video."""
    return ["eval", "--config", str(REPO / "configs" / "lift" / "eval_nominal.yaml"), "--ckpt", str(SHIPPED_LIFT),
            "--out", str(out), "--buckets", "nominal", "c2_azimuth/interp", "--tuples-per-bucket", "1", "--trials",
            "3", "--max-steps", "60", "--videos", "6", "--no-progress", *extra]


@pytest.fixture(scope="module")
def one_at_a_time(tmp_path_factory) -> Path:
    """The path before batching: one episode at a time, robosuite's own env.step."""
    one = tmp_path_factory.mktemp("one") / "run"
    assert main(shipped_args(one, "--batch-size", "1", "--env-step", "robosuite")) == 0
    assert 0 < sum(success for success, _ in outcomes(one)) < 6  # some succeed, some fail
    return one


@pytest.mark.sim
def test_eval_records_do_not_depend_on_the_batch_size(one_at_a_time, tmp_path, monkeypatch):
    lean = tmp_path / "lean"  # one at a time with the lean step: the same MuJoCo states, so the same records
    assert main(shipped_args(lean, "--batch-size", "1")) == 0
    assert (lean / "episodes.jsonl").read_bytes() == (one_at_a_time / "episodes.jsonl").read_bytes()
    assert_same_runs(one_at_a_time, lean, exact=True)
    four = tmp_path / "four"  # six cells of one task: a batch of four, then two
    assert main(shipped_args(four, "--batch-size", "4")) == 0
    assert_same_runs(one_at_a_time, four)  # the same records (appended as each episode ends) and renders
    with lanes_swapped(monkeypatch):  # the same check on lanes that plan each other's chunks
        assert main(shipped_args(tmp_path / "swapped", "--batch-size", "4")) == 0
    with pytest.raises(AssertionError):
        assert_same_runs(one_at_a_time, tmp_path / "swapped")
    # resuming a run with another batch size completes it without repeating a cell
    partial = tmp_path / "partial"
    assert main(shipped_args(partial, "--batch-size", "2", "--videos", "0")) == 0
    lines = (partial / "episodes.jsonl").read_text().splitlines()
    (partial / "episodes.jsonl").write_text("\n".join(lines[:1]) + "\n")
    assert main(shipped_args(partial, "--batch-size", "4", "--videos", "0")) == 0
    assert records(partial) == records(one_at_a_time)
    summary = json.loads((four / "summary.json").read_text())
    assert summary["settings"]["batch_size"] == 4 and summary["num_episodes"] == 6


@pytest.mark.sim
@pytest.mark.slow
def test_batched_workers_give_the_same_records(one_at_a_time, tmp_path):
    """Two spawned workers, lock-step batches of two: the check of assert_same_runs, which the batch-size test
    shows failing on swapped lanes."""
    pooled = tmp_path / "pooled"
    assert main(shipped_args(pooled, "--batch-size", "2", "--workers", "2")) == 0
    assert_same_runs(one_at_a_time, pooled)
    assert len(read_records(pooled / "episodes.jsonl")) == 6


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


LIBERO_CKPT = REPO / "checkpoints" / "libero_reference.ckpt"
# the shipped LIBERO reference solves the first (at step 142 of trial 0) and fails the second (libero_docs: its
# spatial tasks stay near 20%); 150 steps for both suites keep the episodes short
LIBERO_SHIPPED_TASKS = ["pick_up_the_milk_and_place_it_in_the_basket",
                        "pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate"]


@pytest.mark.sim
@pytest.mark.slow
def test_liberoplus_lock_step_records_equal_one_at_a_time_records(tmp_path, monkeypatch):
    """The shipped LIBERO reference on two base tasks of two suites (two scenes), one succeeding and one failing:
    lock-step lanes with the lean step give the records and renders of one-at-a-time episodes with robosuite's
    step (equivalence.py), and so do two spawned workers; the same check fails on lanes that swap their plans."""
    from scvc_testing import missing_extra

    from scvc_lightning.sim.liberoplus.installation import LiberoPlusMissingError, ensure_liberoplus

    try:
        ensure_liberoplus()
    except LiberoPlusMissingError as exc:
        missing_extra("liberoplus", str(exc))  # skips with the reason, fails under CI
    config = REPO / "configs" / "eval_liberoplus.yaml"
    args = ["eval", "--config", str(config), "--ckpt", str(LIBERO_CKPT), "--tasks", *LIBERO_SHIPPED_TASKS,
            "--trials", "1", "--max-steps", "150", "--num-execute-steps", "8", "--videos", "2", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "one"), "--env-step", "robosuite"]) == 0
    assert outcomes(tmp_path / "one") == [(False, 150), (True, 142)]  # sorted by task: bowl, milk
    import scvc_lightning.sim.liberoplus.env as libero_env

    built = []
    make = libero_env.make_liberoplus_env
    monkeypatch.setattr(libero_env, "make_liberoplus_env", lambda name, **kw: built.append(name) or make(name, **kw))
    assert main([*args, "--out", str(tmp_path / "lanes"), "--batch-size", "2"]) == 0
    assert sorted(built) == sorted(LIBERO_SHIPPED_TASKS)  # one env per task, kept by its lane
    monkeypatch.undo()
    assert_same_runs(tmp_path / "one", tmp_path / "lanes")
    with lanes_swapped(monkeypatch):
        assert main([*args, "--out", str(tmp_path / "swapped"), "--batch-size", "2"]) == 0
    with pytest.raises(AssertionError):
        assert_same_runs(tmp_path / "one", tmp_path / "swapped")
    # two spawned workers, one task each, one at a time
    assert main([*args, "--out", str(tmp_path / "workers"), "--workers", "2"]) == 0
    assert_same_runs(tmp_path / "one", tmp_path / "workers")
    summary = json.loads((tmp_path / "lanes" / "summary.json").read_text())
    assert summary["settings"]["batch_size"] == 2 and summary["num_episodes"] == 2
