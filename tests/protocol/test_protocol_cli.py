"""``scvc protocol``: bucket table / JSON / CSV, leak-guard exit codes, marginal fitting."""

from __future__ import annotations

import csv
import json

import pytest
from protocol_reference import PAPER_TABLE_SIZES, REPO_ROOT, TASK_JSON

from scvc_lightning.cli import main as scvc_main
from scvc_lightning.commands.protocol import main
from scvc_lightning.protocol.marginal import OfficialMarginal

CARVE = REPO_ROOT / "configs" / "protocol" / "carve.yaml"


def test_buckets_json_on_the_official_track(capsys):
    assert main(["buckets", "--tasks", str(TASK_JSON), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["total"] == 1599 and out["unknown"] == []
    assert len(out["buckets"]) == 12 and sum(out["buckets"].values()) == 1599
    assert {k: out["buckets"][k] for k in PAPER_TABLE_SIZES} == PAPER_TABLE_SIZES


def test_buckets_table_through_the_scvc_dispatcher(capsys):
    assert scvc_main(["protocol", "buckets", "--tasks", str(TASK_JSON), "--carve", str(CARVE)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["bucket", "tasks", "cameras"]
    assert lines[1].split() == ["c2_azimuth/in_dist", "294", "84"]
    assert lines[-1].split() == ["total", "1599"]


def test_buckets_csv_has_one_row_per_task(tmp_path, capsys):
    out = tmp_path / "buckets.csv"
    assert main(["buckets", "--tasks", str(TASK_JSON), "--csv", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 1599
    row = next(r for r in rows if r["name"].endswith("_view_0_0_100_358_4_initstate_0"))
    assert (row["endpoint_yaw"], row["endpoint_pitch"], row["bucket"]) == ("-2", "4", "c3_endpoint/interp")
    assert set(rows[0]) >= {"suite", "task_id", "azimuth", "scale", "family", "bucket"}


def test_unknown_and_unparseable_names_fail_unless_allowed(tmp_path, capsys):
    tasks = tmp_path / "tasks.txt"
    tasks.write_text("a_view_25_0_100_0_0_initstate_0\na_view_90_0_100_0_0_initstate_0\nnot_a_task\n")
    assert main(["buckets", "--tasks", str(tasks), "--json"]) == 1
    captured = capsys.readouterr()
    assert json.loads(captured.out)["total"] == 1
    assert "a_view_90_0_100_0_0_initstate_0: no bucket rule matches" in captured.err
    assert "not_a_task: unparseable (tasks.txt:3)" in captured.err
    assert main(["buckets", "--tasks", str(tasks), "--allow-unknown", "--csv", str(tmp_path / "b.csv")]) == 0
    rows = list(csv.DictReader((tmp_path / "b.csv").open()))
    assert [r["bucket"] for r in rows] == ["c2_azimuth/interp", "", ""]
    assert rows[2]["reason"].startswith("unparseable")


def _manifest(path, cameras):
    with path.open("w") as fh:
        for i, cam in enumerate(cameras):
            fh.write(json.dumps({"key": f"pair-{i}", "split": "train", "camera_nominal": [0, 0, 100, 0, 0],
                                 "camera_perturbed": cam}) + "\n")
    return path


def test_check_exit_codes(tmp_path, capsys):
    clean = _manifest(tmp_path / "clean.jsonl", [[10, 0, 100, 0, 0], [45, 8, 100, 0, 0], None, [0, 0, 100, 3, -7]])
    assert main(["check", str(clean)]) == 0
    out = capsys.readouterr().out
    assert "4 training rows checked (1 rollout rows" in out and "severe_azimuth" in out and "OK" in out

    leaky = _manifest(tmp_path / "leaky.jsonl", [[10, 0, 100, 0, 0], [0, 0, 100, 6, 3], [45, 0, 100, 0, 0]])
    assert main(["check", str(leaky), "--json"]) == 1
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert report["ok"] is False and report["offending_rows"] == ["pair-1"]
    assert "pair-1: camera_perturbed.endpoint_yaw = 6 is not trained (axis endpoint, region interp)" in captured.err

    broken = tmp_path / "broken.jsonl"
    broken.write_text('{"key": "x", "split": "train", "camera_perturbed": [1, 2, 3]}\n')
    assert main(["check", str(broken)]) == 2
    assert "x: camera_perturbed must be 5 numbers" in capsys.readouterr().err


def test_check_with_a_custom_carve(tmp_path, capsys):
    # Widen the azimuth interpolation hole to (10, 30): azimuth 15 becomes a leak under the custom carve only.
    carve = tmp_path / "carve.yaml"
    carve.write_text(CARVE.read_text().replace('interp: "(20, 30)"', 'interp: "(10, 30)"'))
    manifest = _manifest(tmp_path / "m.jsonl", [[15, 0, 100, 0, 0]])
    assert main(["check", str(manifest)]) == 0
    assert main(["check", str(manifest), "--carve", str(carve)]) == 1
    capsys.readouterr()
    assert main(["check", str(manifest), "--carve", str(tmp_path / "missing.yaml")]) == 2


def test_fit_marginal_regenerates_the_shipped_file(tmp_path, capsys, task_classification_json):
    out = tmp_path / "official_marginal.yaml"
    # the shipped file records upstream's file name and hash, so it is regenerated from the plain JSON
    assert main(["fit-marginal", "--tasks", str(task_classification_json), "--out", str(out)]) == 0
    assert "1599 tasks" in capsys.readouterr().out
    assert OfficialMarginal.load(out) == OfficialMarginal.default()


def test_sample_prints_a_clean_coverage_report(capsys):
    assert main(["sample", "--num", "500", "--seed", "1"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["num_cameras"] == 500 and report["num_untrained"] == 0
    assert main(["sample", "--num", "200", "--seed", "1", "--heldout"]) == 0
    assert json.loads(capsys.readouterr().out)["num_untrained"] == 200


def test_sample_narrowed_to_mild_azimuths(capsys):
    argv = ["sample", "--num", "400", "--seed", "2", "--families", "azimuth", "azimuth+elevation",
            "--max-offset", "azimuth=15"]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["families"]) == {"azimuth", "azimuth+elevation"} and report["num_untrained"] == 0
    low, high = report["ranges"]["azimuth"]
    assert -15 <= low < -10 and 10 < high <= 15 and report["ranges"]["scale"] == [100.0, 100.0]
    assert report["coverage"]["severe_azimuth"]["count"] == 0
    assert main(["sample", "--num", "5", "--max-offset", "tilt=3"]) == 2
    assert "'tilt' is not a camera field" in capsys.readouterr().err
    assert main(["sample", "--num", "5", "--heldout", "--families", "scale"]) == 2
    assert "narrow the training cameras" in capsys.readouterr().err
    with pytest.raises(SystemExit) as err:
        main(["sample", "--num", "5", "--max-offset", "azimuth"])
    assert err.value.code == 2


def test_missing_task_file_is_exit_2(tmp_path, capsys):
    assert main(["buckets", "--tasks", str(tmp_path / "none.json")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_bad_arguments_exit_through_argparse():
    with pytest.raises(SystemExit) as err:
        main(["buckets", "--tasks"])  # the option without its path
    assert err.value.code == 2
    with pytest.raises(SystemExit) as err:
        main(["sample", "--num", "many"])
    assert err.value.code == 2


def test_buckets_default_to_the_packaged_official_tasks(capsys):
    assert main(["buckets", "--json"]) == 0
    counts = json.loads(capsys.readouterr().out)
    assert counts["total"] == 1599 and len(counts["buckets"]) == 12 and counts["unknown"] == []
