"""`asa-synth --flights`: UAV flights with ground-truth poses that match the camera that rendered them.

Poses are written with 8 decimals of a degree (~1 mm), so metre checks allow a centimetre."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from model.poses import COLUMNS as POSE_COLUMNS
from synth.camera import heading_camera
from synth.cli.synth import main as synth_main
from synth.flight import FOV_DEG, TURN_RADIUS_M, FlightSpec
from synth.geo import WGS84, LocalFrame

SIZE = 96


def synth(out: Path, *extra: str) -> int:
    args = ["--out", str(out), "--seed", "5", "--train-locations", "0", "--test-locations", "3"]
    args += ["--distractors", "0", "--views", "1", "--size", str(SIZE), "--workers", "1", "--quiet"]
    return synth_main(args + list(extra))


FLIGHT = ["--flights", "2", "--flight-length-m", "600", "--frame-spacing-m", "40", "--altitude-m", "110"]


@pytest.fixture(scope="module")
def flown(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("flown")
    assert synth(root, *FLIGHT, "--pitch-deg", "40") == 0
    return root


def poses(folder: Path) -> list[dict[str, str]]:
    with (folder / "poses.csv").open() as f:
        return list(csv.DictReader(f))


def local(root: Path, lat: float, lon: float) -> np.ndarray:
    world = json.loads((root / "synth.json").read_text())["world"]
    frame = LocalFrame(world["origin_lat"], world["origin_lon"])
    east, north = frame.from_crs(WGS84, np.array([lon]), np.array([lat]))
    return np.array([east[0], north[0]])


def test_layout_frames_and_pose_table(flown):
    flights = sorted(p.name for p in (flown / "flights").iterdir())
    assert flights == ["flight-01", "flight-02"]
    for name in flights:
        rows = poses(flown / "flights" / name)
        assert tuple(rows[0]) == POSE_COLUMNS
        assert len(rows) == 600 // 40 + 1
        assert [r["file"] for r in rows] == [f"frame-{k:04d}.jpeg" for k in range(1, len(rows) + 1)]
        assert all((flown / "flights" / name / r["file"]).is_file() for r in rows)
        times = [float(r["time_s"]) for r in rows]
        assert times == pytest.approx([k * 40 / 10 for k in range(len(rows))])  # 10 m/s by default
    meta = json.loads((flown / "synth.json").read_text())["flights"]
    assert (meta["count"], meta["spacing_m"], meta["pitch_deg"], meta["fov_deg"]) == (2, 40.0, 40.0, FOV_DEG)


def test_the_image_centre_is_the_recorded_ground_point(flown):
    rows = poses(flown / "flights" / "flight-01")
    for row in rows:
        camera_at = local(flown, float(row["lat"]), float(row["lon"]))
        centre = local(flown, float(row["centre_lat"]), float(row["centre_lon"]))
        altitude, heading, pitch = (float(row[k]) for k in ("altitude_m", "heading_deg", "pitch_deg"))
        camera = heading_camera(np.array([*camera_at, altitude]), heading, pitch, FOV_DEG, SIZE)
        pixel, depth = camera.project(np.array([[*centre, 0.0]]))
        assert depth[0] > 0
        assert pixel[0] == pytest.approx([SIZE / 2, SIZE / 2], abs=0.01)
        assert np.linalg.norm(centre - camera_at) == pytest.approx(
            altitude / math.tan(math.radians(pitch)), abs=0.01
        )
        bearing = math.degrees(math.atan2(*(centre - camera_at))) % 360  # it looks ahead along its heading
        assert min(abs(bearing - heading), 360 - abs(bearing - heading)) < 1e-3


def test_paths_are_smooth_and_stay_inside_the_world(flown):
    west, south, east, north = json.loads((flown / "synth.json").read_text())["world"]["extent_m"]
    for name in ("flight-01", "flight-02"):
        rows = poses(flown / "flights" / name)
        points = np.array([local(flown, float(r["lat"]), float(r["lon"])) for r in rows])
        steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
        assert steps == pytest.approx(40, rel=0.02)  # chords of arcs of >= 150 m radius
        headings = np.array([float(r["heading_deg"]) for r in rows])
        turn = np.abs((np.diff(headings) + 180) % 360 - 180)
        assert turn.max() <= math.degrees(2 * 40 / TURN_RADIUS_M[0]) + 1e-6  # no kinks
        centres = np.array([local(flown, float(r["centre_lat"]), float(r["centre_lon"])) for r in rows])
        assert (centres[:, 0] > west + 100).all() and (centres[:, 0] < east - 100).all()
        assert (centres[:, 1] > south + 100).all() and (centres[:, 1] < north - 100).all()
        reach = FlightSpec(count=2, length_m=600, altitude_m=110, pitch_deg=40).reach_m
        assert reach > 250  # the top edge of a 40-deg frame sees ~12.5 deg below the horizon: ~500 m ahead
        # all the ground a frame shows is painted
        far = points + reach * np.stack([np.sin(np.radians(headings)), np.cos(np.radians(headings))], axis=1)
        assert (far[:, 0] > west).all() and (far[:, 0] < east).all()
        assert (far[:, 1] > south).all() and (far[:, 1] < north).all()


def test_flights_are_deterministic_and_differ_between_flights(flown, tmp_path):
    assert synth(tmp_path, *FLIGHT, "--pitch-deg", "40") == 0
    for name in ("flight-01", "flight-02"):
        for path in (flown / "flights" / name).iterdir():
            assert (tmp_path / "flights" / name / path.name).read_bytes() == path.read_bytes()
    assert poses(flown / "flights" / "flight-01") != poses(flown / "flights" / "flight-02")


def test_nadir_frames_look_straight_down(tmp_path):
    assert synth(tmp_path, "--flights", "1", "--flight-length-m", "100", "--pitch-deg", "90") == 0
    for row in poses(tmp_path / "flights" / "flight-01"):
        assert (row["centre_lat"], row["centre_lon"]) == (row["lat"], row["lon"])


def test_the_world_grows_to_hold_the_flights(tmp_path):
    assert synth(tmp_path / "plain") == 0
    assert synth(tmp_path / "flown", "--flights", "1", "--flight-length-m", "2000") == 0
    extent = {
        k: json.loads((tmp_path / k / "synth.json").read_text())["world"]["extent_m"]
        for k in ("plain", "flown")
    }
    spec = FlightSpec(count=1, length_m=2000)
    assert extent["flown"][2] >= spec.world_half_m() > extent["plain"][2]
    for k in ("plain", "flown"):  # the same locations are written either way
        assert len(list((tmp_path / k / "test" / "gallery_satellite").iterdir())) == 3


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--flights", "1", "--pitch-deg", "10"], "--pitch-deg must be in [20, 90]"),
        (["--flights", "1", "--frame-spacing-m", "0"], "--frame-spacing-m must be"),
        (["--flights", "-1"], "--flights must be >= 0"),
        (["--flights", "1", "--world", "x.tif"], "not supported"),
    ],
)
def test_bad_flight_options_fail_with_one_line(tmp_path, capsys, extra, message):
    assert synth(tmp_path / "set", *extra) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "set").exists()
