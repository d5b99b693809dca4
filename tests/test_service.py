"""The REST service: answers, GeoJSON shape, priors, gallery images, health and metrics, micro-batching,
back-pressure, and bad input that must never become a 5xx."""

from __future__ import annotations

import io
import json
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from service.app import create_app
from tests.support.region import drone_photo, png_bytes, satellite_tile
from tests.support.service import PROBLEM, assert_problem, settings


@pytest.fixture(scope="module")
def client(region):
    with TestClient(create_app(settings(region)), raise_server_exceptions=False) as c:
        yield c


# --- answers ------------------------------------------------------------------------------------------------


def test_localize_returns_ranked_geojson(client, region):
    tile = satellite_tile(region, 2)
    response = client.post("/localize?top_k=3", files={"image": tile.open("rb")})
    assert response.status_code == 200 and response.headers["content-type"] == "application/geo+json"
    body = response.json()
    assert body["type"] == "FeatureCollection" and len(body["features"]) == 3
    first = body["features"][0]["properties"]
    assert first["name"] == tile.parent.name and first["rank"] == 1  # a gallery tile finds itself
    assert first["score"] == pytest.approx(1.0, abs=1e-4)
    for feature in body["features"]:
        p = feature["properties"]
        assert p["score"] == pytest.approx(1 - p["distance"] / 2, abs=1e-5)
        ring = feature["geometry"]["coordinates"][0]
        lon, lat = p["center"]
        assert feature["geometry"]["type"] == "Polygon" and ring[0] == ring[-1]
        assert min(q[0] for q in ring) < lon < max(q[0] for q in ring)  # [lon, lat] positions
        assert min(q[1] for q in ring) < lat < max(q[1] for q in ring)
    scores = [f["properties"]["score"] for f in body["features"]]
    assert scores == sorted(scores, reverse=True)
    assert body["best"] == {"type": "Point", "coordinates": first["center"]}
    assert body["model"]["checkpoint_sha256"] and body["index"]["view"] == "satellite"
    assert set(body["timing_ms"]) >= {"decode", "preprocess", "inference", "search", "total"}


def test_raw_body_equals_multipart(client, region):
    photo = drone_photo(region)
    raw = client.post("/localize", content=photo.read_bytes(), headers={"content-type": "image/jpeg"}).json()
    form = client.post("/localize", files={"image": photo.open("rb")}).json()
    assert [f["id"] for f in raw["features"]] == [f["id"] for f in form["features"]]
    assert np.allclose(
        [f["properties"]["score"] for f in raw["features"]],
        [f["properties"]["score"] for f in form["features"]],
        atol=1e-6,
    )


def test_prior_restricts_to_radius(client, region):
    everything = client.post("/localize?top_k=100", content=drone_photo(region).read_bytes()).json()
    lon, lat = everything["features"][-1]["properties"]["center"]
    near = client.post(
        f"/localize?top_k=100&lat={lat}&lon={lon}&radius_m=1", content=drone_photo(region).read_bytes()
    )
    ids = [f["id"] for f in near.json()["features"]]
    assert ids == [everything["features"][-1]["id"]]
    far = client.post("/localize?lat=0&lon=0&radius_m=10", content=drone_photo(region).read_bytes()).json()
    assert far["features"] == [] and far["best"] is None


def test_navigate_returns_flight_images_and_null_geometry(client, region):
    tile = satellite_tile(region, 0)
    body = client.post("/navigate?top_k=100", files={"image": tile.open("rb")}).json()
    names = [f["properties"]["name"] for f in body["features"]]
    assert len(names) == 17  # 8 locations x 2 views + the stray photo
    assert names[0].split("/")[0] == tile.parent.name  # its own location's views come first
    stray = next(f for f in body["features"] if f["properties"]["name"] == "unknown-place/photo.jpg")
    assert stray["geometry"] is None and stray["properties"]["center"] is None


def test_navigate_without_drone_index_is_404(region):
    with TestClient(create_app(settings(region, drone_index=None))) as c:
        assert_problem(c.post("/navigate", content=satellite_tile(region).read_bytes()), 404)
        assert c.get("/readyz").json()["drone_vectors"] is None


def test_gallery_images_by_id_only(client):
    tile = client.get("/tiles/3?size=32")
    assert tile.status_code == 200 and tile.headers["content-type"] == "image/jpeg"
    assert max(Image.open(io.BytesIO(tile.content)).size) == 32
    assert client.get("/flight-images/0").status_code == 200
    assert_problem(client.get("/tiles/9999"), 404)
    assert_problem(client.get("/tiles/-1"), 422)
    for traversal in ("/tiles/..%2F..%2Fetc%2Fpasswd", "/tiles/../../etc/passwd", "/tiles/%2Fetc%2Fpasswd"):
        response = client.get(traversal)  # never a file: an unknown route or an invalid id
        assert response.status_code in (404, 422) and response.headers["content-type"] == PROBLEM


def test_health_ready_metrics_page(client, region):
    assert client.get("/healthz").json() == {"status": "alive"}
    ready = client.get("/readyz").json()
    indexes = ready.pop("indexes")
    assert ready.pop("worker") == os.getpid()  # the test client runs the app in this process
    assert ready == {"status": "ready", "satellite_vectors": 8, "drone_vectors": 17}
    assert {view: i["count"] for view, i in indexes.items()} == {"satellite": 8, "drone": 17}
    client.post("/localize", content=drone_photo(region).read_bytes())
    text = client.get("/metrics").text
    for needle in (
        'asa_requests_total{endpoint="/localize",status="200"}',
        'asa_stage_seconds_count{stage="decode"}',
        'asa_stage_seconds_count{stage="inference"}',
        "asa_batch_size_count",
        "asa_queue_depth",
        'asa_index_vectors{view="drone"} 17.0',
        f'asa_index_info{{version="{indexes["drone"]["version"]}",view="drone"}} 1.0',
        'asa_setting{name="max_batch_size"} 16.0',
        "asa_ready 1.0",
    ):
        assert needle in text, needle
    page = client.get("/")
    assert page.status_code == 200 and "/static/app.js" in page.text
    assert client.get("/static/app.js").status_code == 200
    assert "/localize" in client.get("/openapi.json").json()["paths"]


def test_not_ready_before_start(region):
    c = TestClient(create_app(settings(region)))  # no `with`: the lifespan never ran
    assert c.get("/healthz").status_code == 200
    body = assert_problem(c.get("/readyz"), 503)
    assert "loading" in body["detail"]
    assert_problem(c.post("/localize", content=b"x"), 503)


# --- bad input ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "content, status, words",
    [
        (b"", 400, "no image"),
        (b"this is not an image", 415, "not a JPEG"),
        (b"GIF89a" + b"\0" * 100, 415, "not a JPEG"),
        (b"\x89PNG\r\n\x1a\n" + b"\0" * 40, 400, ""),
    ],
)
def test_unusable_bodies(client, content, status, words):
    body = assert_problem(
        client.post("/localize", content=content, headers={"content-type": "image/jpeg"}), status
    )
    assert words in body["detail"]


def test_truncated_and_corrupt_images_are_400(client, region):
    jpeg = drone_photo(region).read_bytes()
    assert_problem(client.post("/localize", content=jpeg[: len(jpeg) // 2]), 400)
    png = png_bytes(Image.new("RGB", (64, 64), "red"))
    corrupt = png[:60] + bytes(b ^ 0xFF for b in png[60:90]) + png[90:]
    assert_problem(client.post("/localize", content=corrupt), 400)


def test_decompression_bomb_refused_from_header(client):
    bomb = png_bytes(Image.new("1", (20_000, 20_000)))  # 400 M pixels in a few kilobytes
    assert len(bomb) < 100_000
    started = time.perf_counter()
    body = assert_problem(client.post("/localize", content=bomb), 413)
    assert time.perf_counter() - started < 5 and "pixels" in body["detail"]


def test_body_size_cap(region):
    with TestClient(create_app(settings(region, max_body_bytes=4096))) as c:
        assert_problem(c.post("/localize", content=b"\xff" * 5000), 413)

        def chunks():  # no Content-Length: the cap must hold while streaming
            for _ in range(100):
                yield b"\xff" * 1000

        assert_problem(c.post("/localize", content=chunks()), 413)


def test_too_small_image(client):
    body = assert_problem(client.post("/localize", content=png_bytes(Image.new("RGB", (8, 64)))), 400)
    assert "too small" in body["title"].lower()


@pytest.mark.parametrize("mode", ["1", "L", "LA", "P", "RGBA", "CMYK", "I;16", "F", "I"])
def test_every_pillow_mode_is_accepted(client, region, mode):
    base = Image.open(satellite_tile(region)).convert("RGB")
    image = base.convert("L").convert(mode) if mode in ("I;16", "F", "I") else base.convert(mode)
    fmt = "JPEG" if mode == "CMYK" else "TIFF" if mode in ("I;16", "F", "I") else "PNG"
    response = client.post("/localize", content=png_bytes(image, fmt))
    assert response.status_code == 200, response.text
    assert len(response.json()["features"]) == 5


def test_exif_orientation_is_applied(client, region):
    upright = Image.open(drone_photo(region)).convert("RGB")
    stored = upright.transpose(Image.Transpose.ROTATE_90)  # what a camera stores for orientation 6
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to display"

    def scores(data: bytes) -> list[float]:
        return [
            f["properties"]["score"]
            for f in client.post("/localize?top_k=8", content=data).json()["features"]
        ]

    tagged, plain = scores(png_bytes(stored, "PNG", exif=exif)), scores(png_bytes(upright, "PNG"))
    assert np.allclose(tagged, plain, atol=1e-5)  # lossless: the same pixels once turned upright
    assert not np.allclose(scores(png_bytes(stored, "PNG")), plain, atol=1e-3)  # the tag made the difference


def test_multi_frame_tiff_uses_the_first_frame(client, region):
    first = Image.open(satellite_tile(region, 1)).convert("RGB")
    other = Image.open(satellite_tile(region, 4)).convert("RGB")
    stack = png_bytes(first, "TIFF", save_all=True, append_images=[other])
    body = client.post("/localize", content=stack).json()
    assert body["features"][0]["properties"]["name"] == satellite_tile(region, 1).parent.name


@pytest.mark.parametrize(
    "query", ["top_k=0", "top_k=101", "top_k=abc", "lat=91&lon=0&radius_m=5", "lat=10&lon=10", "radius_m=-1"]
)
def test_bad_query_parameters_are_422(client, region, query):
    assert_problem(client.post(f"/localize?{query}", content=drone_photo(region).read_bytes()), 422)


def test_multipart_problems(client):
    assert_problem(client.post("/localize", files={"photo": ("a.jpg", b"123")}), 422)
    broken = client.post(
        "/localize",
        content=b"--xyz\r\nnonsense",
        headers={"content-type": "multipart/form-data; boundary=xyz"},
    )
    assert broken.status_code in (400, 422) and broken.headers["content-type"] == PROBLEM


def test_unexpected_error_is_a_500_problem_and_the_server_goes_on(client, region):
    describer = client.app.state.loaded.describer
    real = describer.describe_batch
    calls = []

    def fail_once(batch):
        calls.append(len(batch))
        if len(calls) == 1:
            raise RuntimeError("secret internal detail")
        return real(batch)

    describer.describe_batch = fail_once
    try:
        body = assert_problem(client.post("/localize", content=drone_photo(region).read_bytes()), 500)
        assert "secret" not in json.dumps(body)
        assert client.post("/localize", content=drone_photo(region).read_bytes()).status_code == 200
    finally:
        del describer.describe_batch


# --- throughput and back-pressure ---------------------------------------------------------------------------


def test_concurrent_requests_are_batched_with_the_same_answers(region):
    photos = [
        p
        for folder in sorted((region / "synth" / "test" / "query_drone").iterdir())
        for p in folder.iterdir()
    ]
    with TestClient(create_app(settings(region, max_wait_ms=300, max_batch_size=8))) as c:
        alone = [c.post("/localize", content=p.read_bytes()).json() for p in photos[:8]]
        with ThreadPoolExecutor(8) as pool:
            together = list(
                pool.map(lambda p: c.post("/localize", content=p.read_bytes()).json(), photos[:8])
            )
        assert max(r["batch_size"] for r in together) > 1
        for a, b in zip(alone, together, strict=True):
            assert [f["id"] for f in a["features"]] == [f["id"] for f in b["features"]]
            assert np.allclose(
                [f["properties"]["score"] for f in a["features"]],
                [f["properties"]["score"] for f in b["features"]],
                atol=1e-5,
            )
        assert "asa_batch_size_bucket" in c.get("/metrics").text


def slow_inference(client: TestClient, seconds: float) -> None:
    describer = client.app.state.loaded.describer
    real = describer.describe_batch

    def slow(batch):
        time.sleep(seconds)
        return real(batch)

    describer.describe_batch = slow


def test_full_queue_answers_503_with_retry_after(region):
    with TestClient(create_app(settings(region, queue_size=1, max_batch_size=1, max_wait_ms=0))) as c:
        slow_inference(c, 0.5)
        photo = drone_photo(region).read_bytes()
        with ThreadPoolExecutor(6) as pool:
            responses = list(pool.map(lambda _: c.post("/localize", content=photo), range(6)))
        statuses = sorted(r.status_code for r in responses)
        assert 200 in statuses and 503 in statuses and set(statuses) <= {200, 503}
        refused = next(r for r in responses if r.status_code == 503)
        assert refused.headers["retry-after"] and assert_problem(refused, 503)["title"] == "Service busy"
        assert 'asa_rejected_total{reason="queue_full"}' in c.get("/metrics").text


def test_request_past_its_timeout_is_503_and_dropped(region):
    with TestClient(
        create_app(settings(region, request_timeout_s=0.3, max_batch_size=1, max_wait_ms=0))
    ) as c:
        slow_inference(c, 1.0)
        photo = drone_photo(region).read_bytes()
        with ThreadPoolExecutor(3) as pool:
            responses = list(pool.map(lambda _: c.post("/localize", content=photo), range(3)))
        timed_out = [r for r in responses if r.status_code == 503]
        assert timed_out and all(assert_problem(r, 503)["title"] == "Timed out" for r in timed_out)
        time.sleep(1.5)  # the first batch ends; the timed-out queries must not run afterwards
        batches = c.get("/metrics").text
        count = float(
            next(line.split()[-1] for line in batches.splitlines() if line.startswith("asa_batch_size_count"))
        )
        assert count <= 1 + 2  # warm-up queries (satellite, drone) + the one that started


def test_threads_do_not_deadlock_under_mixed_load(client, region):
    photo, tile = drone_photo(region).read_bytes(), satellite_tile(region).read_bytes()
    errors = []

    def worker(i: int) -> None:
        response = client.post("/navigate" if i % 2 else "/localize", content=tile if i % 2 else photo)
        if response.status_code != 200:
            errors.append(response.status_code)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(12)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not errors and not any(t.is_alive() for t in threads)


def test_a_lone_request_does_not_wait_for_a_batch(region):
    with TestClient(create_app(settings(region, max_wait_ms=2000))) as c:
        started = time.perf_counter()
        body = c.post("/localize", content=drone_photo(region).read_bytes()).json()
        assert time.perf_counter() - started < 1.5  # nothing else was being decoded: no 2 s wait
        assert body["timing_ms"]["queue"] < 1000 and body["batch_size"] == 1


def test_huge_ids_and_uppercase_multipart(client, region):
    assert_problem(client.get("/tiles/99999999999999999999"), 422)
    photo = drone_photo(region).read_bytes()
    boundary = "XyZ"
    body = (
        (
            f'--{boundary}\r\nContent-Disposition: form-data; name="image"; filename="a.jpg"\r\n'
            f"Content-Type: image/jpeg\r\n\r\n"
        ).encode()
        + photo
        + f"\r\n--{boundary}--\r\n".encode()
    )
    response = client.post(
        "/localize", content=body, headers={"content-type": f"Multipart/Form-Data; boundary={boundary}"}
    )
    assert response.status_code == 200


def test_unexpected_errors_are_counted(region):
    with TestClient(create_app(settings(region)), raise_server_exceptions=False) as c:

        def boom(batch):
            raise RuntimeError("kaput")

        c.app.state.loaded.describer.describe_batch = boom
        response = c.post("/localize", content=drone_photo(region).read_bytes())
        assert_problem(response, 500)
        assert 'asa_requests_total{endpoint="/localize",status="500"} 1.0' in c.get("/metrics").text


def test_an_empty_answer_says_why(client, region):
    photo = drone_photo(region).read_bytes()
    far = client.post("/localize?lat=0&lon=0&radius_m=10", content=photo).json()
    assert far["features"] == [] and far["note"] == "no gallery item lies within 10 m of (0, 0)"
    assert "note" not in client.post("/localize?top_k=2", content=photo).json()
