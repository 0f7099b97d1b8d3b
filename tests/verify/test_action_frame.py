"""Assumption 1: base-frame actions fit a scaled identity; camera-frame actions fail the check."""

import math

import numpy as np
import pytest

from scvc_lightning.verify.action_frame import ActionFrameThresholds, fit_action_frame, load_rows, rotation_angle_deg
from scvc_lightning.commands.verify import main

GAIN = 86.0  # action units per metre (method-notes)


def rot(axis, deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    i, j = [k for k in range(3) if k != axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


# An agentview-like camera: looking at the robot from the front and above (yaw 90, pitch 35 degrees).
CAMERA = rot(0, 35.0) @ rot(2, 90.0)


def base_frame_rows(num=400, seed=0, noise=0.05):
    rng = np.random.default_rng(seed)
    d = rng.normal(scale=0.01, size=(num, 3))  # ~1 cm end-effector steps
    a = GAIN * d + noise * rng.normal(size=(num, 3))
    return a, d


def test_scaled_identity_passes_and_recovers_the_gain():
    a, d = base_frame_rows()
    fit = fit_action_frame(a, d)
    assert fit.passed(), fit.failures()
    assert fit.scale == pytest.approx(GAIN, rel=0.02)
    assert fit.rotation_deg < 1.0 and fit.off_diagonal_fraction < 1e-3
    assert np.all(fit.axis_correlation > 0.95)


def test_camera_frame_actions_fail_with_the_camera_rotation():
    a, d = base_frame_rows()
    fit = fit_action_frame(a @ CAMERA.T, d)  # actions re-expressed in the camera frame: a_cam = R_cam a_base
    assert not fit.passed()
    expected = rotation_angle_deg(CAMERA)
    assert fit.rotation_deg == pytest.approx(expected, abs=1.0)
    assert fit.off_diagonal_fraction > 0.3
    assert any("rotated" in f for f in fit.failures())


def test_small_rotation_is_within_the_threshold_and_a_large_one_is_not():
    a, d = base_frame_rows()
    assert fit_action_frame(a @ rot(2, 5.0).T, d).passed()
    small = fit_action_frame(a @ rot(2, 15.0).T, d)
    assert not small.passed() and small.rotation_deg == pytest.approx(15.0, abs=0.5)


def test_reflection_and_anisotropy_fail():
    a, d = base_frame_rows()
    assert not fit_action_frame(a * np.array([1.0, -1.0, 1.0]), d).proper
    stretched = fit_action_frame(a * np.array([1.0, 1.0, 4.0]), d)
    assert stretched.anisotropy == pytest.approx(4.0, rel=0.05)
    assert not stretched.passed() and stretched.passed(ActionFrameThresholds(max_anisotropy=5.0))


def test_bad_inputs_name_the_problem():
    a, d = base_frame_rows()
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        fit_action_frame(np.zeros((20, 7)), d[:20])
    with pytest.raises(ValueError, match="rows"):
        fit_action_frame(a[:30], d[:40])
    planar = d.copy()
    planar[:, 2] = 0.0
    with pytest.raises(ValueError, match="span"):
        fit_action_frame(a, planar)


def write_episode(path, actions, proprio):
    from scvc_lightning.sim.episodes import Episode, save_episode

    t = actions.shape[0]
    save_episode(path, Episode(
        task="Lift", language="lift the red cube", kind="demo", index=0, seed=0, noise_std=0.0, discount=0.99,
        success=True, states=np.zeros((t + 1, 5)), actions=actions.astype(np.float32),
        proprio=proprio.astype(np.float32), rewards=np.zeros(t, np.float32), env_rewards=np.zeros(t, np.float32),
        successes=np.zeros(t + 1, bool), values=np.zeros(t, np.float32)))


def episode_arrays(rotation=np.eye(3), seed=0, num=120):
    rng = np.random.default_rng(seed)
    d = rng.normal(scale=0.01, size=(num, 3))
    proprio = np.zeros((num + 1, 8))
    proprio[1:, :3] = np.cumsum(d, 0)
    actions = np.zeros((num, 7))
    actions[:, :3] = (GAIN * d + 0.05 * rng.normal(size=d.shape)) @ rotation.T
    return actions, proprio


def test_cli_on_episode_files_passes_for_base_frame_and_fails_for_camera_frame(tmp_path, capsys):
    base, cam = tmp_path / "base", tmp_path / "camera"
    for i in range(2):
        write_episode(base / f"Lift_demo_{i:05d}.npz", *episode_arrays(seed=i))
        write_episode(cam / f"Lift_demo_{i:05d}.npz", *episode_arrays(CAMERA, seed=i))
    assert main(["action-frame", str(base)]) == 0
    assert "PASS" in capsys.readouterr().out
    assert main(["action-frame", str(cam)]) == 1
    assert "FAIL" in capsys.readouterr().out
    assert main(["action-frame", str(tmp_path / "nowhere")]) == 2


def test_shard_rows_sum_the_chunk_against_the_k_step_displacement(tmp_path):
    from scvc_lightning.data.samples import encode_sample
    from scvc_lightning.data.shards import update_index, write_shard_atomic

    rng = np.random.default_rng(0)
    chunk, samples, truth = 4, [], []
    for i in range(24):
        steps = rng.normal(scale=0.01, size=(chunk, 3))
        proprio = rng.normal(size=8)
        future = proprio.copy()
        future[:3] += steps.sum(0)
        actions = np.zeros((chunk, 7))
        actions[:, :3] = GAIN * steps @ CAMERA.T
        truth.append((actions[:, :3].sum(0), steps.sum(0)))
        image = np.zeros((8, 8, 3), np.uint8)
        meta = {"task": "Lift", "language": "lift", "episode": i, "timestep": 0, "kind": "rollout", "split": "train",
                "camera_nominal": [0, 0, 100, 0, 0], "camera_perturbed": None}
        samples.append(encode_sample(f"s{i:03d}", nominal_current=image, nominal_future=image, proprio=proprio,
                                     proprio_future=future, actions=actions, value=0.0, meta=meta))
    update_index(tmp_path, write_shard_atomic(tmp_path / "train-0000.tar", samples, "train"))
    a, d, kind = load_rows([tmp_path])
    assert kind == "shards" and a.shape == (24, 3)
    np.testing.assert_allclose(a, np.stack([t[0] for t in truth]), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(d, np.stack([t[1] for t in truth]), atol=1e-6)
    fit = fit_action_frame(a, d)
    assert fit.rotation_deg == pytest.approx(rotation_angle_deg(CAMERA), abs=1.0) and not fit.passed()


def weakly_excited_rows(num=600, seed=0, response_noise=0.008, weak_std=0.5):
    """Demo-like data: y barely commanded, the displacement carries response noise (contacts, lag)."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(num, 3)) * np.array([5.0, weak_std, 5.0])
    d = a / GAIN + rng.normal(scale=response_noise, size=(num, 3))
    return a, d


def test_poorly_excited_base_frame_data_is_inconclusive_not_passed():
    from scvc_lightning.verify.action_frame import INCONCLUSIVE, assess

    a, d = weakly_excited_rows()
    result = assess(a, d)
    # the forward fit attenuates the weak axis (errors in the regressor) and fails on anisotropy alone ...
    assert not result.forward.passed() and result.forward.anisotropy > 2.0
    assert result.forward.rotation_deg < 10.0
    # ... while the reverse fit is unbiased there: its y gain brackets the true one with the forward gain
    low, high = result.gain_brackets[1]
    assert low < 0.6 * GAIN and high > 0.8 * GAIN
    assert result.verdict == INCONCLUSIVE and result.condition_number > 50
    assert any("poorly excited" in r for r in result.reasons)


def test_camera_frame_and_truly_anisotropic_data_fail_even_when_poorly_excited():
    from scvc_lightning.verify.action_frame import FAIL, PASS, assess

    a, d = weakly_excited_rows()
    assert assess(a @ CAMERA.T, d).verdict == FAIL  # a rotation is never excused
    a, d = base_frame_rows()
    assert assess(a, d).verdict == PASS
    stretched = assess(a * np.array([1.0, 1.0, 4.0]), d)  # well excited and really 4x on z: the brackets disagree
    assert stretched.verdict == FAIL and any("no common scale" in r for r in stretched.reasons)


def test_response_fit_inverts_the_known_gain():
    from scvc_lightning.verify.action_frame import response_fit

    rng = np.random.default_rng(1)
    a = rng.uniform(-0.5, 0.5, size=(300, 3))
    true = GAIN * rot(2, 20.0)  # a = M d  <=>  d = M^-1 a
    d = a @ np.linalg.inv(true).T + 0.01
    fit = response_fit(a, d)
    np.testing.assert_allclose(fit.matrix, true, atol=1e-8)
    np.testing.assert_allclose(fit.intercept, -true @ np.full(3, 0.01), atol=1e-8)
    assert fit.rotation_deg == pytest.approx(20.0, abs=1e-6)


def test_lagged_episode_fit_recovers_a_one_step_controller_lag(tmp_path):
    rng = np.random.default_rng(0)
    num = 150
    actions = np.zeros((num, 7))
    actions[:, :3] = rng.uniform(-0.5, 0.5, size=(num, 3))
    steps = np.zeros((num, 3))
    steps[1:] = actions[:-1, :3] / GAIN  # command t moves the arm during step t+1
    proprio = np.zeros((num + 1, 8))
    proprio[1:, :3] = np.cumsum(steps, 0)
    write_episode(tmp_path / "Lift_demo_00000.npz", actions, proprio)
    a0, d0, _ = load_rows([tmp_path], lag=0)
    assert not fit_action_frame(a0, d0).passed()
    a1, d1, _ = load_rows([tmp_path], lag=1)
    assert a1.shape == (num - 1, 3)
    fit = fit_action_frame(a1, d1)
    assert fit.passed() and fit.scale == pytest.approx(GAIN, rel=1e-6)
    with pytest.raises(ValueError, match="lag"):
        load_rows([tmp_path], lag=-1)


def test_shards_sum_only_the_executed_actions_of_padded_chunks(tmp_path):
    from scvc_lightning.data.samples import encode_sample
    from scvc_lightning.data.shards import update_index, write_shard_atomic
    from scvc_lightning.verify.action_frame import shard_rows

    rng = np.random.default_rng(0)
    chunk, samples, expected = 8, [], []
    for i in range(12):
        executed = chunk if i % 3 else 3  # every third sample sits 3 steps before its episode's end
        steps = rng.normal(scale=0.01, size=(executed, 3))
        actions = np.zeros((chunk, 7))
        actions[:executed, :3] = GAIN * steps
        actions[executed:, :3] = actions[executed - 1, :3]  # the renderer's padding: the last action repeated
        proprio = rng.normal(size=8)
        future = proprio.copy()
        future[:3] += steps.sum(0)
        expected.append(actions[:executed, :3].sum(0))
        image = np.zeros((8, 8, 3), np.uint8)
        meta = {"task": "Lift", "language": "lift", "episode": i, "timestep": 40, "future_timestep": 40 + executed,
                "kind": "rollout", "split": "train", "camera_nominal": [0, 0, 100, 0, 0], "camera_perturbed": None}
        samples.append(encode_sample(f"s{i:03d}", nominal_current=image, nominal_future=image, proprio=proprio,
                                     proprio_future=future, actions=actions, value=0.0, meta=meta))
    update_index(tmp_path, write_shard_atomic(tmp_path / "train-0000.tar", samples, "train"))
    notes = []
    a, d = shard_rows(tmp_path, notes=notes)
    np.testing.assert_allclose(a, np.stack(expected), rtol=1e-5, atol=1e-5)
    assert "4 of 12" in notes[0]
    padded, _ = shard_rows(tmp_path, executed_only=False)
    assert not np.allclose(padded[0], a[0])  # the padded sum counts actions that never ran


def test_shipped_demo_shards_are_inconclusive_with_exit_code_3(repo_root, capsys):
    assert main(["action-frame", str(repo_root / "shards")]) == 3
    out = capsys.readouterr().out
    assert "VERDICT: INCONCLUSIVE" in out and "condition number" in out
    assert main(["action-frame", str(repo_root / "shards"), "--probe", "Lift"]) == 2


@pytest.mark.sim
def test_real_osc_controller_probe_passes_camera_frame_fails_and_base_rotation_is_world_frame():
    """Random OSC_POSE commands on robosuite Lift: base-frame pass; a camera-frame re-expression fails; with the
    base yawed 45 deg robosuite 1.4's OSC deltas stay world-frame (measured; see the module docstring)."""
    from scvc_lightning.verify.action_frame import run_probe

    level, yawed = run_probe("Lift", num_episodes=3, num_steps=60, seed=0, base_yaws_deg=(0.0, 45.0))
    assert level.base_fit.passed(), level.base_fit.failures()
    assert level.frames() == ["base", "world"]
    assert 60.0 < level.base_fit.scale < 200.0  # ~1 cm per unit command per 50 ms step (about 120 at +-0.5)
    camera = fit_action_frame(level.actions @ CAMERA.T, level.base_displacements)
    assert not camera.passed() and camera.rotation_deg == pytest.approx(rotation_angle_deg(CAMERA), abs=10.0)
    assert yawed.world_fit.passed() and yawed.frames() == ["world"]
    assert yawed.base_fit.rotation_deg == pytest.approx(45.0, abs=10.0)
    assert yawed.base_fit.scale == pytest.approx(level.base_fit.scale, rel=0.15)
