"""Training and held-out camera samplers: determinism, carve safety, the official marginal, coverage."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from protocol_reference import TASK_JSON, paper_trained, raw_params
from scipy.stats import chisquare

from scvc_lightning.cameras import CameraParams
from scvc_lightning.protocol import (FamilyMarginal, MarginalError, OfficialMarginal, coverage_report, fit_marginal,
                                     sample_heldout_cameras, sample_training_cameras)
from scvc_lightning.protocol.marginal import DEFAULT_MARGINAL_RESOURCE, describe_source
from scvc_lightning.protocol.sampler import resolve_marginal

NUM = 20_000


@pytest.fixture(scope="module")
def official_params(task_classification_json):
    import json
    data = json.loads(task_classification_json.read_text())
    return [raw_params(e["name"]) for suite in data.values() for e in suite if e["category"] == "Camera Viewpoints"]


@pytest.fixture(scope="module")
def grid_cameras(carve):
    """Training cameras on the benchmark grid (no jitter), so frequencies can be compared value by value."""
    return sample_training_cameras(carve, NUM, seed=7, jitter=0.0)


def test_deterministic_for_a_seed(carve):
    a = sample_training_cameras(carve, 500, seed=3)
    assert a == sample_training_cameras(carve, 500, seed=3)
    assert a != sample_training_cameras(carve, 500, seed=4)
    assert sample_heldout_cameras(carve, 100, seed=3) == sample_heldout_cameras(carve, 100, seed=3)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), jitter=st.sampled_from([0.0, 0.5, 2.0, 6.0]))
def test_training_cameras_never_fall_in_a_heldout_region(carve, seed, jitter):
    cameras = sample_training_cameras(carve, 300, seed, jitter=jitter)
    assert len(cameras) == 300
    bad = [c for c in cameras if not paper_trained(*c.as_list())]
    assert bad == []


def test_family_proportions_match_the_official_track(carve, grid_cameras):
    families = Counter(carve.family(c) for c in grid_cameras)
    official = {"azimuth": 443, "azimuth+elevation": 549, "scale": 313, "endpoint": 294}
    assert set(families) == set(official)
    for name, count in official.items():
        assert families[name] / NUM == pytest.approx(count / 1599, abs=0.015), name


def test_azimuth_density_is_the_official_one_restricted_to_trained_bands(carve, grid_cameras, official_params):
    expected = Counter(h for h, v, s, er, ev in official_params if v == 0 and s == 100 and not er and not ev
                       and paper_trained(h, 0, 100, 0, 0))
    observed = Counter(c.azimuth for c in grid_cameras if carve.family(c) == "azimuth")
    assert set(observed) <= set(expected)
    values = sorted(expected)
    f_obs = np.array([observed[v] for v in values], dtype=float)
    f_exp = np.array([expected[v] for v in values], dtype=float)
    assert chisquare(f_obs, f_exp / f_exp.sum() * f_obs.sum()).pvalue > 1e-4


def test_scale_density_is_the_official_one_restricted_to_trained_bands(carve, grid_cameras, official_params):
    expected = Counter(s for h, v, s, er, ev in official_params if s != 100 and paper_trained(0, 0, s, 0, 0))
    observed = Counter(c.scale for c in grid_cameras if carve.family(c) == "scale")
    assert set(observed) <= set(expected) and 176 not in observed and 135 not in observed
    values = sorted(expected)
    f_obs = np.array([observed[v] for v in values], dtype=float)
    f_exp = np.array([expected[v] for v in values], dtype=float)
    assert chisquare(f_obs, f_exp / f_exp.sum() * f_obs.sum()).pvalue > 1e-4


def test_endpoint_values_are_flipped_to_the_non_official_set(carve, grid_cameras, official_params):
    # The flip: 2 -> 3, 4 -> 3|5, 6 -> 5|7, 8 -> 7, 10 -> 7 (nearest trained values, ties split evenly), sign kept.
    flip = {2: {3: 1.0}, 4: {3: 0.5, 5: 0.5}, 6: {5: 0.5, 7: 0.5}, 8: {7: 1.0}, 10: {7: 1.0}}
    expected: Counter = Counter()
    for h, v, s, er, ev in official_params:
        if er or ev:
            for m, p in flip[abs(er)].items():
                expected[int(np.sign(er)) * m] += p
    endpoint = [c for c in grid_cameras if carve.family(c) == "endpoint"]
    observed = Counter(int(c.endpoint_yaw) for c in endpoint)
    assert set(observed) == {-7, -5, -3, 3, 5, 7}
    assert {abs(c.endpoint_pitch) for c in endpoint} == {3, 5, 7}
    values = sorted(expected)
    f_obs = np.array([observed[v] for v in values], dtype=float)
    f_exp = np.array([expected[v] for v in values], dtype=float)
    assert chisquare(f_obs, f_exp / f_exp.sum() * f_obs.sum()).pvalue > 1e-4


def test_elevation_15_becomes_8(carve, grid_cameras):
    elevations = Counter(c.elevation for c in grid_cameras)
    assert set(elevations) == {0.0, 8.0}
    assert elevations[8.0] / NUM == pytest.approx(549 / 1599, abs=0.015)


def test_jitter_makes_dense_axes_continuous_and_stays_within_half_a_bin(carve):
    cameras = sample_training_cameras(carve, 2000, seed=1, jitter=0.5)
    azimuths = [c.azimuth for c in cameras if c.azimuth != 0]
    assert len(set(azimuths)) == len(azimuths)  # continuous: no repeated values
    assert max(abs(a) for a in azimuths) <= 62 and all(not 20 < abs(a) < 30 for a in azimuths)
    assert all(abs(a - round(a)) <= 0.5 for a in azimuths)


def test_shipped_marginal_is_regenerated_from_the_official_json(carve, official, task_classification_json):
    fitted = fit_marginal(carve, official.tasks, source=describe_source(task_classification_json))
    assert OfficialMarginal.default() == fitted
    from importlib.resources import files
    assert files("scvc_lightning.protocol").joinpath(DEFAULT_MARGINAL_RESOURCE).read_text() == fitted.to_yaml()
    assert {f.name: f.num_tasks for f in fitted.families} == {"azimuth": 443, "azimuth+elevation": 549,
                                                               "scale": 313, "endpoint": 294}


def test_marginal_sources_agree(carve, tmp_path):
    path = tmp_path / "marginal.yaml"
    OfficialMarginal.default().save(path)
    assert OfficialMarginal.load(path) == OfficialMarginal.default()
    reference = sample_training_cameras(carve, 200, seed=5)
    assert sample_training_cameras(carve, 200, seed=5, official=path) == reference
    assert sample_training_cameras(carve, 200, seed=5, official=TASK_JSON) == reference
    assert resolve_marginal(carve, OfficialMarginal.default()) == OfficialMarginal.default()


def test_heldout_cameras_are_official_and_held_out(carve, official_params):
    official = {CameraParams(*p) for p in official_params}
    cameras = sample_heldout_cameras(carve, 3000, seed=2)
    assert set(cameras) <= official
    assert not any(paper_trained(*c.as_list()) for c in cameras)
    everything = sample_heldout_cameras(carve, NUM, seed=2, which="all")
    assert set(everything) <= official
    assert sum(c.elevation == 15 for c in everything) / NUM == pytest.approx(549 / 1599, abs=0.015)
    assert any(paper_trained(*c.as_list()) for c in everything)


def test_coverage_report_counts_the_severe_band(carve):
    cameras = sample_training_cameras(carve, 3000, seed=11)
    report = coverage_report(cameras, carve)
    assert report["num_cameras"] == 3000 and report["num_untrained"] == 0
    assert report["coverage"]["severe_azimuth"]["count"] == sum(31 <= abs(c.azimuth) <= 62 for c in cameras) > 0
    assert report["trained_regions_only"]
    held = coverage_report([CameraParams(azimuth=25), CameraParams(scale=190)], carve)
    assert held["num_untrained"] == 2 and not held["trained_regions_only"]
    assert held["regions"]["azimuth"] == {"interp": 1} and held["regions"]["scale"] == {"extrap": 1}


def test_bad_arguments_raise(carve):
    with pytest.raises(ValueError, match="jitter"):
        sample_training_cameras(carve, 10, 0, jitter=-1)
    with pytest.raises(ValueError, match="num is the number of cameras"):
        sample_training_cameras(carve, -1, 0)
    with pytest.raises(ValueError, match="seed must be an integer"):
        sample_heldout_cameras(carve, 1, 1.5)
    with pytest.raises(ValueError, match="which must be"):
        sample_heldout_cameras(carve, 1, 0, which="train")


def test_a_family_without_trained_mass_or_flip_target_is_an_error(carve):
    beyond = OfficialMarginal((FamilyMarginal("azimuth", ("azimuth",), (((70.0,), 3),)),))
    with pytest.raises(MarginalError, match="family 'azimuth'.*no trained mass"):
        sample_training_cameras(carve, 1, 0, official=beyond, jitter=0.0)
    below = OfficialMarginal((FamilyMarginal("azimuth+elevation", ("azimuth", "elevation"), (((10.0, -15.0), 1),)),))
    with pytest.raises(MarginalError, match="elevation -15 has no trained value of the same sign"):
        sample_training_cameras(carve, 1, 0, official=below)


def test_families_and_max_offset_keep_the_official_density_inside_the_restriction(carve, official_params):
    """Restricted draws are the official marginal conditioned on the restriction: the two azimuth families in
    their official ratio (443 : 549), and within the pure azimuth family the official histogram of |H| <= 15."""
    mild = sample_training_cameras(carve, NUM, seed=11, jitter=0.0, families=["azimuth", "azimuth+elevation"],
                                   max_offset={"azimuth": 15})
    families = Counter(carve.family(c) for c in mild)
    assert set(families) == {"azimuth", "azimuth+elevation"}
    assert families["azimuth"] / NUM == pytest.approx(443 / (443 + 549), abs=0.015)
    assert all(abs(c.azimuth) <= 15 and c.scale == 100 and c.endpoint_yaw == c.endpoint_pitch == 0 for c in mild)
    assert {c.elevation for c in mild} == {0.0, 8.0}  # elevation 15 still flipped to 8
    expected = Counter(h for h, v, s, er, ev in official_params
                       if v == 0 and s == 100 and not er and not ev and abs(h) <= 15)
    observed = Counter(c.azimuth for c in mild if carve.family(c) == "azimuth")
    assert set(observed) == set(expected)
    values = sorted(expected)
    f_obs = np.array([observed[v] for v in values], dtype=float)
    f_exp = np.array([expected[v] for v in values], dtype=float)
    assert chisquare(f_obs, f_exp / f_exp.sum() * f_obs.sum()).pvalue > 1e-4
    # with jitter the bound is still exact, and without options the draws are the unrestricted ones
    jittered = sample_training_cameras(carve, 2000, seed=5, families=["azimuth"], max_offset={"azimuth": 15})
    assert all(abs(c.azimuth) <= 15 for c in jittered) and max(abs(c.azimuth) for c in jittered) > 14.5
    assert sample_training_cameras(carve, 300, 9, families=None, max_offset=None) == \
        sample_training_cameras(carve, 300, 9)


def test_bad_restrictions_are_named(carve):
    with pytest.raises(MarginalError, match=r"families \['dolly'\] are not in the official marginal.*'scale'"):
        sample_training_cameras(carve, 10, 0, families=["dolly"])
    with pytest.raises(MarginalError, match="non-empty list"):
        sample_training_cameras(carve, 10, 0, families="azimuth")
    with pytest.raises(ValueError, match="'yaw' is not a camera field"):
        sample_training_cameras(carve, 10, 0, max_offset={"yaw": 3})
    with pytest.raises(ValueError, match=r"max_offset.azimuth must be a number >= 0"):
        sample_training_cameras(carve, 10, 0, max_offset={"azimuth": -1})
    # official azimuth values are never 0, so |azimuth| <= 0.1 leaves the family nothing
    with pytest.raises(MarginalError, match=r"family 'azimuth'.*max_offset \{'azimuth': 0.1\}.*widen max_offset"):
        sample_training_cameras(carve, 5, 0, jitter=0.0, families=["azimuth"], max_offset={"azimuth": 0.1})
