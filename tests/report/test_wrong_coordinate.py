"""`scvc report wrong-coordinate`: the derived configs, the fit commands, the verdict and the plot-only path."""

from __future__ import annotations

import json

import pytest
import yaml

from scvc_lightning.commands.report import wrong_coordinate as wrong_coordinate_command
from scvc_lightning.report import wrong_coordinate as W
from scvc_lightning.report.guard import load_guard_runs


def test_derived_config_changes_only_the_guard_batch_cap(repo_root, tmp_path):
    shipped = repo_root / "configs" / "wrong_coordinate.yaml"
    assert W.derived_config(shipped, tmp_path / "x.yaml", None) == shipped  # nothing to change: the config itself
    derived = yaml.safe_load(W.derived_config(shipped, tmp_path / "wc.yaml", 2).read_text())
    original = yaml.safe_load(shipped.read_text())
    guards = [c for c in derived["trainer"]["callbacks"] if c["class_path"] == W.GUARD_CLASS]
    assert guards[0]["init_args"] == {**guards[0]["init_args"], "max_batches": 2}
    for c in original["trainer"]["callbacks"]:
        if c["class_path"] == W.GUARD_CLASS:
            c["init_args"]["max_batches"] = 2
    assert derived == original
    (tmp_path / "noguard.yaml").write_text("trainer:\n  callbacks: []\n")
    with pytest.raises(ValueError, match="CovariantGuard"):
        W.derived_config(tmp_path / "noguard.yaml", tmp_path / "out.yaml", 2)


def test_fit_command_overrides_only_length_and_interval(tmp_path):
    cmd = W.fit_command(tmp_path / "m.yaml", tmp_path / "shards", 250, 50)
    assert cmd[cmd.index("--trainer.max_steps") + 1] == "250"
    assert cmd[cmd.index("--trainer.val_check_interval") + 1] == "50"
    assert [a for a in cmd if a.startswith("--model")] == []  # the lambda ramp and the arm stay as configured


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
    rc = wrong_coordinate_command.main(["--out-root", str(tmp_path), "--plot-only", "--figure", str(figure)])
    assert rc in (0, 1) and figure.stat().st_size > 0
    summary = json.loads((tmp_path / "summary.json").read_text())["arms"]
    for entry, name in zip(summary, ("selective", "wrong")):
        (run,) = load_guard_runs([tiny_runs[name]["dir"] / "version_0"])
        assert entry["last_guard"] == pytest.approx(run.last) and entry["reference"] == pytest.approx(run.reference)
    assert ("AS PREDICTED" if rc == 0 else "NOT AS PREDICTED") in capsys.readouterr().out
    assert wrong_coordinate_command.main(["--out-root", str(tmp_path / "none"), "--plot-only"]) == 2
