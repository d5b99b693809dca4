"""The OpenAPI document as the contract (`service/contract.py`): problem details declared for every error,
security only with keys, and a bounded Schemathesis run against a real server, keys off and on."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from tests.support.servers import start_server
from tests.support.service import PROBLEM, settings

# Cross-field and content constraints OpenAPI cannot state (a bbox's order, a pose's all-or-none, a body
# that must decode as an image): schema-valid requests that are rightly refused. docs/service.md lists them.
CANNOT_HOLD = "positive_data_acceptance"


def operations(schema: dict):
    for path, methods in schema["paths"].items():
        for method, operation in methods.items():
            yield f"{method.upper()} {path}", operation


def test_every_error_is_declared_as_problem_details_and_security_only_with_keys(region):
    with TestClient(create_app(settings(region))) as client:
        open_schema = client.get("/openapi.json").json()
    with TestClient(create_app(settings(region, api_keys="alpha"))) as client:
        keyed_schema = client.get("/openapi.json").json()
    assert "securitySchemes" not in open_schema["components"]
    assert not [name for name, op in operations(open_schema) if "security" in op]
    assert {"APIKeyHeader", "BearerKey"} <= set(keyed_schema["components"]["securitySchemes"])
    for schema in (open_schema, keyed_schema):
        assert "HTTPValidationError" not in schema["components"]["schemas"]
        for name, operation in operations(schema):
            for status, response in operation["responses"].items():
                if status[0] in "45":
                    assert list(response["content"]) == [PROBLEM], (name, status)
    keyed = dict(operations(keyed_schema))
    assert {"401", "403"} <= set(keyed["POST /localize"]["responses"]) and "security" in keyed[
        "POST /localize"
    ]
    assert "security" not in keyed["GET /readyz"] and "401" not in keyed["GET /readyz"]["responses"]
    declared = set(keyed["GET /tracks/{track_id}"]["responses"])
    assert {"404", "410", "503"} <= declared  # what the route and its dependencies refuse with
    assert {"400", "413", "415"} <= set(keyed["POST /localize"]["responses"])


def test_a_wrong_method_names_every_method_of_the_path(region):
    with TestClient(create_app(settings(region))) as client:
        answer = client.request("OPTIONS", "/tracks/abc")
    assert answer.status_code == 405 and answer.headers["content-type"] == PROBLEM
    assert answer.headers["allow"] == "DELETE, GET"  # Starlette named the first route's only: GET


def schemathesis_run(url: str, tmp_path, *options: str) -> subprocess.CompletedProcess:
    st = shutil.which("st", path=str(sys.prefix) + "/bin") or shutil.which("st")
    if st is None:
        pytest.fail("schemathesis is not installed: pip install -e '.[dev]'")
    command = [st, *options, "run", f"{url}/openapi.json", "--checks", "all"]
    command += ["--exclude-checks", CANNOT_HOLD, "--max-examples", "8", "--seed", "1", "--no-color"]
    return subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=tmp_path)


@pytest.mark.parametrize("keys", [False, True], ids=["keys off", "keys on"])
def test_schemathesis_finds_no_failure(region, tmp_path, keys):
    env, options = {}, ()
    if keys:
        env = {"ASA_API_KEYS": "s3cret"}
        config = tmp_path / "schemathesis.toml"  # so that its auth checks know which credentials to spoil
        config.write_text(
            '[auth.openapi.APIKeyHeader]\napi_key = "s3cret"\n\n[auth.openapi.BearerKey]\nbearer = "s3cret"\n'
        )
        options = ("--config-file", str(config))
    job, url = start_server(region, env={"ASA_MATCHER": "sift", **env})
    try:
        result = schemathesis_run(url, tmp_path, *options)
    finally:
        job.terminate()
        job.wait(timeout=30)
    assert result.returncode == 0, result.stdout[-4000:]
    assert " passed" in result.stdout  # it generated and ran cases, not nothing
