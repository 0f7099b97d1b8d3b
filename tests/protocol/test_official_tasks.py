"""Reading the official camera track: the task classification JSON as shipped and plain name lists."""

from __future__ import annotations

import json
from collections import Counter

import pytest
from protocol_reference import raw_params

from scvc_lightning.cameras import CameraParams
from scvc_lightning.protocol import TaskListError, TaskNameError, load_official_tasks, parse_task_name


@pytest.mark.parametrize("name, camera", [
    ("put_the_bowl_on_the_plate_view_10_0_100_0_0_initstate_0", CameraParams(azimuth=10)),
    ("put_the_bowl_on_the_plate_view_350_0_100_0_0_initstate_0", CameraParams(azimuth=-10)),
    ("put_the_bowl_on_the_plate_view_180_0_100_0_0_initstate_0", CameraParams(azimuth=180)),
    ("put_the_bowl_on_the_plate_view_181_0_100_0_0_initstate_0", CameraParams(azimuth=-179)),
    ("put_the_bowl_on_the_plate_view_700_0_100_0_0_initstate_0", CameraParams(azimuth=-20)),
    ("put_the_bowl_on_the_plate_view_0_15_100_0_0_initstate_0", CameraParams(elevation=15)),
    ("x_view_0_0_100_358_4_initstate_0", CameraParams(endpoint_yaw=-2, endpoint_pitch=4)),
    ("x_view_0_0_176_0_0_initstate_3", CameraParams(scale=176)),
])
def test_parse_task_name_wraps_angles(name, camera):
    task = parse_task_name(name, suite="libero_goal")
    assert task.camera == camera
    assert task.suite == "libero_goal"
    assert name.startswith(task.base_task + "_view_")


def test_parse_task_name_keeps_the_base_task_and_init_state():
    task = parse_task_name("open_the_top_drawer_and_put_the_bowl_inside_view_25_0_100_0_0_initstate_7")
    assert task.base_task == "open_the_top_drawer_and_put_the_bowl_inside"
    assert task.init_state == 7


@pytest.mark.parametrize("name, message", [
    ("put_the_bowl_on_the_plate", "is not '<base>_view_"),
    ("x_view_10_0_100_0_initstate_0", "is not '<base>_view_"),
    ("x_view_10_0_1e2_0_0_initstate_0", "S = '1e2' is not an integer"),
    ("x_view_10_0_0_0_0_initstate_0", "scale S = 0 must be a positive"),
    ("x_view_10_0_100_0_0_initstate_k", "initstate 'k' is not an integer"),
])
def test_bad_names_raise_naming_the_problem(name, message):
    with pytest.raises(TaskNameError, match=message):
        parse_task_name(name)


def test_real_classification_has_1599_camera_tasks_in_four_families(official):
    assert len(official.tasks) == 1599
    assert official.unparsed == []
    assert Counter(t.suite for t in official.tasks) == {"libero_spatial": 376, "libero_object": 396,
                                                         "libero_goal": 408, "libero_10": 419}
    # Families from the raw numbers (camera-geometry.md): V != 0 -> azimuth+elevation, S != 100 -> dolly, ...
    families = Counter()
    for t in official.tasks:
        h, v, s, er, ev = raw_params(t.name)
        assert t.camera == CameraParams(h, v, s, er, ev)
        families["az+el" if v else "dolly" if s != 100 else "endpoint" if er or ev else "azimuth"] += 1
    assert families == {"azimuth": 443, "az+el": 549, "dolly": 313, "endpoint": 294}
    assert len({t.camera for t in official.tasks}) == 450
    assert all(t.task_id is not None and t.difficulty_level is not None for t in official.tasks)


def test_json_with_a_bad_camera_name_reports_it(tmp_path):
    data = {"libero_goal": [
        {"id": 1, "name": "a_view_10_0_100_0_0_initstate_0", "category": "Camera Viewpoints", "difficulty_level": 1},
        {"id": 2, "name": "a_view_ten_0_100_0_0_initstate_0", "category": "Camera Viewpoints", "difficulty_level": 1},
        {"id": 3, "name": "a_table_1", "category": "Background Textures", "difficulty_level": 2},
    ]}
    path = tmp_path / "classification.json"
    path.write_text(json.dumps(data))
    out = load_official_tasks(path)
    assert [t.name for t in out.tasks] == ["a_view_10_0_100_0_0_initstate_0"]
    assert out.num_other_category == 1
    assert len(out.unparsed) == 1
    assert out.unparsed[0].source == "classification.json:libero_goal[1]"
    assert "H = 'ten' is not an integer" in out.unparsed[0].reason


def test_plain_name_list_reports_unparseable_lines(tmp_path):
    path = tmp_path / "tasks.txt"
    path.write_text("# official camera tasks\n\na_view_25_0_100_0_0_initstate_0\nnot_a_camera_task\n"
                    "b_view_0_0_150_0_0_initstate_0  # dolly\n")
    out = load_official_tasks(path)
    assert [t.camera for t in out.tasks] == [CameraParams(azimuth=25), CameraParams(scale=150)]
    assert all(t.suite is None for t in out.tasks)
    assert [(u.name, u.source) for u in out.unparsed] == [("not_a_camera_task", "tasks.txt:4")]


def test_malformed_files_raise(tmp_path):
    with pytest.raises(TaskListError, match="does not exist"):
        load_official_tasks(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"libero_goal": {"name": "x"}}')
    with pytest.raises(TaskListError, match="suite 'libero_goal' should be a list"):
        load_official_tasks(bad)
    bad.write_text('{"libero_goal": [{"id": 1}]}')
    with pytest.raises(TaskListError, match=r"libero_goal\[0\]: an entry needs at least 'name' and 'category'"):
        load_official_tasks(bad)
    bad.write_text("{not json")
    with pytest.raises(TaskListError, match="not valid JSON"):
        load_official_tasks(bad)


def test_the_packaged_gzip_reads_as_the_plain_json(official, task_classification_json):
    plain = load_official_tasks(task_classification_json)
    assert plain.tasks == official.tasks and len(plain.tasks) > 1000
    assert [u.name for u in plain.unparsed] == [u.name for u in official.unparsed]
