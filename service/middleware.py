"""Around every request: its id (X-Request-ID), its log line and metrics, a 500 problem for any unexpected
error, and CORS (outermost, so that every answer, 401/403 and 500 included, carries its headers)."""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import Awaitable, Callable

from fastapi import FastAPI, Request, Response
from fastapi.middleware.cors import CORSMiddleware

from service.metrics import ServiceMetrics
from service.problems import internal_error
from service.settings import ServiceSettings

log = logging.getLogger("asa.service")
MAX_REQUEST_ID = 64


def given_or_new_request_id(request: Request) -> str:
    """The client's X-Request-ID when it is short and alphanumeric (safe to log), else a fresh one."""
    given = request.headers.get("x-request-id", "")
    return given if given.isalnum() and len(given) <= MAX_REQUEST_ID else uuid.uuid4().hex


async def request_context(request: Request, call_next: Callable[[Request], Awaitable[Response]]) -> Response:
    request.state.request_id = given_or_new_request_id(request)
    started = time.perf_counter()
    try:
        response = await call_next(request)
    except Exception:  # counted, logged and answered here, so 500s get metrics, a log line and CORS
        log.exception("%s unhandled error on %s", request.state.request_id, request.url.path)
        response = internal_error(request)
    elapsed = time.perf_counter() - started
    count(request.app.state.metrics, request, response, elapsed)
    response.headers["X-Request-ID"] = request.state.request_id
    log.info(
        "%s %s %s %d %.1fms",
        request.state.request_id,
        request.method,
        request.url.path,
        response.status_code,
        elapsed * 1000,
    )
    return response


def count(metrics: ServiceMetrics, request: Request, response: Response, elapsed: float) -> None:
    """Requests and latency by route template (`/tiles/{item}`), never by raw path."""
    endpoint = getattr(request.scope.get("route"), "path", "unmatched")
    metrics.requests.labels(endpoint, str(response.status_code)).inc()
    metrics.latency.labels(endpoint).observe(elapsed)


def install_middleware(app: FastAPI, settings: ServiceSettings) -> None:
    app.middleware("http")(request_context)
    if settings.origins():  # added last: outermost
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.origins(),
            allow_methods=["GET", "POST"],
            allow_headers=["Authorization", "X-API-Key", "Content-Type", "X-Request-ID"],
            expose_headers=["X-Request-ID"],
        )
