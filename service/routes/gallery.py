"""Gallery images for the browser, by id only (`/tiles/{item}`, `/flight-images/{item}`), and the
galleries' extents (`/overview`)."""

from __future__ import annotations

import asyncio
from typing import Annotated

from fastapi import APIRouter, Query, Response
from fastapi import Path as PathParam
from fastapi.responses import JSONResponse

from index.gallery import GalleryIndex
from service.auth import API_KEY_REQUIRED
from service.contract import problems
from service.dependencies import LoadedDep, SettingsDep
from service.lifecycle import Loaded
from service.problems import Problem
from service.schemas import GalleryExtent
from service.settings import ServiceSettings
from service.thumbnails import thumbnail_jpeg

Size = Annotated[
    int | None, Query(ge=16, le=4096, description="longest side in pixels (capped by thumbnail_max)")
]
ItemId = Annotated[int, PathParam(ge=0, lt=2**63, description="gallery item id (the FAISS id)")]
JPEG = {"response_class": Response, "responses": {200: {"content": {"image/jpeg": {}}}} | problems(404)}

router = APIRouter(tags=["gallery"], dependencies=[API_KEY_REQUIRED], responses=problems(503))


@router.get("/tiles/{item}", summary="A satellite gallery tile as JPEG", **JPEG)
async def tile(loaded: LoadedDep, settings: SettingsDep, item: ItemId, size: Size = None) -> Response:
    with loaded.lease("satellite") as satellite:
        return await gallery_image(loaded, satellite, item, thumbnail_side(settings, size))


@router.get("/flight-images/{item}", summary="A flight-record image as JPEG", **JPEG)
async def flight_image(loaded: LoadedDep, settings: SettingsDep, item: ItemId, size: Size = None) -> Response:
    with loaded.lease("drone") as drone:
        return await gallery_image(loaded, drone, item, thumbnail_side(settings, size))


def thumbnail_side(settings: ServiceSettings, size: int | None) -> int:
    return min(size or settings.thumbnail_max, settings.thumbnail_max)


async def gallery_image(loaded: Loaded, index: GalleryIndex | None, item: int, side: int) -> Response:
    if index is None:
        raise Problem(404, "No such index", "this server has no drone index")
    record = index.table.records([item]).get(item)
    if record is None:
        raise Problem(404, "Unknown id", f"no gallery item {item} (ids run 0..{len(index) - 1})")
    data = await asyncio.get_running_loop().run_in_executor(loaded.decoder, thumbnail_jpeg, record, side)
    return Response(data, media_type="image/jpeg", headers={"Cache-Control": "public, max-age=3600"})


MAX_LISTED = 500
DEGREES = r"-?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)"  # a decimal number: what float() reads, no exponent
BBox = Annotated[
    str,
    Query(
        pattern=rf"^{DEGREES},{DEGREES},{DEGREES},{DEGREES}$",
        description="west,south,east,north in degrees (RFC 7946 order)",
    ),
]
Limit = Annotated[int, Query(ge=1, le=MAX_LISTED, description="most items to list")]


@router.get(
    "/tiles",
    summary="The satellite items whose footprint meets a box: ids and footprints, for a map's visible area",
    response_class=JSONResponse,
)
async def tiles_in_box(loaded: LoadedDep, bbox: BBox, limit: Limit = 200) -> JSONResponse:
    west, south, east, north = (float(v) for v in bbox.split(","))
    if not (-180 <= west <= east <= 180 and -90 <= south <= north <= 90):
        raise Problem(
            422, "Invalid request", "bbox must be west,south,east,north with west <= east, south <= north"
        )
    with loaded.lease("satellite") as satellite:  # the ids and records of one build, even across a reload
        table = satellite.table
        loop = asyncio.get_running_loop()
        ids = await loop.run_in_executor(
            loaded.decoder, table.ids_in_box, west, south, east, north, limit + 1
        )
        records = table.records(ids[:limit])
    features = [
        {"type": "Feature", "id": i, "geometry": r.footprint, "properties": {"name": r.name}}
        for i, r in records.items()
        if r.footprint is not None
    ]
    return JSONResponse({"type": "FeatureCollection", "truncated": len(ids) > limit, "features": features})


@router.get(
    "/overview",
    summary="The gallery's extent and item positions, for the web page",
    response_model=dict[str, GalleryExtent],
)
async def overview(loaded: LoadedDep) -> dict[str, GalleryExtent]:
    return {view: gallery_extent(index) for view, index in loaded.indexes()}


def gallery_extent(index: GalleryIndex) -> GalleryExtent:
    """Bounding box [west, south, east, north] of the gallery's positions (RFC 7946 order) and its size."""
    bounds = index.table.bounds()
    return GalleryExtent(count=len(index), bbox=list(bounds) if bounds else None)
