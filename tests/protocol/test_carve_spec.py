"""The carve spec: the shipped YAML, round trips, region membership at every edge, validation messages."""

from __future__ import annotations

import copy

import pytest
import yaml
from protocol_reference import REPO_ROOT, paper_trained

from scvc_lightning.cameras import CameraParams
from scvc_lightning.protocol import IN_DIST, CarveError, CarveSpec
from scvc_lightning.protocol.carve import default_carve_text
from scvc_lightning.protocol.regions import RegionError, parse_region

CONFIG = REPO_ROOT / "configs" / "protocol" / "carve.yaml"


def test_shipped_config_is_the_packaged_default():
    assert CONFIG.read_text() == default_carve_text()
    assert CarveSpec.from_yaml(CONFIG) == CarveSpec.default()


def test_round_trip_through_yaml_and_dict(carve):
    again = CarveSpec.from_yaml_text(carve.to_yaml())
    assert again == carve
    assert again.to_dict() == carve.to_dict()
    assert CarveSpec.from_dict(carve.to_dict()) == carve
    assert len(carve.bucket_names) == 12


def test_to_yaml_keeps_interval_notation(carve):
    data = yaml.safe_load(carve.to_yaml())
    assert data["axes"]["azimuth"]["train"] == "[0, 62]"
    assert data["axes"]["azimuth"]["heldout"] == {"interp": "(20, 30)", "extrap": "(62, 75]"}
    assert data["axes"]["endpoint"]["train"] == "{0, 3, 5, 7}"


@pytest.mark.parametrize("h, region", [
    (0, IN_DIST), (19.999, IN_DIST), (20, IN_DIST), (20.0001, "interp"), (21, "interp"), (29, "interp"),
    (29.9999, "interp"), (30, IN_DIST), (31, IN_DIST), (62, IN_DIST), (62.0001, "extrap"), (63, "extrap"),
    (75, "extrap"), (75.5, None), (-25, "interp"), (-62, IN_DIST), (-63, "extrap"), (335, "interp"), (300, IN_DIST),
    (297, "extrap"), (380, IN_DIST), (385, "interp"),
])
def test_azimuth_regions_at_every_edge(carve, h, region):
    assert carve.axis("azimuth").region(CameraParams(azimuth=h)) == region


@pytest.mark.parametrize("s, region", [
    (100, IN_DIST), (128, IN_DIST), (128.5, "interp"), (129, "interp"), (141, "interp"), (142, IN_DIST),
    (175, IN_DIST), (175.01, "extrap"), (176, "extrap"), (200, "extrap"), (201, None), (99, None),
])
def test_scale_regions_at_every_edge(carve, s, region):
    assert carve.axis("scale").region(CameraParams(scale=s)) == region


@pytest.mark.parametrize("yaw, pitch, region", [
    (3, 0, IN_DIST), (-7, 5, IN_DIST), (2, 2, "pm2"), (-2, 2, "pm2"), (4, 2, "interp"), (2, -6, "interp"),
    (8, 2, "extrap"), (6, 10, "extrap"), (-10, -4, "extrap"), (356, 2, "interp"), (9, 0, None), (3.5, 0, None),
])
def test_endpoint_region_goes_by_the_larger_magnitude(carve, yaw, pitch, region):
    assert carve.axis("endpoint").region(CameraParams(endpoint_yaw=yaw, endpoint_pitch=pitch)) == region


def test_is_trained_agrees_with_the_paper_on_a_grid(carve):
    for h in range(-80, 81):
        for s in (100, 115, 128, 129, 141, 142, 175, 176, 190):
            for v in (0, 8, 15):
                cam = CameraParams(azimuth=h, elevation=v, scale=s)
                assert carve.is_trained(cam) == paper_trained(h, v, s, 0, 0), cam
    for yaw in range(-11, 12):
        for pitch in (-7, -4, 0, 2, 3, 8):
            cam = CameraParams(endpoint_yaw=yaw, endpoint_pitch=pitch)
            assert carve.is_trained(cam) == paper_trained(0, 0, 100, yaw, pitch), cam


def test_families(carve):
    assert carve.family(CameraParams()) == "nominal"
    assert carve.family(CameraParams(azimuth=350)) == "azimuth"
    assert carve.family(CameraParams(azimuth=10, elevation=15)) == "azimuth+elevation"
    assert carve.family(CameraParams(endpoint_pitch=-4)) == "endpoint"


def test_region_notation_errors():
    with pytest.raises(RegionError, match=r"x\.y: .*unquoted \[0, 62\]"):
        parse_region([0, 62], "x.y")
    with pytest.raises(RegionError, match=r"'\(30, 20\)' is empty"):
        parse_region("(30, 20)", "f")
    with pytest.raises(RegionError, match=r"'\(20, 20\]' is empty"):
        parse_region("(20, 20]", "f")
    with pytest.raises(RegionError, match="cannot parse '20-30'"):
        parse_region("20-30", "f")
    assert parse_region(["[0, 1]", "{5}"], "f").contains(5)


def _spec_dict() -> dict:
    return yaml.safe_load(default_carve_text())


def _mutated(path: list[str], value) -> dict:
    data = copy.deepcopy(_spec_dict())
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return data


@pytest.mark.parametrize("path, value, message", [
    (["axes", "azimuth", "train"], [0, 62], r"axes\.azimuth\.train: expected a quoted region"),
    (["axes", "azimuth", "fields"], ["azimuth", "roll"], r"axes\.azimuth\.fields: 'roll' is not a camera field"),
    (["axes", "azimuth", "heldout"], {"interp": "(20, 30)", "extrap": "[25, 75]"},
     r"axes\.azimuth\.heldout: regions 'interp' \(20, 30\) and 'extrap' \[25, 75\] overlap"),
    (["axes", "scale", "train"], "[110, 175]", r"nominal scale 100 must be trained"),
    (["axes", "azimuth", "train"], "[-10, 62]", r"axes\.azimuth\.train: \[-10, 62\] has negative values"),
    (["axes", "endpoint", "magnitude"], False, r"axes\.endpoint\.magnitude: an axis with several fields"),
    (["axes", "elevation", "train"], "{0}", r"axes\.elevation\.train: \{0\} leaves no trained value"),
    (["buckets", "c2_azimuth/interp"], {"azimuth": "hole"}, r"buckets\.c2_azimuth/interp\.azimuth: unknown region "
                                                            r"'hole'"),
    (["buckets", "c2_azimuth/interp"], {"azimut": "interp"}, r"buckets\.c2_azimuth/interp: unknown axis 'azimut'"),
    (["buckets", "extra"], {"azimuth": "extrap"}, r"'c2_azimuth/extrap' .* and 'extra' .* can match the same camera"),
    (["coverage", "severe_azimuth"], {"axis": "roll", "range": "[31, 62]"}, r"coverage\.severe_azimuth\.axis"),
    (["version"], 2, r"version: expected 1, got 2"),
])
def test_validation_errors_name_the_field_and_value(path, value, message):
    with pytest.raises(CarveError, match=message):
        CarveSpec.from_dict(_mutated(path, value))


def test_every_camera_field_must_be_carved():
    data = _spec_dict()
    del data["axes"]["elevation"]
    data["buckets"] = {k: v for k, v in data["buckets"].items() if "elevation" not in v}
    with pytest.raises(CarveError, match=r"camera field\(s\) \['elevation'\] belong to no axis"):
        CarveSpec.from_dict(data)


def test_one_yaml_document_and_missing_file(tmp_path):
    with pytest.raises(CarveError, match="ONE YAML document, found 2"):
        CarveSpec.from_yaml_text(default_carve_text() + "\n---\nversion: 1\n")
    with pytest.raises(CarveError, match="does not exist"):
        CarveSpec.from_yaml(tmp_path / "nope.yaml")
