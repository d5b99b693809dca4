"""model.poses (the one reader and writer of poses.csv) and model.metres (the one set of metre errors)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pyproj import Geod

from model.errors import PosesError, UserError
from model.metres import METRE_THRESHOLDS, metre_errors
from model.poses import COLUMNS, Pose, read_poses, write_poses

GEOD = Geod(ellps="WGS84")
LAT0, LON0 = 35.0, 139.0


def moved(lat: float, lon: float, east: float, north: float) -> tuple[float, float]:
    lon2, lat2, _ = GEOD.fwd(lon, lat, math.degrees(math.atan2(east, north)), math.hypot(east, north))
    return lat2, lon2


def test_metre_errors_of_estimates():
    truth = np.array([[LAT0, LON0]] * 4)
    estimates = np.array([moved(LAT0, LON0, 0, d) for d in (10, 20, 40, 90)])
    metrics = metre_errors(estimates, truth)
    assert metrics["median_m"] == pytest.approx(30, abs=0.01)
    assert metrics["mean_m"] == pytest.approx(40.0, abs=0.01)
    assert (metrics["MA@5m"], metrics["MA@25m"], metrics["MA@50m"]) == (0.0, 50.0, 75.0)
    assert metrics["MA@100m"] == 100.0
    assert 40 < metrics["p95_m"] <= 90
    assert metrics["count"] == 4
    assert set(metrics) == {"count", "mean_m", "median_m", "p95_m"} | {f"MA@{k}m" for k in METRE_THRESHOLDS}
    with pytest.raises(ValueError, match="no positions"):
        metre_errors(np.zeros((0, 2)), np.zeros((0, 2)))


def test_poses_round_trip_with_the_written_precision(tmp_path):
    poses = [
        Pose("frame-0001.jpeg", 0.0, LAT0, LON0, 120.0, 333.2341, 45.0, 35.000123456789, 139.0001),
        Pose("frame-0002.jpeg", 3.0004, LAT0 + 1e-4, LON0, 120.0, 0.0, 90.0, None, None),
    ]
    path = tmp_path / "poses.csv"
    write_poses(path, poses)
    assert path.read_text().splitlines()[0] == ",".join(COLUMNS)  # no move columns when no pose has one
    back = read_poses(path)
    assert list(back) == ["frame-0001.jpeg", "frame-0002.jpeg"]
    first, second = back.values()
    assert first.heading_deg == 333.234 and first.centre == (35.00012346, 139.0001) and first.move is None
    assert second.time_s == 3.0 and second.centre is None
    write_poses(path, [Pose("a.jpg", 0.0, east_m=1.5, north_m=-2.0)])
    assert read_poses(path)["a.jpg"].move == (1.5, -2.0)


def test_bad_pose_tables_are_user_errors_naming_file_row_and_column(tmp_path):
    with pytest.raises(PosesError, match="pose table not found"):
        read_poses(tmp_path / "missing.csv")
    bad = tmp_path / "poses.csv"
    bad.write_text("name,lat\nx.jpg,1\n")
    with pytest.raises(PosesError, match="no 'file' column"):
        read_poses(bad)
    bad.write_text("file,time_s,lat\na.jpg,0,35\nb.jpg,soon,35\n")
    with pytest.raises(PosesError, match=r"poses\.csv:3: time_s is not a number: 'soon'"):
        read_poses(bad)
    bad.write_text("file,centre_lat\na.jpg,nan\n")
    with pytest.raises(PosesError, match="centre_lat is not finite"):
        read_poses(bad)
    assert issubclass(PosesError, UserError)
