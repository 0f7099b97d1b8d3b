"""`scvc report wrong-coordinate`: each arm's configs and fit arguments, the guard cap, the verdict, plot-only."""

from __future__ import annotations

import json

import pytest
import yaml

from scvc_lightning.commands.report import wrong_coordinate as wrong_coordinate_command
from scvc_lightning.report import wrong_coordinate as W
from scvc_lightning.report.guard_dashboard import load_guard_runs


def test_each_arm_is_the_method_config_then_its_overlay(repo_root):
    configs = repo_root / "configs"
    assert W.arm_configs(configs, "method") == [configs / "method.yaml"]
    assert W.arm_configs(configs, "control") == [configs / "method.yaml", configs / "arms" / "control.yaml"]
    assert W.arm_configs(configs, "wrong_coordinate") == [configs / "method.yaml",
                                                          configs / "arms" / "wrong_coordinate.yaml"]
    assert all(c.is_file() for arm in W.ARMS for c in W.arm_configs(configs, arm))


def test_fit_args_override_only_length_and_interval(tmp_path):
    args = W.fit_args(tmp_path / "shards", 250, 50)
    assert args[args.index("--trainer.max_steps") + 1] == "250"
    assert args[args.index("--trainer.val_check_interval") + 1] == "50"
    assert [a for a in args if a.startswith("--model")] == []  # the lambda ramp and the arm stay as configured


def test_the_guard_cap_changes_only_that_callback_argument(repo_root, tmp_path, monkeypatch):
    """run_arm's fit: the arm's configs, then (with a cap) their callbacks with only the guard's max_batches set."""
    import subprocess

    from scvc_lightning import fitting

    ran = []
    monkeypatch.setattr(fitting.subprocess, "run",
                        lambda cmd, **kwargs: ran.append((cmd, kwargs)) or subprocess.CompletedProcess(cmd, 0))
    configs = W.arm_configs(repo_root / "configs", "wrong_coordinate")
    with pytest.raises(RuntimeError, match="wrote no logger directory"):  # nothing ran, so no logs
        W.run_arm("wrong_coordinate", configs, tmp_path / "shards", tmp_path, 250, 50, 2)
    (cmd, kwargs), = ran
    assert cmd[1:4] == ["-m", "scvc_lightning.cli", "fit"] and kwargs["cwd"] == tmp_path
    overlay_path = tmp_path / "configs" / "wrong_coordinate.yaml"
    assert cmd[4:10] == ["--config", str(configs[0]), "--config", str(configs[1]), "--config", str(overlay_path)]
    assert cmd[10:] == W.fit_args(tmp_path / "shards", 250, 50)
    original = yaml.safe_load(configs[0].read_text())["trainer"]["callbacks"]
    for c in original:
        if c["class_path"] == W.GUARD_CLASS:
            c.setdefault("init_args", {})["max_batches"] = 2
    assert yaml.safe_load(overlay_path.read_text()) == {"trainer": {"callbacks": original}}
    ran.clear()
    with pytest.raises(RuntimeError, match="wrote no logger directory"):
        W.run_arm("method", configs[:1], tmp_path / "shards", tmp_path, 250, 50, None)  # no cap: no overlay
    assert "--config" not in ran[0][0][6:]


def test_verdict_needs_a_fall_below_both_arms_and_the_start():
    ok, _ = W.verdict({"method": 0.76, "control": 0.76, "wrong_coordinate": 0.66},
                      {"method": 0.72, "control": 0.72, "wrong_coordinate": 0.73})
    assert ok
    not_below, text = W.verdict({"method": 0.6, "control": 0.76, "wrong_coordinate": 0.66},
                                {"method": 0.72, "control": 0.72, "wrong_coordinate": 0.73})
    assert not not_below and "NOT" in text
    rose, _ = W.verdict({"method": 0.9, "control": 0.9, "wrong_coordinate": 0.8},
                        {"method": 0.72, "control": 0.72, "wrong_coordinate": 0.7})
    assert not rose


def write_guard_log(log_dir, values, reference):
    """A CSVLogger metrics.csv holding a known guard series (one evaluation every 50 steps)."""
    log_dir.mkdir(parents=True)
    lines = ["step,guard/covariant_ratio,guard/covariant_ratio/sigma_0.5,guard/reference"]
    lines += [f"{50 * (i + 1)},{v},{v},{reference}" for i, v in enumerate(values)]
    (log_dir / "metrics.csv").write_text("\n".join(lines) + "\n")
    return log_dir


def recorded_arms(root, series: dict) -> None:
    """summary.json of arms whose guard series are ``series`` (arm -> values), as a training run would leave it."""
    entries = [{"arm": arm, "log_dirs": [str(write_guard_log(root / "runs" / arm / "version_0", values, 1 / 9))]}
               for arm, values in series.items()]
    (root / "summary.json").write_text(json.dumps({"arms": entries}))


@pytest.mark.parametrize("series, rc, message", [
    # the prediction: wrong coordinate falls from its start to below both other arms
    ({"method": [0.98, 0.97], "control": [0.99, 0.98], "wrong_coordinate": [0.95, 0.30]}, 0,
     "AS PREDICTED: wrong_coordinate ends at 0.300 (first 0.950); method at 0.970, control at 0.980: it falls "
     "below both"),
    # below both, but it rose from its start
    ({"method": [0.9, 0.9], "control": [0.9, 0.9], "wrong_coordinate": [0.2, 0.4]}, 1,
     "NOT AS PREDICTED: wrong_coordinate ends at 0.400 (first 0.200)"),
    # it fell, but the control ends lower still
    ({"method": [0.9, 0.9], "control": [0.9, 0.45], "wrong_coordinate": [0.95, 0.5]}, 1,
     "NOT AS PREDICTED: wrong_coordinate ends at 0.500 (first 0.950)"),
    # a tie with an arm is not below it
    ({"method": [0.9, 0.5], "wrong_coordinate": [0.95, 0.5]}, 1, "NOT AS PREDICTED"),
    # only one arm: nothing to compare, no verdict
    ({"wrong_coordinate": [0.95, 0.3]}, 0, None),
])
def test_plot_only_exit_code_is_the_verdict_on_the_recorded_series(tmp_path, capsys, series, rc, message):
    recorded_arms(tmp_path, series)
    figure = tmp_path / "guard.png"
    assert wrong_coordinate_command.main(["--out-root", str(tmp_path), "--plot-only", "--figure", str(figure)]) == rc
    out = capsys.readouterr().out
    assert figure.stat().st_size > 0
    if message is None:
        assert "PREDICTED" not in out
    else:
        assert message in out
    summary = json.loads((tmp_path / "summary.json").read_text())["arms"]
    assert [e["arm"] for e in summary] == list(series)
    for entry, values in zip(summary, series.values()):
        assert entry["first_guard"] == values[0] and entry["last_guard"] == values[-1]
        assert entry["last_step"] == 50 * len(values) and entry["reference"] == pytest.approx(1 / 9)


def test_plot_only_reads_the_recorded_runs(tiny_runs, tmp_path, capsys):
    entries = [{"arm": arm, "log_dirs": [str(tiny_runs[name]["dir"] / "version_0")]}
               for arm, name in (("method", "selective"), ("wrong_coordinate", "wrong"))]
    (tmp_path / "summary.json").write_text(json.dumps({"arms": entries}))
    figure = tmp_path / "guard.png"
    rc = wrong_coordinate_command.main(["--out-root", str(tmp_path), "--plot-only", "--figure", str(figure)])
    assert figure.stat().st_size > 0
    (method,) = load_guard_runs([tiny_runs["selective"]["dir"] / "version_0"])
    (wrong,) = load_guard_runs([tiny_runs["wrong"]["dir"] / "version_0"])
    # two training steps decide nothing about Proposition 2, so the exit code is the one the module docstring's rule
    # gives on these logs: 0 when wrong_coordinate ends below the method and below its own first value, else 1
    predicted = wrong.last < method.last and wrong.last < float(wrong.values[0])
    assert rc == (0 if predicted else 1)
    assert ("AS PREDICTED" if predicted else "NOT AS PREDICTED") in capsys.readouterr().out
    summary = json.loads((tmp_path / "summary.json").read_text())["arms"]
    for entry, run in zip(summary, (method, wrong)):
        assert entry["last_guard"] == pytest.approx(run.last) and entry["reference"] == pytest.approx(run.reference)
    assert wrong_coordinate_command.main(["--out-root", str(tmp_path / "none"), "--plot-only"]) == 2
