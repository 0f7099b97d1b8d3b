"""`scvc report wrong-coordinate`: the derived configs, the fit commands, the verdict and the plot-only path."""

from __future__ import annotations

import json

import pytest
import yaml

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
    assert W.main(["--out-root", str(tmp_path), "--plot-only", "--figure", str(figure)]) == rc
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
    rc = W.main(["--out-root", str(tmp_path), "--plot-only", "--figure", str(figure)])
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
    assert W.main(["--out-root", str(tmp_path / "none"), "--plot-only"]) == 2
