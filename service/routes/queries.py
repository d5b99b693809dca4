"""`POST /localize` (drone photo -> satellite tiles) and `POST /navigate` (satellite tile -> flight photos).

Per request: the body is read under a size cap, decoded and turned into the model's input in the decode
thread pool, the search prior resolved there too, and the tensor work micro-batched on one inference thread.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from typing import Annotated

import torch
from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import JSONResponse

from index.gallery import GalleryIndex, Near
from index.query import feature_collection
from service.auth import API_KEY_REQUIRED
from service.batching import Answer
from service.dependencies import LoadedDep, MetricsDep, SettingsDep
from service.images import decode_upload
from service.lifecycle import Loaded
from service.metrics import ServiceMetrics
from service.problems import Problem
from service.schemas import FeatureCollection
from service.settings import ServiceSettings
from service.uploads import IMAGE_BODY, image_bytes

MAX_TOP_K = 100
TopK = Annotated[int, Query(ge=1, le=MAX_TOP_K, description="results to return")]
Lat = Annotated[float | None, Query(ge=-90, le=90, description="prior: latitude (WGS-84)")]
Lon = Annotated[float | None, Query(ge=-180, le=180, description="prior: longitude (WGS-84)")]
Radius = Annotated[float | None, Query(gt=0, le=20_037_508, description="prior: radius in metres")]


class GeoJSONResponse(JSONResponse):
    media_type = "application/geo+json"


router = APIRouter(tags=["queries"], dependencies=[API_KEY_REQUIRED])
QUERY_ROUTE = {  # the answer is built as a dict and sent as is; the model documents it
    "response_model": FeatureCollection,
    "response_class": GeoJSONResponse,
    "openapi_extra": IMAGE_BODY,
}


@dataclass(frozen=True)
class QueryRequest:
    """A /localize or /navigate request with what answering it needs; the prior is parsed (422 when only
    part of it is given) after the endpoint's own checks."""

    http: Request
    loaded: Loaded
    settings: ServiceSettings
    metrics: ServiceMetrics
    top_k: int
    lat: float | None
    lon: float | None
    radius_m: float | None

    def near(self) -> Near | None:
        given = [v is not None for v in (self.lat, self.lon, self.radius_m)]
        if not any(given):
            return None
        if not all(given):
            raise Problem(422, "Invalid request", "a search prior needs all of lat, lon and radius_m")
        return Near(self.lat, self.lon, self.radius_m)


async def query_request(
    request: Request,
    loaded: LoadedDep,
    settings: SettingsDep,
    metrics: MetricsDep,
    top_k: TopK = 5,
    lat: Lat = None,
    lon: Lon = None,
    radius_m: Radius = None,
) -> QueryRequest:
    return QueryRequest(request, loaded, settings, metrics, top_k, lat, lon, radius_m)


QueryDep = Annotated[QueryRequest, Depends(query_request)]


@router.post(
    "/localize",
    summary="Where is this drone image? Ranked geo-tagged satellite tiles (GeoJSON)",
    **QUERY_ROUTE,
)
async def localize(query: QueryDep) -> GeoJSONResponse:
    return await run_query(query, query.loaded.satellite)


@router.post(
    "/navigate", summary="Which flight-record images show this satellite tile? (GeoJSON)", **QUERY_ROUTE
)
async def navigate(query: QueryDep) -> GeoJSONResponse:
    if query.loaded.drone is None:
        raise Problem(404, "No drone index", "this server was started without --drone-index")
    return await run_query(query, query.loaded.drone)


async def run_query(query: QueryRequest, index: GalleryIndex) -> GeoJSONResponse:
    near = query.near()
    loaded, settings = query.loaded, query.settings
    started = time.perf_counter()
    data = await image_bytes(query.http, settings.max_body_bytes)
    received = time.perf_counter()
    tensor, allowed, stages = await prepare(loaded, index, data, near)
    for stage, seconds in stages.items():
        query.metrics.stage.labels(stage).observe(seconds)
    answer = await loaded.batcher.submit(tensor, index, query.top_k, allowed)
    timing_ms = {
        "receive": (received - started) * 1000,
        **{stage: seconds * 1000 for stage, seconds in stages.items()},
        **answer.timing_ms,
        "total": (time.perf_counter() - started) * 1000,
    }
    return GeoJSONResponse(answer_body(loaded, index, answer, timing_ms))


async def prepare(
    loaded: Loaded, index: GalleryIndex, data: bytes, near: Near | None
) -> tuple[torch.Tensor, list[int] | None, dict[str, float]]:
    """Off the event loop: the model's input tensor, the ids the prior allows (None: all) and the seconds
    spent decoding and preprocessing. While this runs the batcher may wait for it (`announce`)."""
    loop = asyncio.get_running_loop()
    size = loaded.embedder.config.img_size
    with loaded.batcher.announce():
        t0 = time.perf_counter()
        image = await loop.run_in_executor(loaded.decoder, decode_upload, data, loaded.limits, size)
        t1 = time.perf_counter()
        tensor = await loop.run_in_executor(loaded.decoder, loaded.embedder.preprocess, image)
        t2 = time.perf_counter()
        # the prior's R*Tree lookup and distance test run here, off the single inference thread
        allowed = None
        if near is not None:
            allowed = await loop.run_in_executor(
                loaded.decoder, index.table.ids_near, near.lat, near.lon, near.radius_m
            )
    return tensor, allowed, {"decode": t1 - t0, "preprocess": t2 - t1}


def answer_body(loaded: Loaded, index: GalleryIndex, answer: Answer, timing_ms: dict[str, float]) -> dict:
    """The FeatureCollection of the hits, with the model and index versions and the timings (ms)."""
    manifest = index.manifest
    return feature_collection(
        answer.hits,
        model=loaded.model_info,
        index={
            "view": manifest.view,
            "count": len(index),
            "factory": manifest.factory,
            "built_at": manifest.built_at,
            "format_version": manifest.format_version,
        },
        timing_ms={stage: round(ms, 3) for stage, ms in timing_ms.items()},
        batch_size=answer.batch_size,
    )
