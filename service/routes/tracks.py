"""Live tracks: a flight localized frame by frame (`locate.live`), as a GPS substitute.

`POST /tracks` opens one; `POST /tracks/{id}/frames` folds in a frame (image body; optional time,
altitude, heading, pitch) and answers the filtered position as a GeoJSON Point Feature with its radius and
the frame's candidates; `GET /tracks/{id}` is the trajectory (a LineString and a Point per kept frame);
`GET /tracks/{id}/nmea` the latest fix as NMEA 0183 GGA + RMC; `DELETE /tracks/{id}` closes it.
Limits and ownership: `service.tracks`.
"""

from __future__ import annotations

import asyncio
import time
from datetime import UTC, datetime
from typing import Annotated

from fastapi import APIRouter, Query, Request, Response
from fastapi import Path as PathParam

from index.errors import FlightRecordError, IndexConfigError
from locate.live import LiveFix, LiveTrack
from service.auth import API_KEY_REQUIRED, CallerDep
from service.contract import problems
from service.dependencies import LoadedDep, SettingsDep
from service.lifecycle import Loaded
from service.nmea import NmeaFix, sentences
from service.params import Altitude, CameraPose, Heading, Pitch
from service.problems import Problem
from service.routes.queries import GeoJSONResponse, prepare, require_refinement
from service.tracks import TrackStore
from service.uploads import IMAGE_BODY, UPLOAD_PROBLEMS, image_bytes

router = APIRouter(tags=["tracks"], dependencies=[API_KEY_REQUIRED], responses=problems(503))
TRACK_PROBLEMS = problems(404, 410)  # no such track (or another caller's); closed or idle too long
TrackId = Annotated[str, PathParam(min_length=1, max_length=64, description="the id POST /tracks gave")]
FrameTime = Annotated[
    float | None,
    Query(
        ge=0,
        le=1e10,
        description="the frame's time in seconds (any origin, increasing); default: seconds since the "
        "track was opened, at receipt (give it for every frame or for none)",
    ),
]
Verify = Annotated[bool, Query(description="verify the frame against the gallery's pixels (needs OpenCV)")]
Move = Annotated[
    float | None,
    Query(
        ge=-1e5, le=1e5, description="the autopilot's displacement since the previous frame (m); both or none"
    ),
]


def store(request: Request) -> TrackStore:
    """The server's tracks (set by the lifespan before it is ready: every route here needs LoadedDep)."""
    return request.app.state.tracks


@router.post("/tracks", status_code=201, summary="Open a live track", responses=problems(429, 501))
async def open_track(request: Request, loaded: LoadedDep, caller: CallerDep) -> dict:
    entry = store(request).create(caller, datetime.now(UTC))
    return {"id": entry.id, "created": entry.created.isoformat(), "frames": 0, "links": _links(entry.id)}


@router.post(
    "/tracks/{track_id}/frames",
    summary="Fold a frame into a live track: the filtered position (GeoJSON Point Feature)",
    response_class=GeoJSONResponse,
    openapi_extra=IMAGE_BODY,
    responses=UPLOAD_PROBLEMS | TRACK_PROBLEMS,
)
async def add_frame(
    request: Request,
    loaded: LoadedDep,
    settings: SettingsDep,
    caller: CallerDep,
    track_id: TrackId,
    time_s: FrameTime = None,
    altitude_m: Altitude = None,
    heading_deg: Heading = None,
    pitch_deg: Pitch = None,
    verify: Verify = True,
    east_m: Move = None,
    north_m: Move = None,
) -> GeoJSONResponse:
    pose = CameraPose(altitude_m, heading_deg, pitch_deg)
    pose.given()  # 422 for a partial pose, before the upload is read
    if (east_m is None) != (north_m is None):
        raise Problem(422, "Invalid request", "a displacement needs both east_m and north_m")
    move = (east_m, north_m) if east_m is not None else None
    if verify:
        require_refinement(loaded)
    entry = store(request).get(track_id, caller)
    data = await image_bytes(request, settings.max_body_bytes)
    received = datetime.now(UTC)
    keep_side = settings.verify_max_side if verify else None
    with loaded.lease("satellite") as satellite:  # the descriptor is all the track takes from the answer
        tensor, pixels, _, _ = await prepare(loaded, satellite, data, None, keep_side)
        answer = await loaded.batcher.submit(tensor, satellite, 1)
    async with entry.lock:
        at = time_s if time_s is not None else time.monotonic() - entry.opened
        fix = await _step(loaded, entry.track, answer.descriptor, pixels, at, move, heading_deg)
        entry.receipts.append((received, altitude_m))
        entry.last_seen = time.monotonic()
    return GeoJSONResponse(frame_feature(entry.track, fix, pose))


@router.get(
    "/tracks/{track_id}",
    summary="A live track's trajectory (GeoJSON)",
    response_class=GeoJSONResponse,
    responses=TRACK_PROBLEMS,
)
async def get_track(
    request: Request, loaded: LoadedDep, caller: CallerDep, track_id: TrackId
) -> GeoJSONResponse:
    entry = store(request).get(track_id, caller)
    fixes = list(entry.track.history)
    line = {
        "type": "Feature",
        "id": "trajectory",
        "geometry": {"type": "LineString", "coordinates": [[f.lon, f.lat] for f in fixes]}
        if len(fixes) >= 2
        else None,
        "properties": {"frames": len(fixes), "total_frames": entry.track.frames},
    }
    points = [frame_feature(entry.track, f, CameraPose(None, None, None), candidates=False) for f in fixes]
    body = {"type": "FeatureCollection", "id": entry.id, "created": entry.created.isoformat()}
    return GeoJSONResponse(body | {"features": [line, *points]})


@router.get(
    "/tracks/{track_id}/nmea",
    summary="The latest fix as NMEA 0183 GGA and RMC sentences",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}}} | TRACK_PROBLEMS | problems(409),
)
async def get_nmea(request: Request, loaded: LoadedDep, caller: CallerDep, track_id: TrackId) -> Response:
    entry = store(request).get(track_id, caller)
    history = list(entry.track.history)
    if not history:
        raise Problem(409, "No fix yet", "the track has no frame yet")
    latest = _nmea(history[-1], *entry.receipts[-1])
    previous = _nmea(history[-2], entry.receipts[-2][0], None) if len(history) >= 2 else None
    return Response(sentences(latest, previous), media_type="text/plain")


@router.delete("/tracks/{track_id}", status_code=204, summary="Close a live track", responses=TRACK_PROBLEMS)
async def delete_track(request: Request, loaded: LoadedDep, caller: CallerDep, track_id: TrackId) -> Response:
    store(request).delete(track_id, caller)
    return Response(status_code=204)


async def _step(loaded: Loaded, track: LiveTrack, descriptor, pixels, at: float, move, heading) -> LiveFix:
    loop = asyncio.get_running_loop()
    try:
        return await loop.run_in_executor(loaded.decoder, track.step, descriptor, pixels, at, move, heading)
    except FlightRecordError as exc:  # a frame time before the previous one's
        raise Problem(422, "Invalid request", str(exc)) from None
    except IndexConfigError as exc:  # over a large gallery: none of the first frame's candidates is placed
        raise Problem(422, "Frame not placeable", str(exc)) from None


def frame_feature(track: LiveTrack, fix: LiveFix, pose: CameraPose, candidates: bool = True) -> dict:
    properties = {
        "frame": fix.frame,
        "time_s": round(fix.time_s, 3),
        "radius_m": round(fix.radius_m, 2),
        "confidence": round(fix.confidence, 4),
        "verified": fix.verified,
        "camera": pose.camera_point(fix.lat, fix.lon),
    }
    if candidates:
        records = track.gallery.records  # the track's own gallery: a reload may have replaced the server's
        properties["candidates"] = [
            {
                "id": i,
                "name": records[i].name,
                "score": round(s, 6),
                "center": [records[i].lon, records[i].lat],
            }
            for i, s in zip(fix.candidates, fix.scores, strict=True)
        ]
    return {
        "type": "Feature",
        "id": fix.frame,
        "geometry": {"type": "Point", "coordinates": [fix.lon, fix.lat]},
        "properties": properties,
    }


def _nmea(fix: LiveFix, received: datetime, altitude_m: float | None) -> NmeaFix:
    return NmeaFix(received, fix.lat, fix.lon, fix.radius_m, fix.verified, altitude_m)


def _links(track_id: str) -> dict[str, str]:
    base = f"/tracks/{track_id}"
    return {"frames": f"{base}/frames", "trajectory": base, "nmea": f"{base}/nmea"}
