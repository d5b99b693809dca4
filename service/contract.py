"""The OpenAPI document as the service's contract: what `/openapi.json` says an operation answers is what
it can answer, so that a client generated from it meets nothing it was not told about.

- Every error is RFC 9457 problem details (`service.problems`): declared as `application/problem+json`
  with the `Problem` schema, FastAPI's own 422 (request validation) included.
- The statuses an operation can refuse with are declared with the route (`problems(...)` in its
  `responses`); 401 and 403 on every protected operation when API keys are configured.
- Security is declared only when keys are configured: without keys no operation asks for one.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI

from service.problems import PROBLEM_TYPE, reason_phrase

PROBLEM_REF = {"$ref": "#/components/schemas/Problem"}
PROBLEM_SCHEMA: dict[str, Any] = {
    "title": "Problem",
    "description": "RFC 9457 problem details; some answers add members (e.g. `errors` for a 422)",
    "type": "object",
    "required": ["type", "title", "status", "detail", "instance", "request_id"],
    "properties": {
        "type": {"type": "string"},
        "title": {"type": "string"},
        "status": {"type": "integer"},
        "detail": {"type": "string"},
        "instance": {"type": "string"},
        "request_id": {"type": "string"},
    },
    "additionalProperties": True,
}
KEY_PROBLEMS = (401, 403)  # what a protected operation answers without a valid key


def problems(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """A route's `responses` for the problem statuses it can answer (`contract` gives them their content)."""
    return {status: {"description": reason_phrase(status)} for status in statuses}


def install_contract(app: FastAPI) -> None:
    """Serve the contract as `/openapi.json` (built once, on first request; keys are read at start-up)."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = contract(generate(), keys_configured=bool(app.state.api_keys))
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def contract(schema: dict[str, Any], keys_configured: bool) -> dict[str, Any]:
    """FastAPI's document with problem details for every error and security only where keys are on."""
    components = schema.setdefault("components", {})
    schemas = components.setdefault("schemas", {})
    schemas["Problem"] = PROBLEM_SCHEMA
    for operations in schema.get("paths", {}).values():
        for operation in operations.values():
            responses = operation.setdefault("responses", {})
            if "security" in operation:
                if keys_configured:
                    for status in KEY_PROBLEMS:
                        responses.setdefault(str(status), {"description": reason_phrase(status)})
                else:
                    del operation["security"]
            for status, response in responses.items():
                if status[0] in "45":
                    response["content"] = {PROBLEM_TYPE: {"schema": PROBLEM_REF}}
    if not keys_configured:
        components.pop("securitySchemes", None)
    for unused in ("HTTPValidationError", "ValidationError"):  # FastAPI's 422 body, replaced above
        schemas.pop(unused, None)
    return schema
