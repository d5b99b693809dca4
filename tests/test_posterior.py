"""locate.posterior: the posterior over candidates, its weighted centre in metres, and its temperature fit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pyproj import Geod

from locate.posterior import R95, TEMPERATURES, calibrate_temperature, posterior, weighted_position

GEOD = Geod(ellps="WGS84")
LAT0, LON0 = 46.52, 6.63  # Lausanne


def offset(east_m: float, north_m: float) -> tuple[float, float]:
    """(lat, lon) of a point east_m / north_m from (LAT0, LON0)."""
    lon, lat, _ = GEOD.fwd(LON0, LAT0, math.degrees(math.atan2(east_m, north_m)), math.hypot(east_m, north_m))
    return lat, lon


def metres(lat: float, lon: float, lat2: float, lon2: float) -> float:
    return GEOD.inv(lon, lat, lon2, lat2)[2]


def test_posterior_is_a_softmax():
    scores = np.array([[0.9, 0.8, 0.5], [0.1, 0.1, 0.1]])
    p = posterior(scores, 0.05)
    assert p.sum(axis=1) == pytest.approx([1, 1])
    assert p[0, 0] > p[0, 1] > p[0, 2] and p[1] == pytest.approx([1 / 3] * 3)
    assert posterior(scores + 5, 0.05) == pytest.approx(p)  # only differences matter
    assert posterior(scores, 1e-4)[0] == pytest.approx([1, 0, 0])  # cold: the top-1 takes all
    with pytest.raises(ValueError, match="temperature"):
        posterior(scores, 0)


def test_two_equal_candidates_give_their_midpoint_and_half_their_distance():
    a, b = offset(-50, 0), offset(50, 0)
    estimate = weighted_position(np.array([a[0], b[0]]), np.array([a[1], b[1]]), np.array([1.0, 1.0]))
    assert metres(estimate.lat, estimate.lon, LAT0, LON0) < 0.01
    assert estimate.radius_m == pytest.approx(R95 * 50, rel=1e-4)
    assert estimate.weights == pytest.approx((0.5, 0.5))


def test_one_candidate_keeps_its_tiles_own_spread():
    estimate = weighted_position(np.array([LAT0]), np.array([LON0]), np.array([1.0]), np.array([140.0]))
    assert (estimate.lat, estimate.lon) == pytest.approx((LAT0, LON0))
    assert estimate.radius_m == pytest.approx(R95 * 140 / math.sqrt(6))  # uniform in the square tile


def test_the_centre_of_a_score_field_finds_a_point_between_the_tiles():
    # Tiles every 35 m; the true point lies off the grid. Scores fall off with distance from it (as
    # overlapping 140 m tiles' scores do around the right place).
    truth_east, truth_north = 12.0, -9.0
    grid = np.arange(-105, 106, 35.0)
    east, north = (v.ravel() for v in np.meshgrid(grid, grid))
    distance = np.hypot(east - truth_east, north - truth_north)
    scores = 0.8 * np.exp(-((distance / 60) ** 2))
    order = np.argsort(-scores)[:9]
    lats, lons = zip(*(offset(e, n) for e, n in zip(east[order], north[order], strict=True)), strict=True)
    # At 0.1 the softmax of this field is a smooth kernel of ~40 m (colder, it collapses onto the top-1,
    # which is what calibration guards against).
    estimate = weighted_position(np.array(lats), np.array(lons), posterior(scores[order], 0.1))
    truth = offset(truth_east, truth_north)
    top1_error = metres(lats[0], lons[0], *truth)
    refined_error = metres(estimate.lat, estimate.lon, *truth)
    assert top1_error > 10
    assert refined_error < top1_error / 3, (refined_error, top1_error)
    assert refined_error < estimate.radius_m


def test_calibration_recovers_the_temperature_that_generated_the_answers():
    rng = np.random.default_rng(0)
    true_temperature = 0.04
    scores = np.sort(rng.uniform(0.3, 0.7, (4000, 10)), axis=1)[:, ::-1]
    p = posterior(scores, true_temperature)
    truth = np.array([rng.choice(10, p=row) for row in p])
    truth[:500] = -1  # queries whose answer is not in the top-k are left out
    fitted = calibrate_temperature(scores, truth)
    step = TEMPERATURES[1] / TEMPERATURES[0]
    assert true_temperature / step**2 <= fitted <= true_temperature * step**2
    with pytest.raises(ValueError, match="nothing to calibrate"):
        calibrate_temperature(scores[:3], np.array([-1, -1, -1]))


def test_the_camera_stands_back_along_its_heading_as_the_synthetic_flights_record(tmp_path):
    import csv

    from locate.plane import camera_position
    from synth.cli.synth import main as synth_main

    args = ["--out", str(tmp_path), "--seed", "3", "--train-locations", "0", "--test-locations", "1"]
    args += ["--distractors", "0", "--views", "1", "--size", "48", "--quiet", "--workers", "1"]
    assert synth_main([*args, "--flights", "1", "--flight-length-m", "200", "--pitch-deg", "35"]) == 0
    with (tmp_path / "flights" / "flight-01" / "poses.csv").open() as f:
        rows = list(csv.DictReader(f))
    geod = Geod(ellps="WGS84")
    for row in rows:
        lat, lon = camera_position(
            float(row["centre_lat"]), float(row["centre_lon"]), float(row["altitude_m"]),
            float(row["heading_deg"]), float(row["pitch_deg"]),
        )  # fmt: skip
        assert geod.inv(lon, lat, float(row["lon"]), float(row["lat"]))[2] < 0.05
    assert camera_position(10.0, 20.0, 120.0, 33.0, 90.0) == pytest.approx((10.0, 20.0))
    with pytest.raises(ValueError, match="pitch"):
        camera_position(10.0, 20.0, 120.0, 33.0, 0.0)
