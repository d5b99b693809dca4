"""Against a real uvicorn server on a loopback port, with httpx: a battery of bad input, fuzzed uploads and
parameters that must never give a 5xx, 32 concurrent clients, and CORS."""

from __future__ import annotations

import asyncio
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st
from PIL import Image

from service.app import create_app
from tests.support import REPO
from tests.support.region import drone_photo, png_bytes, satellite_tile
from tests.support.servers import start_server
from tests.support.service import PROBLEM, settings


@pytest.fixture(scope="module")
def live(region):
    job, url = start_server(region, "--max-body-bytes", "2000000", "--queue-size", "256")
    with httpx.Client(base_url=url, timeout=60) as client:
        yield client
    job.terminate()
    _, stderr = job.communicate(timeout=30)
    assert b"\xff\xd8" not in stderr  # logs never hold image bytes


def image(mode: str = "RGB", size: tuple[int, int] = (64, 64), fmt: str = "PNG", **params) -> bytes:
    return png_bytes(Image.new(mode, size), fmt, **params)


def bad_inputs(region: Path) -> list[tuple[str, dict, int]]:
    """(name, request keyword arguments, expected status): at least 20 kinds."""
    jpeg = drone_photo(region).read_bytes()
    png = image("RGB", (64, 64))
    exif_garbage = jpeg[:2] + b"\xff\xe1\x00\x10Exif\x00\x00garbage!" + jpeg[2:]
    return [
        ("empty body", {"content": b""}, 400),
        ("text body", {"content": b"hello world"}, 415),
        (
            "html posing as jpeg",
            {"content": b"<html></html>", "headers": {"content-type": "image/jpeg"}},
            415,
        ),
        ("gif", {"content": image("P", (64, 64), "GIF")}, 415),
        ("bmp", {"content": image("RGB", (64, 64), "BMP")}, 415),
        ("pdf signature", {"content": b"%PDF-1.4\n" + b"0" * 100}, 415),
        ("truncated jpeg", {"content": jpeg[: len(jpeg) // 3]}, 400),
        ("jpeg header only", {"content": jpeg[:20]}, 400),
        ("png signature only", {"content": png[:8]}, 400),
        ("corrupt png data", {"content": png[:50] + b"\x00" * 40 + png[90:]}, 400),
        ("tiff signature garbage", {"content": b"II*\x00" + b"\xff" * 60}, 400),
        ("webp signature garbage", {"content": b"RIFF\x10\x00\x00\x00WEBPVP8 " + b"\x00" * 20}, 400),
        ("too small", {"content": image("RGB", (4, 4))}, 400),
        ("one pixel wide", {"content": image("RGB", (1, 500))}, 400),
        ("pixel bomb", {"content": image("1", (12_000, 12_000))}, 413),
        ("body over the cap", {"content": b"\xff" * 2_100_000}, 413),
        ("top_k zero", {"content": png, "params": {"top_k": 0}}, 422),
        ("top_k too large", {"content": png, "params": {"top_k": 1000}}, 422),
        ("top_k not a number", {"content": png, "params": {"top_k": "many"}}, 422),
        ("latitude out of range", {"content": png, "params": {"lat": 95, "lon": 0, "radius_m": 10}}, 422),
        ("prior without radius", {"content": png, "params": {"lat": 10, "lon": 10}}, 422),
        ("negative radius", {"content": png, "params": {"lat": 10, "lon": 10, "radius_m": -5}}, 422),
        ("multipart without image", {"files": {"file": ("a.png", png)}}, 422),
        ("multipart with text image", {"data": {"image": "not a file"}, "files": {"x": ("b", b"1")}}, 422),
        (
            "multipart junk",
            {"content": b"--b\r\n\r\n", "headers": {"content-type": "multipart/form-data; boundary=b"}},
            400,
        ),
        ("malformed exif", {"content": exif_garbage}, 200),  # still a good photo: answered
    ]


def test_bad_input_battery(live, region):
    cases = bad_inputs(region)
    assert len(cases) >= 20
    for name, request, expected in cases:
        response = live.post("/localize", **request)
        assert response.status_code == expected, (name, response.status_code, response.text[:200])
        if expected != 200:
            body = response.json()
            assert response.headers["content-type"] == PROBLEM, name
            assert body["status"] == expected and body["request_id"] == response.headers["x-request-id"], name
            assert "/" + "tmp" not in response.text and str(REPO) not in response.text, name  # no paths


def test_wrong_method_and_route(live):
    assert live.get("/localize").status_code == 405
    assert live.post("/nowhere", content=b"x").status_code == 404
    assert live.get("/tiles/0", params={"size": 5}).status_code == 422


@hypothesis_settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    body=st.one_of(
        st.binary(max_size=2048),
        st.builds(
            lambda head, tail: head + tail,
            st.sampled_from([b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n", b"II*\x00", b"MM\x00*", b"RIFF"]),
            st.binary(max_size=512),
        ),
    ),
    params=st.dictionaries(
        st.sampled_from(["top_k", "lat", "lon", "radius_m", "other"]),
        st.one_of(
            st.integers(-(10**6), 10**6), st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8)
        ),
        max_size=4,
    ),
)
def test_fuzzed_uploads_and_parameters_never_5xx(live, body, params):
    response = live.post("/localize", content=body, params={k: str(v) for k, v in params.items()})
    assert response.status_code < 500, (response.status_code, response.text[:200])
    if response.status_code >= 400:
        assert response.headers["content-type"] == PROBLEM


@hypothesis_settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    width=st.integers(1, 300),
    height=st.integers(1, 300),
    mode=st.sampled_from(["1", "L", "LA", "P", "RGB", "RGBA", "CMYK", "I;16", "F"]),
    cut=st.one_of(st.none(), st.floats(0.05, 0.95)),
)
def test_fuzzed_real_images_never_5xx(live, width, height, mode, cut):
    fmt = "JPEG" if mode in ("CMYK", "RGB", "L") else "TIFF" if mode in ("I;16", "F") else "PNG"
    data = png_bytes(Image.effect_noise((width, height), 40).convert(mode), fmt)
    if cut is not None:
        data = data[: max(1, int(len(data) * cut))]
    response = live.post("/localize", content=data)
    assert response.status_code < 500, (response.status_code, response.text[:200])
    if cut is None and min(width, height) >= 16:
        assert response.status_code == 200


def test_32_concurrent_clients_all_answered_correctly(live, region):
    tiles = [satellite_tile(region, i) for i in range(8)]
    expected = {t: t.parent.name for t in tiles}

    async def one(client: httpx.AsyncClient, tile: Path) -> tuple[Path, httpx.Response]:
        return tile, await client.post("/localize", files={"image": tile.read_bytes()})

    async def all_at_once() -> list[tuple[Path, httpx.Response]]:
        async with httpx.AsyncClient(base_url=str(live.base_url), timeout=120) as client:
            return await asyncio.gather(*(one(client, tiles[i % 8]) for i in range(32)))

    results = asyncio.run(all_at_once())
    assert all(r.status_code == 200 for _, r in results)
    assert all(r.json()["features"][0]["properties"]["name"] == expected[t] for t, r in results)
    assert max(r.json()["batch_size"] for _, r in results) > 1  # they were micro-batched
    metrics = live.get("/metrics").text
    count = next(
        line
        for line in metrics.splitlines()
        if line.startswith('asa_requests_total{endpoint="/localize",status="200"}')
    )
    assert float(count.split()[-1]) >= 32


def test_cors_off_by_default_and_on_when_configured(region):
    origin = {"Origin": "https://maps.example.org"}
    with TestClient(create_app(settings(region))) as c:
        assert "access-control-allow-origin" not in c.get("/healthz", headers=origin).headers
    with TestClient(create_app(settings(region, cors_origins="https://maps.example.org", api_keys="k"))) as c:
        assert c.get("/healthz", headers=origin).headers["access-control-allow-origin"] == origin["Origin"]
        refused = c.post("/localize", content=b"x", headers=origin)
        assert (
            refused.status_code == 401 and refused.headers["access-control-allow-origin"] == origin["Origin"]
        )
        preflight = c.options(
            "/localize",
            headers={
                **origin,
                "Access-Control-Request-Method": "POST",
                "Access-Control-Request-Headers": "x-api-key",
            },
        )
        assert preflight.status_code == 200
        other = c.get("/healthz", headers={"Origin": "https://evil.example"})
        assert "access-control-allow-origin" not in other.headers
