"""`scvc report wrong-coordinate`: each arm's configs and fit arguments, the guard cap, the verdict, plot-only."""

from __future__ import annotations

import json

import pytest
import yaml

from scvc_lightning.report import wrong_coordinate as W
from scvc_lightning.report.guard import load_guard_runs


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
            c["init_args"]["max_batches"] = 2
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


def test_plot_only_reads_the_recorded_runs(tiny_runs, tmp_path, capsys):
    entries = [{"arm": arm, "log_dirs": [str(tiny_runs[name]["dir"] / "version_0")]}
               for arm, name in (("method", "selective"), ("wrong_coordinate", "wrong"))]
    (tmp_path / "summary.json").write_text(json.dumps({"arms": entries}))
    figure = tmp_path / "guard.png"
    rc = W.main(["--out-root", str(tmp_path), "--plot-only", "--figure", str(figure)])
    assert rc in (0, 1) and figure.stat().st_size > 0
    summary = json.loads((tmp_path / "summary.json").read_text())["arms"]
    for entry, name in zip(summary, ("selective", "wrong")):
        (run,) = load_guard_runs([tiny_runs[name]["dir"] / "version_0"])
        assert entry["last_guard"] == pytest.approx(run.last) and entry["reference"] == pytest.approx(run.reference)
    assert ("AS PREDICTED" if rc == 0 else "NOT AS PREDICTED") in capsys.readouterr().out
    assert W.main(["--out-root", str(tmp_path / "none"), "--plot-only"]) == 2
