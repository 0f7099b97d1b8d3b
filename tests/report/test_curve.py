"""`scvc report curve`: one point per evaluation directory, at its checkpoint's step, with the Wilson interval."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from scvc_lightning.commands.report import curve as curve_command
from scvc_lightning.evaluation.records import EpisodeRecord, append_record, wilson_interval


def _eval_dir(root: Path, step: int, outcomes: list[bool], bucket: str = "nominal") -> Path:
    """What `scvc eval` leaves: eval_config.json naming a checkpoint, and one record per episode."""
    ckpt = root / f"step={step}.ckpt"
    torch.save({"global_step": step, "state_dict": {}}, ckpt)
    out = root / f"eval_{step}"
    out.mkdir()
    (out / "eval_config.json").write_text(json.dumps({"config": {}, "ckpt": {"path": str(ckpt), "sha256": "x"}}))
    for trial, success in enumerate(outcomes):
        append_record(out / "episodes.jsonl", EpisodeRecord(
            task_id="Lift_nominal", env_task="Lift", camera=[0, 0, 100, 0, 0], bucket=bucket, trial=trial,
            seed=trial, success=success, steps=40))
    return out


def test_points_sit_at_the_checkpoint_step_with_the_pooled_rate_and_wilson_bounds(tmp_path, capsys):
    late = _eval_dir(tmp_path, 2000, [True] * 41 + [False] * 9)
    early = _eval_dir(tmp_path, 500, [True] * 3 + [False] * 17)
    out = tmp_path / "fig" / "curve.png"
    assert curve_command.main([str(late), str(early), "--out", str(out), "--target", "0.8"]) == 0
    assert out.stat().st_size > 10_000  # a rendered figure, not an empty canvas
    points = json.loads(out.with_suffix(".json").read_text())
    assert [p["step"] for p in points] == [500, 2000]  # sorted by step, whatever the argument order
    low, high = wilson_interval(41, 50)
    assert points[1]["success"] == {"successes": 41, "trials": 50, "rate": 0.82, "low": low, "high": high}
    # by hand: z = 1.96, centre (0.82 + z^2/100) / (1 + z^2/50) = 0.7972, half-width 0.1051
    assert (low, high) == (pytest.approx(0.6921, abs=2e-4), pytest.approx(0.9023, abs=2e-4))
    table = capsys.readouterr().out
    assert "| 2000 | 41/50 (82%) |" in table and "| 500 | 3/20 (15%) |" in table


def test_a_directory_without_the_bucket_or_the_checkpoint_is_refused_by_name(tmp_path, capsys):
    other = _eval_dir(tmp_path, 100, [True], bucket="c2_azimuth/interp")
    assert curve_command.main([str(other), "--out", str(tmp_path / "c.png")]) == 2
    assert "no episodes in bucket 'nominal'" in capsys.readouterr().err
    (tmp_path / "step=100.ckpt").unlink()
    assert curve_command.main([str(other), "--out", str(tmp_path / "c.png"), "--bucket", "c2_azimuth/interp"]) == 2
    assert "is gone" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        curve_command.main([str(other), "--out", str(tmp_path / "c.png"), "--target", "80"])
