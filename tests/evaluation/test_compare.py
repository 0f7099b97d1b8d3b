"""Episode records (round trip, kill tolerance, duplicates) and ``scvc compare`` on hand-made result sets."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.stats import binomtest

from scvc_lightning.cameras import CameraParams
from scvc_lightning.commands import compare as compare_command
from scvc_lightning.evaluation import compare
from scvc_lightning.evaluation.records import (
    DuplicateCellError,
    EpisodeRecord,
    RecordError,
    TruncatedRecordWarning,
    append_record,
    done_cells,
    make_task_id,
    read_records,
    summarise,
)
from scvc_lightning.report.forest import forest_figure
from scvc_lightning.report.tables import format_delta

NOMINAL = [0.0, 0.0, 100.0, 0.0, 0.0]


def _rec(task: str, camera, bucket: str, trial: int, success: bool, seed: int | None = None, **extras):
    return EpisodeRecord(
        task_id=make_task_id(task, camera), env_task=task, camera=list(camera), bucket=bucket, trial=trial,
        seed=1000 + trial if seed is None else seed, success=success, steps=40, extras=dict(extras),
    )


# ------------------------------------------------------------------------------------------------------ records


def test_make_task_id_follows_the_official_naming():
    assert make_task_id("Lift", [30, 0, 100, 0, 0]) == "Lift_view_30_0_100_0_0"
    assert make_task_id("Lift", CameraParams(azimuth=-30, elevation=15, scale=150, endpoint_yaw=-10)) == (
        "Lift_view_330_15_150_350_0"
    )
    assert make_task_id("Lift", [12.5, 0, 100, 0, 0]) == "Lift_view_12.5_0_100_0_0"
    with pytest.raises(ValueError, match="5 numbers"):
        make_task_id("Lift", [30, 0, 100])


def test_records_round_trip(tmp_path):
    path = tmp_path / "run" / "episodes.jsonl"  # the folder is created on first append
    written = [_rec("Lift", [30, 0, 100, 0, 0], "c2_azimuth/extrap", t, t % 2 == 0, note={"a": [1, 2]})
               for t in range(3)]
    written.append(_rec("Lift", NOMINAL, "nominal", 0, True))
    for rec in written:
        append_record(path, rec)
    assert path.read_bytes().count(b"\n") == 4
    assert read_records(path) == written
    assert done_cells(path) == {("Lift_view_30_0_100_0_0", 0), ("Lift_view_30_0_100_0_0", 1),
                                ("Lift_view_30_0_100_0_0", 2), ("Lift_view_0_0_100_0_0", 0)}
    assert done_cells(tmp_path / "absent.jsonl") == set()


def test_truncated_last_line_is_reported_and_repaired(tmp_path):
    path = tmp_path / "episodes.jsonl"
    for t in range(3):
        append_record(path, _rec("Lift", NOMINAL, "nominal", t, True))
    line = _rec("Lift", NOMINAL, "nominal", 3, False).to_json().encode()
    with open(path, "ab") as handle:
        handle.write(line[: len(line) // 2])  # the run was killed mid-write
    with pytest.warns(TruncatedRecordWarning, match=r"episodes.jsonl:4"):
        records = read_records(path)
    assert [r.trial for r in records] == [0, 1, 2]
    with pytest.warns(TruncatedRecordWarning):
        assert done_cells(path) == {("Lift_view_0_0_100_0_0", t) for t in range(3)}
    # Resuming appends the lost episode; the cut-off bytes go and the file is clean again.
    with pytest.warns(TruncatedRecordWarning, match="dropping"):
        append_record(path, _rec("Lift", NOMINAL, "nominal", 3, False))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert [r.trial for r in read_records(path)] == [0, 1, 2, 3]


def test_complete_last_line_without_newline_is_kept(tmp_path):
    path = tmp_path / "episodes.jsonl"
    path.write_text(_rec("Lift", NOMINAL, "nominal", 0, True).to_json())  # e.g. written by hand
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(read_records(path)) == 1
        append_record(path, _rec("Lift", NOMINAL, "nominal", 1, True))
        assert [r.trial for r in read_records(path)] == [0, 1]


def test_kill_mid_run_loses_at_most_the_line_being_written(tmp_path):
    path = tmp_path / "episodes.jsonl"
    writer = (
        "import sys\n"
        "from scvc_lightning.evaluation.records import EpisodeRecord, append_record\n"
        "for t in range(1_000_000):\n"
        "    append_record(sys.argv[1], EpisodeRecord('Lift_view_0_0_100_0_0', 'Lift', [0, 0, 100, 0, 0],\n"
        "                  'nominal', t, t, t % 3 == 0, 40, {'pad': 'x' * 2000}))\n"
    )
    process = subprocess.Popen([sys.executable, "-c", writer, str(path)])
    try:
        deadline = time.monotonic() + 30
        while (not path.exists() or path.stat().st_size < 200_000) and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncatedRecordWarning)
        records = read_records(path)
    assert len(records) >= 50
    assert [r.trial for r in records] == list(range(len(records)))  # contiguous: nothing lost but the tail


def test_duplicate_cells_are_refused(tmp_path):
    path = tmp_path / "episodes.jsonl"
    for success in (True, False):
        append_record(path, _rec("Lift", [30, 0, 100, 0, 0], "c2_azimuth/extrap", 2, success))
    expected = r"1 \(task_id, trial\) cells .*Lift_view_30_0_100_0_0.*lines \[1, 2\]"
    with pytest.raises(DuplicateCellError, match=expected):
        read_records(path)


def test_malformed_middle_line_and_inconsistent_task_are_refused(tmp_path):
    path = tmp_path / "bad.jsonl"
    good = _rec("Lift", NOMINAL, "nominal", 0, True).to_json()
    path.write_text(good + "\n{not json\n" + _rec("Lift", NOMINAL, "nominal", 1, True).to_json() + "\n")
    with pytest.raises(RecordError, match=r"bad.jsonl:2"):
        read_records(path)
    path.write_text(good + "\n" + _rec("Lift", NOMINAL, "c2_azimuth/in_dist", 1, True).to_json() + "\n")
    with pytest.raises(RecordError, match="bucket"):
        read_records(path)


@pytest.mark.parametrize(
    "change, match",
    [({"camera": [0, 0, 100]}, "camera"), ({"success": 1}, "success"), ({"trial": -1}, "trial"),
     ({"steps": True}, "steps"), ({"bucket": ""}, "bucket")],
)
def test_record_validation(change, match):
    data = _rec("Lift", NOMINAL, "nominal", 0, True).to_dict() | change
    with pytest.raises(RecordError, match=match):
        EpisodeRecord.from_dict(data)


def test_record_accepts_numpy_scalars_from_the_simulator():
    rec = EpisodeRecord("t", "Lift", np.array(NOMINAL), "nominal", np.int64(3), np.int64(7), np.bool_(True),
                        np.int32(40))
    assert (type(rec.trial), type(rec.success), type(rec.camera[0])) == (int, bool, float)
    assert EpisodeRecord.from_dict(json.loads(rec.to_json())) == rec


def test_record_fields_are_checked_by_name():
    data = _rec("Lift", NOMINAL, "nominal", 0, True).to_dict()
    data["reward"] = 1.0
    del data["seed"]
    with pytest.raises(RecordError, match=r"missing fields \['seed'\].*unknown fields \['reward'\].*extras"):
        EpisodeRecord.from_dict(data)


def test_summarise_counts_and_wilson():
    camera = [70, 0, 100, 0, 0]
    records = [_rec("A", camera, "c2_azimuth/extrap", t, t < 7) for t in range(10)]
    records += [_rec("B", camera, "c2_azimuth/extrap", t, True) for t in range(10)]
    records += [_rec("C", NOMINAL, "nominal", t, t == 0) for t in range(4)]
    summary = summarise(records)
    task_a = summary.tasks["A_view_70_0_100_0_0"].success
    assert (task_a.successes, task_a.trials, task_a.rate) == (7, 10, 0.7)
    ref = binomtest(7, 10).proportion_ci(method="wilson")
    assert (task_a.low, task_a.high) == (pytest.approx(ref.low), pytest.approx(ref.high))
    bucket = summary.buckets["c2_azimuth/extrap"]
    assert bucket.num_tasks == 2 and (bucket.success.successes, bucket.success.trials) == (17, 20)
    assert bucket.mean_task_rate == pytest.approx(0.85)
    ref = binomtest(17, 20).proportion_ci(method="wilson")
    assert (bucket.success.low, bucket.success.high) == (pytest.approx(ref.low), pytest.approx(ref.high))
    assert summary.buckets["nominal"].success.rate == 0.25


# ------------------------------------------------------------------------------------------------------ compare

# Hand-made runs, 4 trials per task. Per-task successes (control, method):
#   c2_azimuth/extrap: (1, 3), (2, 4), (3, 3) -> control 50.0 %, method 83.3 %, delta +33.33, d = (+50, +50, 0)
#   c2_azimuth/interp: (4, 2), (4, 3)         -> control 100.0 %, method 62.5 %, delta -37.5
#   nominal:           (4, 4), (4, 3)         -> control 100.0 %, method 87.5 %, delta -12.5
PLAN = {
    "c2_azimuth/extrap": [([70, 0, 100, 0, 0], "A", 1, 3), ([-70, 0, 100, 0, 0], "A", 2, 4),
                          ([72, 0, 100, 0, 0], "B", 3, 3)],
    "c2_azimuth/interp": [([25, 0, 100, 0, 0], "A", 4, 2), ([-25, 0, 100, 0, 0], "B", 4, 3)],
    "nominal": [(NOMINAL, "A", 4, 4), (NOMINAL, "B", 4, 3)],
}
NUM_TRIALS = 4


def _write_run(directory: Path, arm: int, skip: set | None = None, extra: list | None = None,
               bucket_override: dict | None = None) -> Path:
    path = directory / compare.RESULTS_FILENAME
    for bucket, tasks in PLAN.items():
        for camera, task, *successes in tasks:
            for trial in range(NUM_TRIALS):
                rec = _rec(task, camera, (bucket_override or {}).get(bucket, bucket), trial,
                           trial < successes[arm])
                if skip is None or rec.cell not in skip:
                    append_record(path, rec)
    for rec in extra or []:
        append_record(path, rec)
    return directory


@pytest.fixture
def runs(tmp_path):
    return _write_run(tmp_path / "control", 0), _write_run(tmp_path / "method", 1)


def test_compare_writes_table_ii(runs, tmp_path, capsys):
    control, method = runs
    out = tmp_path / "out"
    assert compare_command.main([str(control), str(method), "--resamples", "4000", "--seed", "0", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert printed == (out / "table.md").read_text()

    with open(out / "table.csv", newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    assert [r["bucket_id"] for r in rows] == ["c2_azimuth/interp", "c2_azimuth/extrap", "nominal"]  # paper order
    by_id = {r["bucket_id"]: r for r in rows}
    extrap, interp, nominal = by_id["c2_azimuth/extrap"], by_id["c2_azimuth/interp"], by_id["nominal"]
    assert (extrap["Axis"], extrap["Bucket"], extrap["N"], extrap["episodes"]) == ("C2 azimuth", "extrap", "3", "12")
    assert float(extrap["Control"]) == pytest.approx(50.0) and float(extrap["Method"]) == pytest.approx(250 / 3)
    assert float(extrap["Delta"]) == pytest.approx(100 / 3)
    # d = (+50, +50, 0): resampled means 0 w.p. 1/27 and 50 w.p. 8/27, both beyond 2.5%, so the CI is [0, 50].
    assert (float(extrap["CI low"]), float(extrap["CI high"])) == (pytest.approx(0.0), pytest.approx(50.0))
    assert (interp["N"], float(interp["Control"]), float(interp["Method"])) == ("2", 100.0, 62.5)
    assert float(interp["Delta"]) == pytest.approx(-37.5) and float(interp["CI high"]) < 0  # d = (-50, -25)
    assert nominal["Axis"] == "in-distribution preservation"
    assert float(nominal["Delta"]) == pytest.approx(-12.5)
    assert float(nominal["CI low"]) <= -12.5 <= float(nominal["CI high"]) <= 0.0

    markdown = (out / "table.md").read_text()
    assert markdown.splitlines()[0] == "| Axis | Bucket | N | Control | Method | Delta (95% CI) |"
    assert "| C2 azimuth | interp | 2 | 100.0 | 62.5 | -37.50 (-50.00, -25.00) |" in markdown
    assert "|  | extrap | 3 | 50.0 | 83.3 | +33.33 (+0.00, +50.00) |" in markdown
    assert "4,000 resamples" in markdown

    with Image.open(out / "forest.png") as image:
        assert image.format == "PNG" and image.width > 600 and image.height > 200
        assert np.asarray(image.convert("L")).std() > 5  # not a blank canvas

    payload = json.loads((out / "comparison.json").read_text())
    assert payload["settings"]["num_resamples"] == 4000 and payload["settings"]["num_episodes"] == 28
    assert [row["bucket"] for row in payload["rows"]] == [r["bucket_id"] for r in rows]


def test_compare_is_deterministic_for_a_seed(runs, tmp_path):
    control, method = runs
    outputs = []
    for name, seed in (("a", "5"), ("b", "5")):
        assert compare_command.main([str(control), str(method), "--resamples", "500", "--seed", seed,
                             "--out", str(tmp_path / name)]) == 0
        outputs.append((tmp_path / name / "table.csv").read_text())
    assert outputs[0] == outputs[1]


def test_compare_through_the_scvc_command(runs, capsys):
    from scvc_lightning.cli import main as scvc_main

    control, method = runs
    assert scvc_main(["compare", str(control), str(method / "episodes.jsonl"), "--resamples", "200"]) == 0
    assert "| C2 azimuth | interp | 2 |" in capsys.readouterr().out


def test_compare_refuses_mismatched_cells(tmp_path, capsys):
    control = _write_run(tmp_path / "control", 0)
    missing = {("A_view_70_0_100_0_0", 3)}
    extra = [_rec("Z", [70, 0, 100, 0, 0], "c2_azimuth/extrap", t, True) for t in range(2)]
    method = _write_run(tmp_path / "method", 1, skip=missing, extra=extra)
    assert compare_command.main([str(control), str(method), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "do not cover identical (task_id, trial) cells: 27 shared" in err
    assert "1 only in control, e.g. (A_view_70_0_100_0_0, trial 3)" in err
    assert "2 only in method, e.g. (Z_view_70_0_100_0_0, trial 0), (Z_view_70_0_100_0_0, trial 1)" in err
    assert not (tmp_path / "out").exists()


def test_compare_refuses_differently_bucketed_runs(tmp_path):
    control = _write_run(tmp_path / "control", 0)
    method = _write_run(tmp_path / "method", 1, bucket_override={"c2_azimuth/interp": "c2_azimuth/in_dist"})
    expected = "2 tasks have a different bucket in the two runs.*same carve spec"
    with pytest.raises(compare.CellMismatchError, match=expected):
        compare.compare_runs(compare.load_run(control), compare.load_run(method), num_resamples=10)


def test_compare_reports_a_missing_run(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert compare_command.main([str(tmp_path / "empty"), str(tmp_path / "empty")]) == 2
    assert "episodes.jsonl" in capsys.readouterr().err


def test_forest_plot_draws_each_delta_and_interval(runs):
    rows = compare.compare_runs(compare.load_run(runs[0]), compare.load_run(runs[1]), num_resamples=300)
    fig = forest_figure(rows)
    ax = fig.axes[0]
    assert len(ax.containers) == len(rows)
    for position, (row, container) in enumerate(zip(rows, ax.containers)):
        x, y = container.lines[0].get_data()
        assert (x[0], y[0]) == (pytest.approx(row.bootstrap.delta), len(rows) - 1 - position)
        (segment,) = container.lines[2][0].get_segments()
        assert segment[:, 0].tolist() == [pytest.approx(row.bootstrap.low), pytest.approx(row.bootstrap.high)]
    assert any(line.get_xdata()[0] == 0.0 for line in ax.lines if line not in [c.lines[0] for c in ax.containers])
    assert [t.get_text() for t in ax.get_yticklabels()][0].startswith("C2 azimuth interp (N=2)")


def test_format_delta_matches_the_paper():
    assert format_delta(12.2, 7.4, 17.0) == "+12.20 (+7.40, +17.00)"
    assert format_delta(-1.22, -4.29, 1.84) == "-1.22 (-4.29, +1.84)"
    assert format_delta(-0.001, -1.0, 1.0) == "+0.00 (-1.00, +1.00)"


def test_seed_mismatches_are_counted(tmp_path):
    control = compare.load_run(_write_run(tmp_path / "control", 0))
    method = [EpisodeRecord(**(r.to_dict() | {"seed": r.seed + (r.trial == 0)})) for r in control]
    assert compare.count_seed_mismatches(control, method) == 7  # one trial-0 cell per task


def test_compare_dirs_is_the_library_behind_the_command(runs, tmp_path):
    """`scvc compare` is compare_dirs (rows, nothing written) and report.tables.write_comparison (the files)."""
    from scvc_lightning.report import tables

    before = sorted(tmp_path.rglob("*"))
    rows, settings, mismatches = compare.compare_dirs(runs[0], runs[1], num_resamples=300, seed=3)
    direct = compare.compare_runs(compare.load_run(runs[0]), compare.load_run(runs[1]), num_resamples=300, seed=3)
    assert mismatches == 0 and sorted(tmp_path.rglob("*")) == before  # nothing written
    assert [(r.bucket, r.bootstrap.delta, r.bootstrap.low, r.bootstrap.high) for r in rows] == \
        [(r.bucket, r.bootstrap.delta, r.bootstrap.low, r.bootstrap.high) for r in direct]
    paths = tables.write_comparison(rows, tmp_path / "out", settings)
    assert sorted(p.name for p in paths.values()) == sorted(
        [tables.TABLE_MD, tables.TABLE_CSV, tables.FOREST_PNG, tables.COMPARISON_JSON])
    saved = json.loads(paths[tables.COMPARISON_JSON].read_text())
    assert saved["settings"]["seed"] == 3 and saved["settings"]["num_resamples"] == 300
    assert len(saved["rows"]) == len(rows)
