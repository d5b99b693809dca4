"""For operators and orchestrators: liveness, readiness and Prometheus metrics."""

from __future__ import annotations

import os

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.auth import API_KEY_REQUIRED
from service.dependencies import LoadedDep, MetricsDep
from service.schemas import Liveness, Readiness

router = APIRouter(tags=["operations"])  # /healthz and /readyz stay public: probes carry no key


@router.get("/healthz", summary="Liveness", response_model=Liveness)
async def healthz() -> Liveness:
    return Liveness(status="alive")


@router.get(
    "/readyz",
    summary="Readiness: model and indexes loaded, consistent and warmed up; the index builds in use",
    response_model=Readiness,
)
async def readyz(loaded: LoadedDep) -> Readiness:
    drone = len(loaded.drone) if loaded.drone else None
    indexes = {view: served.describe() for view, served in loaded.served.items()}
    return Readiness(
        status="ready",
        satellite_vectors=len(loaded.satellite),
        drone_vectors=drone,
        indexes=indexes,
        worker=os.getpid(),
    )


@router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}}},
    dependencies=[API_KEY_REQUIRED],
)
async def prometheus(metrics: MetricsDep) -> Response:
    return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)
