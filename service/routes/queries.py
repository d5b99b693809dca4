"""`POST /localize` (drone photo -> satellite tiles) and `POST /navigate` (satellite tile -> flight photos).

Per request: the body is read under a size cap, decoded and turned into the model's input in the decode
thread pool, the search prior resolved there too, and the tensor work micro-batched on one inference thread.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, replace
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import JSONResponse

from index.describer import ModelInput
from index.errors import IndexConfigError
from index.gallery import GalleryIndex, Near
from index.geojson import feature_collection
from index.geotiff import footprint_of
from locate.references import References
from locate.refine import VERIFY_TOP, Refinement, refine_candidates
from locate.verify import query_features, require_opencv
from service.auth import API_KEY_REQUIRED
from service.batching import Answer
from service.contract import problems
from service.dependencies import LoadedDep, MetricsDep, SettingsDep
from service.images import decode_upload, decode_upload_pair, signature
from service.lifecycle import Loaded
from service.metrics import ServiceMetrics
from service.params import Altitude, CameraPose, Heading, Pitch
from service.problems import Problem
from service.schemas import FeatureCollection
from service.settings import ServiceSettings
from service.uploads import IMAGE_BODY, UPLOAD_PROBLEMS, image_bytes

MAX_TOP_K = 100
TopK = Annotated[int, Query(ge=1, le=MAX_TOP_K, description="results to return")]
Lat = Annotated[float | None, Query(ge=-90, le=90, description="prior: latitude (WGS-84)")]
Lon = Annotated[float | None, Query(ge=-180, le=180, description="prior: longitude (WGS-84)")]
Radius = Annotated[float | None, Query(gt=0, le=20_037_508, description="prior: radius in metres")]
Refine = Annotated[
    bool,
    Query(
        description="also place the image in metres: its top candidates verified against their own pixels "
        "(SIFT + RANSAC homography; needs the [refine] extra)"
    ),
]


class GeoJSONResponse(JSONResponse):
    media_type = "application/geo+json"


router = APIRouter(tags=["queries"], dependencies=[API_KEY_REQUIRED], responses=problems(503))
QUERY_ROUTE = {  # the answer is built as a dict and sent as is; the model documents it
    "response_model": FeatureCollection,
    "response_class": GeoJSONResponse,
    "openapi_extra": IMAGE_BODY,
    "responses": UPLOAD_PROBLEMS | problems(404, 501),  # 404: no drone index; 501: refine without a matcher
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
    refine: bool
    pose: CameraPose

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
    refine: Refine = False,
    altitude_m: Altitude = None,
    heading_deg: Heading = None,
    pitch_deg: Pitch = None,
) -> QueryRequest:
    pose = CameraPose(altitude_m, heading_deg, pitch_deg)
    return QueryRequest(request, loaded, settings, metrics, top_k, lat, lon, radius_m, refine, pose)


QueryDep = Annotated[QueryRequest, Depends(query_request)]


@router.post(
    "/localize",
    summary="Where is this drone image? Ranked geo-tagged satellite tiles (GeoJSON)",
    **QUERY_ROUTE,
)
async def localize(query: QueryDep) -> GeoJSONResponse:
    with query.loaded.lease("satellite") as satellite:  # kept open to the answer, even across a reload
        return await run_query(query, satellite)


@router.post(
    "/navigate", summary="Which flight-record images show this satellite tile? (GeoJSON)", **QUERY_ROUTE
)
async def navigate(query: QueryDep) -> GeoJSONResponse:
    if query.refine or query.pose.given():
        raise Problem(422, "Invalid request", "refine and the camera pose are for /localize")
    with query.loaded.lease("drone") as drone:
        if drone is None:
            raise Problem(404, "No drone index", "this server was started without --drone-index")
        return await run_query(query, drone, query_footprint=True)


async def run_query(
    query: QueryRequest, index: GalleryIndex, query_footprint: bool = False
) -> GeoJSONResponse:
    near = query.near()
    if query.pose.given() and not query.refine:
        raise Problem(422, "Invalid request", "altitude_m, heading_deg and pitch_deg go with refine=true")
    if query.refine:
        require_refinement(query.loaded)
    loaded, settings = query.loaded, query.settings
    started = time.perf_counter()
    data = await image_bytes(query.http, settings.max_body_bytes)
    received = time.perf_counter()
    keep_side = settings.verify_max_side if query.refine else None
    tensor, pixels, allowed, stages = await prepare(loaded, index, data, near, keep_side)
    for stage, seconds in stages.items():
        query.metrics.stage.labels(stage).observe(seconds)
    # with a prior, refine searches the candidates inside it (up to prior_verify_max), not only the top_k
    searched = (
        max(query.top_k, settings.prior_verify_max) if query.refine and near is not None else query.top_k
    )
    answer = await loaded.batcher.submit(tensor, index, searched, allowed)
    timing_ms = {
        "receive": (received - started) * 1000,
        **{stage: seconds * 1000 for stage, seconds in stages.items()},
        **answer.timing_ms,
    }
    position = None
    if query.refine and answer.hits:
        refined_at = time.perf_counter()
        loop = asyncio.get_running_loop()
        references = References(loaded.matcher, index.local_features.get(loaded.matcher.name))
        verify_top = len(answer.hits) if near is not None else VERIFY_TOP
        if settings.candidates == "vlad":
            position = await loop.run_in_executor(
                loaded.decoder, vlad_position, pixels, index, settings.temperature, query.pose, references,
                verify_top, allowed,
            )  # fmt: skip
        else:
            position = await loop.run_in_executor(
                loaded.decoder, refined_position, pixels, answer, settings.temperature, query.pose,
                references, verify_top,
            )  # fmt: skip
        timing_ms["refine"] = (time.perf_counter() - refined_at) * 1000
    footprint = None
    if query_footprint and signature(data) == "TIFF":  # a georeferenced tile says where it is
        loop = asyncio.get_running_loop()
        footprint = await loop.run_in_executor(loaded.decoder, footprint_of, data)
    timing_ms["total"] = (time.perf_counter() - started) * 1000
    body = answer_body(loaded, index, replace(answer, hits=answer.hits[: query.top_k]), timing_ms)
    if near is not None and not answer.hits:
        body["note"] = f"no gallery item lies within {near.radius_m:g} m of ({near.lat:g}, {near.lon:g})"
    if query.refine:
        body["position"] = position
    if query_footprint:
        body["query_footprint"] = footprint
    return GeoJSONResponse(body)


def require_refinement(loaded: Loaded) -> None:
    """501 when this server has no matcher (the optional OpenCV extra is not installed)."""
    if loaded.matcher is None:
        try:
            require_opencv()
            reason = "no matcher loaded at start-up"
        except IndexConfigError as exc:
            reason = str(exc)
        raise Problem(501, "Refinement unavailable", reason)


def refined_position(
    pixels: np.ndarray,
    answer: Answer,
    temperature: float,
    pose: CameraPose,
    references: References,
    verify_top: int = VERIFY_TOP,
) -> dict | None:
    """The `position` member of a refined answer: the first `verify_top` candidates verified against their
    references (stored features where the index has them; the pose's heading, when given, turns the query
    for a learned matcher), a learned matcher stopping at the first confident one."""
    placed = [h for h in answer.hits if h.record.has_position]
    if not placed:
        return None
    records, scores, ids = [h.record for h in placed], [h.score for h in placed], [h.id for h in placed]
    result = refine_candidates(
        pixels, records, scores, temperature, verify_top, heading_deg=pose.heading_deg,
        references=references, ids=ids,
    )  # fmt: skip
    return position_body(result, ids, pose)


def vlad_position(
    pixels: np.ndarray,
    index: GalleryIndex,
    temperature: float,
    pose: CameraPose,
    references: References,
    verify_top: int,
    allowed: list[int] | None,
) -> dict | None:
    """`refined_position` with the candidates the stored VLADs rank first (inside the prior, if any)
    instead of the model's hits (`ASA_CANDIDATES=vlad`)."""
    features = query_features(pixels, references.matcher, pose.heading_deg)
    ids, scores = references.vlad_candidates(features, verify_top, allowed)
    records = index.table.records([int(i) for i in ids])
    placed = [(int(i), float(v)) for i, v in zip(ids, scores, strict=True) if records[int(i)].has_position]
    if not placed:
        return None
    result = refine_candidates(
        features, [records[i] for i, _ in placed], [v for _, v in placed], temperature, verify_top,
        references=references, ids=[i for i, _ in placed],
    )  # fmt: skip
    return position_body(result, [i for i, _ in placed], pose)


def position_body(result: Refinement, ids: list[int], pose: CameraPose) -> dict:
    """The `position` member: a refinement of the candidates with gallery `ids`."""
    footprint = None
    if result.footprint is not None:
        ring = [list(corner) for corner in result.footprint]
        footprint = {"type": "Polygon", "coordinates": [[*ring, ring[0]]]}
    return {
        "ground": {"type": "Point", "coordinates": [result.lon, result.lat]},
        "radius_m": round(result.radius_m, 2),
        "verified": result.verified,
        "inliers": result.inliers,
        "confidence": round(result.confidence, 4),
        "matcher": result.matcher,
        "tried": result.tried,
        "footprint": footprint,
        "reranked": [ids[i] for i in result.order],
        "camera": pose.camera_point(result.lat, result.lon),
    }


async def prepare(
    loaded: Loaded, index: GalleryIndex, data: bytes, near: Near | None, keep_side: int | None = None
) -> tuple[ModelInput, np.ndarray | None, list[int] | None, dict[str, float]]:
    """Off the event loop: the model's input tensor, the upload's pixels when `keep_side` asks for them
    (for verification), the ids the prior allows (None: all) and the seconds spent decoding and
    preprocessing. While this runs the batcher may wait for it (`announce`)."""
    loop = asyncio.get_running_loop()
    size = loaded.describer.img_size
    pixels = None
    with loaded.batcher.announce():
        t0 = time.perf_counter()
        if keep_side is None:
            image = await loop.run_in_executor(loaded.decoder, decode_upload, data, loaded.limits, size)
        else:
            image, pixels = await loop.run_in_executor(
                loaded.decoder, decode_upload_pair, data, loaded.limits, size, keep_side
            )
        t1 = time.perf_counter()
        tensor = await loop.run_in_executor(loaded.decoder, loaded.describer.preprocess, image)
        t2 = time.perf_counter()
        # the prior's R*Tree lookup and distance test run here, off the single inference thread
        allowed = None
        if near is not None:
            allowed = await loop.run_in_executor(
                loaded.decoder, index.table.ids_near, near.lat, near.lon, near.radius_m
            )
    return tensor, pixels, allowed, {"decode": t1 - t0, "preprocess": t2 - t1}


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
