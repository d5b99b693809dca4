"""Live tracks and refined positions against a real server: a synthetic flight posted frame by frame over a
gallery of its world's orthomosaic; limits, TTL, keys, NMEA checksums, and /localize?refine=true."""

from __future__ import annotations

import csv
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from pyproj import Geod

from service.nmea import checksum
from tests.support.flights import flight_world as make_flight_world
from tests.support.servers import start_serve
from tests.support.service import assert_problem

pytest.importorskip("cv2", reason="OpenCV (the [refine] extra) is not installed")
GEOD = Geod(ellps="WGS84")
KEYS = {"X-API-Key": "pilot-one"}
OTHER = {"X-API-Key": "pilot-two"}
TTL_S = 6


@pytest.fixture(scope="module")
def flight_world(tmp_path_factory) -> Path:
    flight = [
        "--flight-length-m",
        "150",
        "--frame-spacing-m",
        "30",
        "--altitude-m",
        "80",
        "--flight-size",
        "384",
    ]
    return make_flight_world(tmp_path_factory.mktemp("tracks"), *flight)


@pytest.fixture(scope="module")
def server(flight_world):
    limits = ["--max-tracks", "2", "--track-max-frames", "4", "--track-ttl-s", str(TTL_S)]
    job, url = start_serve(
        "--satellite-index", str(flight_world / "index"), *limits,
        env={"ASA_TORCH_THREADS": "1", "ASA_API_KEYS": "pilot-one,pilot-two"},
    )  # fmt: skip
    with httpx.Client(base_url=url, timeout=120) as client:
        yield client
    job.terminate()
    job.communicate(timeout=30)


def frames(flight_world: Path) -> list[tuple[bytes, dict[str, str]]]:
    folder = flight_world / "set" / "flights" / "flight-01"
    with (folder / "poses.csv").open() as f:
        return [((folder / row["file"]).read_bytes(), row) for row in csv.DictReader(f)]


def metres(point: list[float], lat: float, lon: float) -> float:
    return float(GEOD.inv(point[0], point[1], lon, lat)[2])


def pose_params(row: dict[str, str]) -> dict[str, str]:
    return {
        "time_s": row["time_s"],
        "altitude_m": row["altitude_m"],
        "heading_deg": row["heading_deg"],
        "pitch_deg": row["pitch_deg"],
    }


def test_a_flight_posted_frame_by_frame_is_tracked_in_metres(server, flight_world):
    created = server.post("/tracks", headers=KEYS)
    assert created.status_code == 201, created.text
    track = created.json()["id"]
    assert len(track) >= 20 and created.json()["links"]["nmea"] == f"/tracks/{track}/nmea"
    answers = []
    for image, row in frames(flight_world):
        answer = server.post(f"/tracks/{track}/frames", params=pose_params(row), content=image, headers=KEYS)
        assert answer.status_code == 200, answer.text
        assert answer.headers["content-type"] == "application/geo+json"
        answers.append((answer.json(), row))
    feature, last = answers[-1]
    assert feature["geometry"]["type"] == "Point" and feature["properties"]["frame"] == len(answers)
    errors = [
        metres(f["geometry"]["coordinates"], float(r["centre_lat"]), float(r["centre_lon"]))
        for f, r in answers
    ]
    verified = [k for k, (f, _) in enumerate(answers) if f["properties"]["verified"]]
    assert len(verified) >= 2, errors
    after = errors[verified[0] :]  # once a frame is verified the track holds to metres ...
    assert sorted(after)[len(after) // 2] < 10, errors
    radii = [f["properties"]["radius_m"] for f, _ in answers[verified[0] :]]
    assert all(e <= r for e, r in zip(after, radii, strict=True)), (after, radii)  # ... and says how sure
    best, row = answers[verified[-1]]
    camera = best["properties"]["camera"]["coordinates"]  # the drone, not the ground point it looks at:
    assert metres(camera, float(row["lat"]), float(row["lon"])) < errors[verified[-1]] + 1.0
    assert metres(camera, float(row["centre_lat"]), float(row["centre_lon"])) > 50
    assert len(feature["properties"]["candidates"]) == 5

    path = server.get(f"/tracks/{track}", headers=KEYS).json()
    line, *points = path["features"]
    assert line["geometry"]["type"] == "LineString" and len(line["geometry"]["coordinates"]) == 4  # kept
    assert line["properties"] == {"frames": 4, "total_frames": len(answers)}
    assert [p["properties"]["frame"] for p in points] == list(range(len(answers) - 3, len(answers) + 1))

    nmea = server.get(f"/tracks/{track}/nmea", headers=KEYS)
    assert nmea.status_code == 200 and nmea.headers["content-type"].startswith("text/plain")
    gga, rmc = nmea.text.split("\r\n")[:2]
    for sentence in (gga, rmc):
        body, _, check = sentence[1:].partition("*")
        assert check == checksum(body)
    fields = gga.split(",")
    assert (
        fields[0] == "$GPGGA" and fields[6] in {"1", "6"} and fields[9] == f"{float(row['altitude_m']):.1f}"
    )
    lat = int(fields[2][:2]) + float(fields[2][2:]) / 60
    assert fields[3] == "N" and lat == pytest.approx(feature["geometry"]["coordinates"][1], abs=1e-6)
    assert rmc.split(",")[0] == "$GPRMC" and rmc.split(",")[2] == "A"

    assert_problem(server.get(f"/tracks/{track}", headers=OTHER), 404)  # another key's track
    assert_problem(server.get(f"/tracks/{track}"), 401)
    earlier = {**pose_params(last), "time_s": "0"}
    image = frames(flight_world)[0][0]
    assert_problem(server.post(f"/tracks/{track}/frames", params=earlier, content=image, headers=KEYS), 422)
    for partial in ({"altitude_m": "80"}, {"east_m": "30"}):  # a pose or a displacement needs all its parts
        answer = server.post(f"/tracks/{track}/frames", params=partial, content=image, headers=KEYS)
        assert_problem(answer, 422)
    assert_problem(server.post(f"/tracks/{track}/frames", content=b"not an image", headers=KEYS), 415)
    assert server.delete(f"/tracks/{track}", headers=KEYS).status_code == 204
    assert_problem(server.get(f"/tracks/{track}", headers=KEYS), 410)
    assert_problem(server.get("/tracks/no-such-track", headers=KEYS), 404)


def test_track_limits_and_idle_expiry(server):
    first, second = (server.post("/tracks", headers=KEYS).json()["id"] for _ in range(2))
    body = assert_problem(server.post("/tracks", headers=OTHER), 429)  # the server holds at most two
    assert "2 live tracks" in body["detail"]
    assert_problem(server.get(f"/tracks/{first}/nmea", headers=KEYS), 409)  # no frame yet
    time.sleep(TTL_S + 0.5)
    assert_problem(server.get(f"/tracks/{first}", headers=KEYS), 410)
    assert_problem(server.get(f"/tracks/{second}", headers=KEYS), 410)
    assert server.post("/tracks", headers=OTHER).status_code == 201  # room again


def test_localize_refine_with_a_prior_searches_every_candidate_inside_it(server, flight_world):
    image, row = frames(flight_world)[2]
    lat, lon = float(row["centre_lat"]), float(row["centre_lon"])
    prior = {"lat": lat + 0.0009, "lon": lon, "radius_m": 250}  # centred 100 m off the truth
    params = {"refine": "true", "top_k": 2, **prior, **pose_params(row)}
    answer = server.post("/localize", params=params, content=image, headers=KEYS)
    assert answer.status_code == 200, answer.text
    body = answer.json()
    position = body["position"]
    assert len(body["features"]) == 2  # the answer lists top_k
    inside = server.post("/localize", params={"top_k": 100, **prior}, content=image, headers=KEYS).json()
    assert len(position["reranked"]) == position["tried"] == min(30, len(inside["features"])) > 5
    assert position["verified"]
    assert metres(position["ground"]["coordinates"], lat, lon) < 10


def test_localize_refine_places_a_frame_and_its_camera(server, flight_world):
    image, row = frames(flight_world)[1]
    answer = server.post(
        "/localize", params={"refine": "true", "top_k": 8, **pose_params(row)}, content=image, headers=KEYS
    )
    assert answer.status_code == 200, answer.text
    position = answer.json()["position"]
    assert set(position) == {
        "ground", "radius_m", "verified", "inliers", "confidence", "matcher", "tried", "footprint",
        "reranked", "camera",
    }  # fmt: skip
    assert len(position["reranked"]) == 8 and "refine" in answer.json()["timing_ms"]
    assert position["tried"] == 5  # SIFT verifies the top five
    assert position["matcher"] == "sift"  # the suite's matcher (ASA_MATCHER, tests/conftest.py)
    if position["verified"]:
        assert (
            metres(position["ground"]["coordinates"], float(row["centre_lat"]), float(row["centre_lon"])) < 10
        )
        ring = np.array(position["footprint"]["coordinates"][0])
        assert len(ring) == 5 and (ring[0] == ring[-1]).all() and position["confidence"] > 0.5
        west, south = ring.min(axis=0)
        east, north = ring.max(axis=0)
        lon, lat = position["ground"]["coordinates"]
        assert west < lon < east and south < lat < north  # the image's outline holds its centre
    else:
        assert position["footprint"] is None and position["confidence"] == 0
    plain = server.post("/localize", params={"top_k": 8}, content=image, headers=KEYS).json()
    assert "position" not in plain
    assert_problem(server.post("/localize", params={"altitude_m": "80"}, content=image, headers=KEYS), 422)
    pose_only = {k: v for k, v in pose_params(row).items() if k != "time_s"}
    assert_problem(server.post("/localize", params=pose_only, content=image, headers=KEYS), 422)
    assert_problem(server.post("/navigate", params={"refine": "true"}, content=image, headers=KEYS), 422)
