"""Service settings over the test region, and the check every RFC 9457 answer must pass."""

from __future__ import annotations

from pathlib import Path

from service.settings import ServiceSettings

PROBLEM = "application/problem+json"


def settings(region: Path, **overrides) -> ServiceSettings:
    values = {"satellite_index": region / "satellite", "drone_index": region / "drone", "torch_threads": 1}
    return ServiceSettings(**{**values, **overrides})


def assert_problem(response, status: int) -> dict:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == PROBLEM
    body = response.json()
    assert body["status"] == status and body["title"] and body["detail"]
    assert body["request_id"] == response.headers["x-request-id"]
    return body
