"""locate.flight and `asa-track`: a recorded flight localized per frame, refined and fused, in metres."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from pyproj import Geod

from index.errors import FlightRecordError
from locate.cli.track import main as track_main
from locate.flight import read_frames, track_flight
from locate.grid import MotionModel
from locate.posterior import DEFAULT_TEMPERATURE
from locate.refine import Refinement, VerifiedFix
from model.errors import PosesError
from model.metres import metre_errors
from tests.support import REPO
from tests.support.flights import flight_world
from tests.support.matchers import learned

GEOD = Geod(ellps="WGS84")
LAT0, LON0 = 35.0, 139.0


def moved(lat: float, lon: float, east: float, north: float) -> tuple[float, float]:
    lon2, lat2, _ = GEOD.fwd(lon, lat, math.degrees(math.atan2(east, north)), math.hypot(east, north))
    return lat2, lon2


def write_flight(folder: Path, names: list[str], times: list[float] | None) -> None:
    folder.mkdir()
    for name in names:
        (folder / name).write_bytes(b"")
    if times is not None:
        with (folder / "poses.csv").open("w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["file", "time_s", "centre_lat", "centre_lon"])
            for name, t in zip(names, times, strict=True):
                writer.writerow([name, t, LAT0, LON0])


def test_a_flight_folder_gives_its_frames_in_order_with_times_and_truth(tmp_path):
    write_flight(tmp_path / "f", ["frame-0002.jpeg", "frame-0001.jpeg", "notes.txt"], None)
    flight = read_frames(tmp_path / "f", frame_interval_s=2.0)
    assert [p.name for p in flight.paths] == ["frame-0001.jpeg", "frame-0002.jpeg"]
    assert flight.times_s.tolist() == [0.0, 2.0] and flight.truth is None
    write_flight(tmp_path / "g", ["a.jpg", "b.jpg"], [0.0, 3.5])
    flight = read_frames(tmp_path / "g", tmp_path / "g" / "poses.csv")
    assert flight.times_s.tolist() == [0.0, 3.5] and flight.truth.shape == (2, 2)
    (tmp_path / "g" / "c.jpg").write_bytes(b"")
    with pytest.raises(PosesError, match=r"no pose for c\.jpg"):
        read_frames(tmp_path / "g")
    with pytest.raises(FlightRecordError, match="not a folder"):
        read_frames(tmp_path / "f" / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FlightRecordError, match=r"no \.jpg"):
        read_frames(tmp_path / "empty")


def test_fusing_scripted_scores_beats_the_top1_tile():
    rng = np.random.default_rng(4)
    grid = np.arange(-350, 351, 35.0)
    east, north = (v.ravel() for v in np.meshgrid(grid, grid))
    latlon = np.array([moved(LAT0, LON0, e, n) for e, n in zip(east, north, strict=True)])
    heading = np.cumsum(np.full(30, 0.1))
    path = np.array([-250.0, 0.0]) + np.cumsum(30 * np.stack([np.sin(heading), np.cos(heading)], 1), 0)
    scores = []
    for t, (pe, pn) in enumerate(path):
        d = np.hypot(east - pe - (500 if t % 7 == 3 else 0), north - pn)  # every 7th frame looks elsewhere
        scores.append(0.6 + 0.25 * np.exp(-((d / 60) ** 2)) + rng.normal(0, 0.03, len(d)))
    truth = np.array([moved(LAT0, LON0, pe, pn) for pe, pn in path])
    estimates = track_flight(latlon, np.array(scores), np.arange(30) * 3.0, 0.02, MotionModel(15.0))
    top_tile, fused = (metre_errors(estimates[k], truth) for k in ("top_tile", "fused"))
    assert fused["median_m"] < top_tile["median_m"] and fused["p95_m"] < top_tile["p95_m"] / 2
    assert estimates["fused_radius_m"].shape == estimates["posterior_radius_m"].shape == (30,)


def test_asa_track_end_to_end_on_a_synthetic_flight(tmp_path):
    flight_world(tmp_path, "--flight-length-m", "150", "--frame-spacing-m", "50", size=64)
    flight = tmp_path / "set" / "flights" / "flight-01"
    out = tmp_path / "track.json"
    args = [str(tmp_path / "index"), str(flight), "--truth", str(flight / "poses.csv"), "--json", str(out)]
    assert track_main([*args, "--no-refine"]) == 0
    report = json.loads(out.read_text())
    assert len(report["frames"]) == 4 and report["temperature"] == pytest.approx(DEFAULT_TEMPERATURE)
    assert set(report["metrics"]) == {"top_tile", "posterior", "fused"} and not report["refine"]
    assert all(row["count"] == 4 for row in report["metrics"].values())
    assert {"lat", "lon", "radius_m"} <= set(report["frames"][0]["fused"])


class ScriptedVerifier:
    """Places each frame where `placed` says (verified), and nothing around or inside a track."""

    def __init__(self, placed: np.ndarray, around: np.ndarray | None = None) -> None:
        self.placed, self.truth = placed, around  # with `around`: a frame verifies around its true place

    def frame_candidates(self, t, order, scores, temperature) -> Refinement:
        lat, lon = self.placed[t]
        return Refinement(float(lat), float(lon), 10.0, True, 50, tuple(range(len(order))), "scripted")

    def frame_around(self, t, lat, lon):
        if self.truth is None or metre_errors(np.array([[lat, lon]]), self.truth[t : t + 1])["mean_m"] > 30:
            return None
        return VerifiedFix(float(self.truth[t, 0]), float(self.truth[t, 1]), 50, 1.0, ())

    def frame_inside(self, t, fix, scores, temperature):
        return None

    def each(self, frames, desc):
        return frames


def test_a_false_verification_the_grid_outvotes_does_not_start_the_track():
    rng = np.random.default_rng(5)
    grid = np.arange(-700, 701, 35.0)
    east, north = (v.ravel() for v in np.meshgrid(grid, grid))
    latlon = np.array([moved(LAT0, LON0, e, n) for e, n in zip(east, north, strict=True)])
    path = np.array([[-300.0 + 30 * t, 0.0] for t in range(12)])
    scores = []
    for pe, pn in path:
        d = np.hypot(east - pe, north - pn)
        scores.append(0.6 + 0.25 * np.exp(-((d / 60) ** 2)) + rng.normal(0, 0.03, len(d)))
    truth = np.array([moved(LAT0, LON0, e, n) for e, n in path])
    placed = truth.copy()
    placed[0] = moved(LAT0, LON0, 350.0, 450.0)  # the first frame verified on a look-alike ~760 m away
    estimates = track_flight(
        latlon, np.array(scores), np.arange(12) * 3.0, 0.02, MotionModel(15.0), 10, ScriptedVerifier(placed)
    )
    errors = metre_errors(estimates["fused"], truth)
    assert errors["p95_m"] < 20, errors  # the look-alike pulled the first frames to it when it was trusted
    assert not estimates["fused_verified"][0] and estimates["fused_verified"][1:].all()
    retried = track_flight(
        latlon, np.array(scores), np.arange(12) * 3.0, 0.02, MotionModel(15.0), 10,
        ScriptedVerifier(placed, around=truth),
    )  # fmt: skip
    assert retried["fused_verified"].all()  # dropped, the first frame was verified again around the track
    assert metre_errors(retried["fused"][:1], truth[:1])["mean_m"] < 1.0


def test_asa_track_refuses_bad_requests_in_one_line(tmp_path, capsys):
    assert track_main([str(tmp_path), str(tmp_path), "--fit-temperature"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("asa-track: error: --fit-temperature needs --truth") and err.count("\n") == 1


@pytest.mark.parametrize("matcher", ["sift", pytest.param("aliked", marks=learned)])
def test_asa_track_refine_verifies_frames_and_places_them_in_metres(tmp_path, matcher):
    pytest.importorskip("cv2", reason="OpenCV (the [refine] extra) is not installed")
    oblique = ["--flight-length-m", "120", "--frame-spacing-m", "30", "--altitude-m", "80"]
    flight_world(tmp_path, *oblique, "--flight-size", "384")
    flight = tmp_path / "set" / "flights" / "flight-01"
    out = tmp_path / "track.json"
    args = [str(tmp_path / "index"), str(flight), "--truth", str(flight / "poses.csv"), "--refine"]
    assert track_main([*args, "--matcher", matcher, "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["matcher"] == matcher  # the learned one turned north-up by poses.csv's headings
    assert report["refine"] and report["verification"]["fused_verified_percent"] >= 40  # 2 of 5 frames
    assert report["verification"]["recall_at_1_reranked"] >= report["verification"]["recall_at_1"]
    metrics = report["metrics"]
    assert set(metrics) == {"top_tile", "posterior", "verified", "fused"}
    assert metrics["fused"]["median_m"] < 10 and metrics["fused"]["MA@50m"] == 100
    assert metrics["verified"]["mean_m"] <= metrics["top_tile"]["mean_m"]
    assert all("verified" in frame["fused"] for frame in report["frames"])


def test_frame_times_come_from_exif_when_no_pose_table_gives_them(tmp_path):
    from PIL import Image

    folder = tmp_path / "exif"
    folder.mkdir()
    stamps = [("2026:12:15 06:30:01", "25"), ("2026:12:15 06:30:04", "75"), ("2026:12:15 06:30:07", "00")]
    for k, (stamp, sub) in enumerate(stamps):
        exif = Image.Exif()
        exif.get_ifd(0x8769).update({0x9003: stamp, 0x9291: sub})
        Image.new("RGB", (32, 24), (90, 120, 30)).save(folder / f"f{k}.jpg", exif=exif)
    assert read_frames(folder).times_s == pytest.approx([0.0, 3.5, 5.75])
    exif = Image.Exif()
    exif.get_ifd(0x8769).update({0x9003: "2026:12:15 06:29:00"})  # a frame before the first
    Image.new("RGB", (32, 24)).save(folder / "f3.jpg", exif=exif)
    assert read_frames(folder, frame_interval_s=2.0).times_s.tolist() == [0.0, 2.0, 4.0, 6.0]  # file order


def test_autopilot_displacements_carry_the_track_through_frames_that_match_nothing():
    rng = np.random.default_rng(8)
    grid = np.arange(-350, 351, 35.0)
    east, north = (v.ravel() for v in np.meshgrid(grid, grid))
    latlon = np.array([moved(LAT0, LON0, e, n) for e, n in zip(east, north, strict=True)])
    path = np.array([[-200.0 + 30 * t, 40.0 + 10 * t] for t in range(12)])
    scores = [0.6 + rng.normal(0, 0.01, len(east)) for _ in path]  # no frame matches anything ...
    d = np.hypot(east - path[0, 0], north - path[0, 1])
    scores[0] = 0.6 + 0.3 * np.exp(-((d / 40) ** 2))  # ... but the first
    moves = [None] + [tuple(step) for step in np.diff(path, axis=0)]
    truth = np.array([moved(LAT0, LON0, e, n) for e, n in path])
    args = (latlon, np.array(scores), np.arange(12) * 3.0, 0.02, MotionModel(15.0))
    blind = metre_errors(track_flight(*args)["fused"], truth)
    guided = metre_errors(track_flight(*args, displacements=moves)["fused"], truth)
    assert guided["p95_m"] < 40 and guided["mean_m"] < blind["mean_m"] / 2, (guided, blind)


def test_asa_track_names_a_missing_truth_table_in_one_line(tmp_path, capsys):
    flight = tmp_path / "flight"
    write_flight(flight, ["frame-0001.jpeg"], None)
    missing = flight / "poses.csv"
    assert track_main([str(tmp_path), str(flight), "--truth", str(missing)]) == 2
    err = capsys.readouterr().err
    assert err == f"asa-track: error: pose table not found: {missing}\n"


def test_asa_track_prints_each_frame_and_verifies_by_default_where_opencv_is(tmp_path, capsys):
    pytest.importorskip("cv2", reason="OpenCV (the [refine] extra) is not installed")
    flight_world(tmp_path, "--flight-length-m", "150", "--frame-spacing-m", "50", size=64)
    flight = tmp_path / "set" / "flights" / "flight-01"
    capsys.readouterr()  # what building the world printed
    assert track_main([str(tmp_path / "index"), str(flight), "--no-progress"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("verified: ")  # verification ran without being asked for
    header = next(k for k, line in enumerate(out) if line.split()[:2] == ["file", "time_s"])
    rows = [line.split() for line in out[header + 1 :]]
    assert [r[0] for r in rows] == [f"frame-{k:04d}.jpeg" for k in range(1, 5)]
    assert all(r[-1] in ("yes", "no") and float(r[4]) > 0 for r in rows)  # verified, radius in metres


def test_verification_shows_progress_on_a_terminal_only(tmp_path):
    pytest.importorskip("cv2", reason="OpenCV (the [refine] extra) is not installed")
    import fcntl
    import os
    import pty
    import struct
    import subprocess
    import sys
    import termios

    flight_world(tmp_path, "--flight-length-m", "150", "--frame-spacing-m", "50", size=64)
    command = [sys.executable, "-m", "locate.cli.track", str(tmp_path / "index")]
    command += [str(tmp_path / "set" / "flights" / "flight-01"), "--json", str(tmp_path / "t.json")]
    piped = subprocess.run(command, capture_output=True, text=True, cwd=REPO, check=True)
    assert "verify candidates" not in piped.stderr  # not a terminal: no bar
    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 100, 0, 0))  # a 100-column terminal
    with subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=follower, cwd=REPO) as job:
        os.close(follower)
        seen = b""
        while True:
            try:
                chunk = os.read(leader, 4096)
            except OSError:  # the terminal closed with the process
                break
            if not chunk:
                break
            seen += chunk
    os.close(leader)
    assert job.returncode == 0
    assert b"verify candidates" in seen and b"verify around the track 2/2" in seen
