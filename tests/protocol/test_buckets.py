"""Bucket assignment: hand-made names at every bucket edge, the real official track against the paper's sizes."""

from __future__ import annotations

import pytest
from protocol_reference import PAPER_TABLE_SIZES, paper_bucket, raw_params

from scvc_lightning.cameras import CameraParams
from scvc_lightning.protocol import BucketError, assign_buckets, bucket_of, official_camera_tuples, parse_task_name


def _name(h=0, v=0, s=100, er=0, ev=0) -> str:
    return f"put_the_bowl_on_the_plate_view_{h}_{v}_{s}_{er}_{ev}_initstate_0"


def _bucket(carve, **params):
    return bucket_of(carve, parse_task_name(_name(**params)).camera)[0]


@pytest.mark.parametrize("h, bucket", [
    (1, "in_dist"), (20, "in_dist"), (21, "interp"), (29, "interp"), (30, "in_dist"), (62, "in_dist"),
    (63, "extrap"), (75, "extrap"),
    (340, "in_dist"), (339, "interp"), (331, "interp"), (330, "in_dist"), (298, "in_dist"), (297, "extrap"),
    (285, "extrap"),
])
def test_azimuth_only_edges(carve, h, bucket):
    assert _bucket(carve, h=h) == f"c2_azimuth/{bucket}"


@pytest.mark.parametrize("s, bucket", [
    (115, "in_dist"), (128, "in_dist"), (129, "interp"), (141, "interp"), (142, "in_dist"), (175, "in_dist"),
    (176, "extrap"), (200, "extrap"),
])
def test_dolly_edges(carve, s, bucket):
    assert _bucket(carve, s=s) == f"c1_dolly/{bucket}"


@pytest.mark.parametrize("er, ev, bucket", [
    (2, 2, "pm2"), (358, 2, "pm2"), (358, 358, "pm2"),
    (4, 4, "interp"), (2, 4, "interp"), (6, 2, "interp"), (356, 2, "interp"), (4, 354, "interp"),
    (8, 2, "extrap"), (2, 10, "extrap"), (6, 8, "extrap"), (350, 2, "extrap"), (4, 352, "extrap"), (10, 10, "extrap"),
])
def test_endpoint_edges_and_mixed_pairs(carve, er, ev, bucket):
    assert _bucket(carve, er=er, ev=ev) == f"c3_endpoint/{bucket}"


@pytest.mark.parametrize("h, bucket", [
    (0, "c2_elevation/extrap"), (20, "c2_elevation/extrap"), (345, "c2_elevation/extrap"),
    (21, "compound/elev_az_hole"), (29, "compound/elev_az_hole"), (335, "compound/elev_az_hole"),
    (30, "c2_elevation/extrap"), (62, "c2_elevation/extrap"), (63, "compound/elev_az_beyond"),
    (75, "compound/elev_az_beyond"), (290, "compound/elev_az_beyond"),
])
def test_elevation_buckets_split_by_azimuth(carve, h, bucket):
    assert _bucket(carve, h=h, v=15) == bucket


@pytest.mark.parametrize("params, reason", [
    ({}, "nominal camera"),
    ({"h": 76}, "azimuth=76 (outside every region)"),
    ({"v": 8}, "elevation=8 (in_dist)"),
    ({"h": 10, "s": 150}, "moved axes azimuth=10 (in_dist), scale=150 (in_dist)"),
    ({"er": 3, "ev": 3}, "endpoint=3 (in_dist)"),
    ({"er": 9, "ev": 2}, "endpoint=9 (outside every region)"),
    ({"v": 15, "er": 4, "ev": 4}, "elevation=15 (extrap), endpoint=4 (interp)"),
])
def test_unknown_cameras_are_reported_with_a_reason(carve, params, reason):
    task = parse_task_name(_name(**params))
    out = assign_buckets(carve, [task])
    assert out.total == 0
    assert len(out.unknown) == 1 and out.unknown[0].task is task
    assert reason in out.unknown[0].reason


def test_real_track_matches_the_paper_bucket_sizes(carve, official):
    out = assign_buckets(carve, official.tasks)
    assert out.unknown == []
    assert out.total == 1599 and sum(out.counts.values()) == 1599
    assert len(out.counts) == 12
    assert {k: v for k, v in out.counts.items() if k in PAPER_TABLE_SIZES} == PAPER_TABLE_SIZES
    assert out.counts["compound/elev_az_hole"] + out.counts["compound/elev_az_beyond"] == 549 - 386
    # Every task against the independent reference rules.
    for name, tasks in out.buckets.items():
        for t in tasks:
            assert paper_bucket(*raw_params(t.name)) == name, t.name


def test_official_camera_tuples_are_distinct_per_bucket(carve, official):
    tuples = official_camera_tuples(official.tasks, carve)
    assert list(tuples) == list(carve.bucket_names)
    assert sum(len(v) for v in tuples.values()) == 450
    for name, cams in tuples.items():
        assert len(cams) == len(set(cams))
        assert all(paper_bucket(*c.as_list()) == name for c in cams)
    # The six +-2 tasks use two distinct cameras, both with yaw -2 (358 in the names).
    assert tuples["c3_endpoint/pm2"] == [CameraParams(endpoint_yaw=-2, endpoint_pitch=-2),
                                         CameraParams(endpoint_yaw=-2, endpoint_pitch=2)]


def test_official_camera_tuples_refuse_unknown_tasks(carve):
    tasks = [parse_task_name(_name(h=25)), parse_task_name(_name(h=90))]
    with pytest.raises(BucketError, match=r"(?s)1 task\(s\) fall in no bucket.*view_90_"):
        official_camera_tuples(tasks, carve)
    assert official_camera_tuples(tasks, carve, allow_unknown=True)["c2_azimuth/interp"] == [CameraParams(25)]
