"""API keys (service/auth.py): which endpoints need one, 401/403 answers that keep the request id, CORS
headers, metrics and the log line, and the OpenAPI security schemes that make /docs usable with keys on."""

from __future__ import annotations

import logging

import httpx
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from tests.support.region import drone_photo
from tests.support.servers import start_server
from tests.support.service import PROBLEM, assert_problem, settings

PROTECTED = {
    ("post", "/localize"),
    ("post", "/navigate"),
    ("get", "/tiles/{item}"),
    ("get", "/flight-images/{item}"),
    ("get", "/overview"),
    ("get", "/metrics"),
    ("post", "/admin/reload"),
}
PUBLIC = {("get", "/healthz"), ("get", "/readyz")}
ORIGIN = "https://maps.example.org"


@pytest.fixture(scope="module")
def keyed(region):
    app = create_app(settings(region, api_keys="alpha", cors_origins=ORIGIN))
    with TestClient(app) as c:
        yield c


def test_api_keys(region, tmp_path):
    key_file = tmp_path / "keys"
    key_file.write_text("# team keys\nfile-key\n")
    app = create_app(settings(region, api_keys="alpha,beta", api_keys_file=key_file))
    photo = drone_photo(region).read_bytes()
    with TestClient(app) as c:
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200
        assert c.get("/").status_code == 200  # the page itself; it asks for a key
        missing = c.post("/localize", content=photo)
        assert missing.status_code == 401 and missing.headers["www-authenticate"] == "Bearer"
        assert missing.headers["content-type"] == PROBLEM
        assert c.post("/localize", content=photo, headers={"X-API-Key": "gamma"}).status_code == 403
        assert c.post("/localize", content=photo, headers={"Authorization": "Bearer alph"}).status_code == 403
        assert c.post("/localize", content=photo, headers={"Authorization": "Bearer beta"}).status_code == 200
        assert c.post("/localize", content=photo, headers={"X-API-Key": "alpha"}).status_code == 200
        assert c.post("/localize", content=photo, headers={"X-API-Key": "file-key"}).status_code == 200
        for path in ("/metrics", "/tiles/0", "/overview"):
            assert c.get(path).status_code == 401, path
        assert c.get("/metrics", headers={"X-API-Key": "alpha"}).status_code == 200


def test_every_protected_route_refuses_a_request_without_a_key(region):
    photo = drone_photo(region).read_bytes()
    with TestClient(create_app(settings(region, api_keys="alpha"))) as c:
        for method, path in sorted(PROTECTED):
            response = c.request(method.upper(), path.replace("{item}", "0"), content=photo)
            assert response.status_code == 401, (method, path)


def test_api_key_on_a_real_server(region):
    job, url = start_server(region, env={"ASA_API_KEYS": "s3cret"})
    try:
        photo = drone_photo(region).read_bytes()
        assert httpx.post(url + "/localize", content=photo, timeout=30).status_code == 401
        ok = httpx.post(
            url + "/localize", content=photo, headers={"Authorization": "Bearer s3cret"}, timeout=30
        )
        assert ok.status_code == 200
    finally:
        job.terminate()
        job.wait(timeout=30)


def test_docs_and_schema_are_public_with_keys_on(keyed):
    docs = keyed.get("/docs")
    assert docs.status_code == 200 and "/openapi.json" in docs.text
    assert keyed.get("/openapi.json").status_code == 200


def test_schema_declares_both_key_schemes(keyed):
    schema = keyed.get("/openapi.json").json()
    schemes = schema["components"]["securitySchemes"]
    assert {"type": "http", "scheme": "bearer"}.items() <= schemes["BearerKey"].items()
    assert {"type": "apiKey", "in": "header", "name": "X-API-Key"}.items() <= schemes["APIKeyHeader"].items()
    operations = {(method, path): op for path, item in schema["paths"].items() for method, op in item.items()}
    assert set(operations) >= PROTECTED | PUBLIC
    for key in PROTECTED:
        assert {"BearerKey": []} in operations[key]["security"], key
        assert {"APIKeyHeader": []} in operations[key]["security"], key
    for key in PUBLIC:
        assert "security" not in operations[key], key


def test_refusals_keep_request_id_cors_metrics_and_log_line(keyed, region, caplog):
    caplog.set_level(logging.INFO, logger="asa.service")
    photo = drone_photo(region).read_bytes()
    headers = {"Origin": ORIGIN, "X-Request-ID": "given401"}
    missing = keyed.post("/localize", content=photo, headers=headers)
    body = assert_problem(missing, 401)
    assert missing.headers["www-authenticate"] == "Bearer" and body["request_id"] == "given401"
    assert missing.headers["access-control-allow-origin"] == ORIGIN
    wrong = keyed.post(
        "/localize", content=photo, headers={**headers, "X-Request-ID": "given403", "X-API-Key": "x"}
    )
    assert assert_problem(wrong, 403)["request_id"] == "given403"
    assert wrong.headers["access-control-allow-origin"] == ORIGIN
    metrics = keyed.get("/metrics", headers={"X-API-Key": "alpha"}).text
    assert 'asa_requests_total{endpoint="/localize",status="401"} 1.0' in metrics
    assert 'asa_requests_total{endpoint="/localize",status="403"} 1.0' in metrics
    lines = [r.getMessage() for r in caplog.records if r.name == "asa.service"]
    assert any(line.startswith("given401 POST /localize 401 ") for line in lines), lines
    assert any(line.startswith("given403 POST /localize 403 ") for line in lines), lines


def test_no_keys_no_refusals(region):
    with TestClient(create_app(settings(region))) as c:
        assert c.get("/metrics").status_code == 200 and c.get("/overview").status_code == 200
        assert c.get("/openapi.json").status_code == 200
