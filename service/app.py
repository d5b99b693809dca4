"""The FastAPI application: `/localize`, `/navigate`, tiles, health, metrics and the web page.

Everything heavy happens once, in the lifespan: the model and indexes are loaded, cross-checked, warmed up
with a real query, and only then is the service ready. Per request: the body is read under a size cap,
decoded in a thread pool, and the tensor work is micro-batched on one inference thread.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import os
import time
import uuid
import warnings
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Annotated, Any

import torch
from fastapi import FastAPI, Query, Request
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from PIL import Image
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from index.embed import Embedder
from index.gallery import GalleryIndex, Near
from index.query import feature_collection
from model.transforms import to_normalized_tensor
from service.batching import BatchSettings, MicroBatcher
from service.images import ImageLimits, decode_upload
from service.metrics import ServiceMetrics
from service.problems import Problem, problem_response, request_id
from service.settings import ServiceSettings
from service.thumbnails import thumbnail_jpeg

log = logging.getLogger("asa.service")
STATIC = Path(__file__).parent / "static"
GEOJSON = "application/geo+json"
MAX_TOP_K = 100


def package_version() -> str:
    try:
        return version("asa-geoloc")
    except PackageNotFoundError:
        return "0+unknown"


class StartupError(RuntimeError):
    """The model and indexes do not fit together (or cannot be loaded); one line for the operator."""


@dataclass
class Loaded:
    embedder: Embedder
    satellite: GalleryIndex
    drone: GalleryIndex | None
    batcher: MicroBatcher
    decoder: ThreadPoolExecutor
    ready: bool = False


def open_checked(settings: ServiceSettings, embedder: Embedder) -> tuple[GalleryIndex, GalleryIndex | None]:
    """Open the indexes and check them against the model: view, descriptor dimension, checkpoint hash."""
    from index.errors import USER_ERRORS

    opened = []
    for view, path in (("satellite", settings.satellite_index), ("drone", settings.drone_index)):
        if path is None:
            opened.append(None)
            continue
        try:
            index = GalleryIndex.open(path, embedder.checkpoint_sha256, mmap=settings.index_mmap)
        except USER_ERRORS as exc:
            raise StartupError(f"{view} index: {exc}") from exc
        if index.manifest.view != view:
            raise StartupError(f"{path} is a {index.manifest.view} index; --{view}-index needs a {view} one")
        if index.dim != embedder.dim:
            raise StartupError(f"{path}: {index.dim}-d descriptors, the model makes {embedder.dim}-d")
        opened.append(index)
    return opened[0], opened[1]


def load_embedder(settings: ServiceSettings) -> Embedder:
    from model.checkpoint import CheckpointError

    try:
        return Embedder.from_checkpoint(settings.checkpoint, settings.device)
    except (CheckpointError, RuntimeError) as exc:  # RuntimeError: e.g. an unavailable CUDA device
        raise StartupError(f"checkpoint: {exc}") from exc


def check_startup(settings: ServiceSettings) -> None:
    """Everything the lifespan will load, loaded and checked once: a StartupError names what is wrong."""
    for index in open_checked(settings, load_embedder(settings)):
        if index is not None:
            index.close()


def load_everything(settings: ServiceSettings, metrics: ServiceMetrics) -> Loaded:
    torch.set_num_threads(settings.torch_threads or os.cpu_count() or 1)
    Image.MAX_IMAGE_PIXELS = settings.max_pixels  # Pillow's own bomb check agrees with ours (413 above it)
    warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # check_dimensions answers those
    embedder = load_embedder(settings)
    satellite, drone = open_checked(settings, embedder)
    batch = BatchSettings(
        settings.max_batch_size,
        settings.max_wait_ms,
        settings.queue_size,
        settings.request_timeout_s,
        settings.faiss_threads,
    )
    for view, index in (("satellite", satellite), ("drone", drone)):
        if index is not None:
            metrics.index_size.labels(view).set(len(index))
    for name in (
        "max_batch_size",
        "max_wait_ms",
        "queue_size",
        "request_timeout_s",
        "max_body_bytes",
        "max_pixels",
        "torch_threads",
        "faiss_threads",
        "decode_threads",
    ):
        metrics.setting.labels(name).set(float(getattr(settings, name)))
    decoder = ThreadPoolExecutor(settings.decode_threads, thread_name_prefix="decode")
    return Loaded(embedder, satellite, drone, MicroBatcher(embedder, batch, metrics), decoder)


async def warm_up(loaded: Loaded) -> None:
    """One real query through the batcher (first oneDNN kernels, FAISS and SQLite paths)."""
    size = loaded.embedder.config.img_size
    tensor = to_normalized_tensor(Image.new("RGB", (size, size), (128, 128, 128)))
    for index in (loaded.satellite, loaded.drone):
        if index is not None:
            await loaded.batcher.submit(tensor, index, 1, None)


def create_app(settings: ServiceSettings) -> FastAPI:
    metrics = ServiceMetrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        loaded = await asyncio.to_thread(load_everything, settings, metrics)
        app.state.loaded = loaded
        loaded.batcher.start()
        await warm_up(loaded)
        loaded.ready = True
        metrics.ready.set(1)
        log.info(
            "ready: %s vectors (satellite)%s",
            len(loaded.satellite),
            f", {len(loaded.drone)} (drone)" if loaded.drone else "",
        )
        try:
            yield
        finally:
            metrics.ready.set(0)
            await loaded.batcher.stop()
            loaded.decoder.shutdown(wait=False)
            for index in (loaded.satellite, loaded.drone):
                if index is not None:
                    index.close()

    app = FastAPI(
        title="asa-geoloc",
        version=package_version(),
        summary="UAV visual geo-localization: drone photo -> satellite tiles; tile -> flight photos",
        lifespan=lifespan,
    )
    app.state.settings, app.state.metrics = settings, metrics
    install_middleware(app, settings, metrics)
    install_error_handlers(app)
    install_routes(app, settings, metrics)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    return app


PUBLIC_PATHS = ("/healthz", "/readyz", "/", "/favicon.ico")  # and /static/: page assets hold no data


def install_middleware(app: FastAPI, settings: ServiceSettings, metrics: ServiceMetrics) -> None:
    keys = settings.keys()

    @app.middleware("http")
    async def request_context(request: Request, call_next):
        given = request.headers.get("x-request-id", "")
        request.state.request_id = given if given.isalnum() and len(given) <= 64 else uuid.uuid4().hex
        started = time.perf_counter()
        path = request.url.path
        refusal = None
        if (
            keys
            and path not in PUBLIC_PATHS
            and not path.startswith("/static/")
            and request.method != "OPTIONS"
        ):
            refusal = check_api_key(request, keys)
        try:
            response = refusal or await call_next(request)
        except Exception:  # counted, logged and answered here, so 500s get metrics, a log line and CORS
            log.exception("%s unhandled error on %s", request.state.request_id, path)
            response = internal_error(request)
        elapsed = time.perf_counter() - started
        route = request.scope.get("route")
        endpoint = getattr(route, "path", "unmatched")
        metrics.requests.labels(endpoint, str(response.status_code)).inc()
        metrics.latency.labels(endpoint).observe(elapsed)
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

    if settings.origins():  # added last: outermost, so that 401/403 answers carry CORS headers too
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.origins(),
            allow_methods=["GET", "POST"],
            allow_headers=["Authorization", "X-API-Key", "Content-Type", "X-Request-ID"],
            expose_headers=["X-Request-ID"],
        )


def check_api_key(request: Request, keys: tuple[str, ...]) -> Response | None:
    """None when the request carries a valid key (Bearer token or X-API-Key), else its 401/403 problem."""
    given = request.headers.get("x-api-key", "")
    authorization = request.headers.get("authorization", "")
    if not given and authorization[:7].lower() == "bearer ":
        given = authorization[7:].strip()
    if not given:
        return problem_response(
            request,
            401,
            "Unauthorized",
            "send an API key as 'Authorization: Bearer KEY' or 'X-API-Key: KEY'",
            headers={"WWW-Authenticate": "Bearer"},
        )
    matches = [hmac.compare_digest(given.encode(), key.encode()) for key in keys]  # no early exit
    if not any(matches):
        return problem_response(request, 403, "Forbidden", "the API key is not valid")
    return None


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(Problem)
    async def on_problem(request: Request, exc: Problem) -> JSONResponse:
        return problem_response(request, exc.status, exc.title, exc.detail, exc.headers, **exc.members)

    @app.exception_handler(RequestValidationError)
    async def on_invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{"loc": list(e["loc"]), "msg": e["msg"]} for e in exc.errors()]
        detail = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in errors)
        return problem_response(request, 422, "Invalid request", detail, errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def on_http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return problem_response(
            request,
            exc.status_code,
            _reason(exc.status_code),
            str(exc.detail),
            headers=getattr(exc, "headers", None),
        )

    @app.exception_handler(Exception)
    async def on_unexpected(request: Request, exc: Exception) -> JSONResponse:  # outside the middleware
        log.exception("%s unhandled error on %s", request_id(request), request.url.path)
        return internal_error(request)


def internal_error(request: Request) -> JSONResponse:
    detail = "the server failed on this request; quote the request id when reporting it"
    return problem_response(request, 500, "Internal error", detail)


def _reason(status: int) -> str:
    from http import HTTPStatus

    try:
        return HTTPStatus(status).phrase
    except ValueError:
        return "Error"


async def read_capped_body(request: Request, limit: int) -> bytes:
    """The body, refused with 413 as soon as it exceeds `limit` (never buffered whole beyond it)."""
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > limit:
        raise Problem(413, "Body too large", f"{declared} bytes; the limit is {limit}")
    chunks, total = [], 0
    try:
        async for chunk in request.stream():
            total += len(chunk)
            if total > limit:
                raise Problem(413, "Body too large", f"more than {limit} bytes")
            chunks.append(chunk)
    except ClientDisconnect as exc:  # nobody left to answer; logged as a 400, not a server error
        raise Problem(400, "Client disconnected", "the upload ended before its body was complete") from exc
    return b"".join(chunks)


async def image_bytes(request: Request, limit: int) -> bytes:
    """The image of a request: multipart field `image`, or the raw body (any content type)."""
    body = await read_capped_body(request, limit)
    if not request.headers.get("content-type", "").lower().startswith("multipart/form-data"):
        return body

    async def replay() -> dict[str, Any]:
        return {"type": "http.request", "body": body, "more_body": False}

    try:
        form = await Request(request.scope, replay).form(max_files=1, max_fields=16)
    except Exception as exc:
        detail = getattr(exc, "detail", None) or str(exc) or type(exc).__name__
        raise Problem(400, "Malformed multipart body", str(detail)) from exc
    try:
        upload = form.get("image")
        if upload is None or isinstance(upload, str):
            raise Problem(422, "Missing image", "multipart requests need a file field named 'image'")
        return await upload.read()
    finally:
        await form.close()  # spooled temporary files go now, not at garbage collection


def parse_near(lat: float | None, lon: float | None, radius_m: float | None) -> Near | None:
    given = [v is not None for v in (lat, lon, radius_m)]
    if not any(given):
        return None
    if not all(given):
        raise Problem(422, "Invalid request", "a search prior needs all of lat, lon and radius_m")
    return Near(lat, lon, radius_m)


TopK = Annotated[int, Query(ge=1, le=MAX_TOP_K, description="results to return")]
Lat = Annotated[float | None, Query(ge=-90, le=90, description="prior: latitude (WGS-84)")]
Lon = Annotated[float | None, Query(ge=-180, le=180, description="prior: longitude (WGS-84)")]
Radius = Annotated[float | None, Query(gt=0, le=20_037_508, description="prior: radius in metres")]
Size = Annotated[
    int | None, Query(ge=16, le=4096, description="longest side in pixels (capped by thumbnail_max)")
]
ItemId = Annotated[int, PathParam(ge=0, lt=2**63, description="gallery item id (the FAISS id)")]
IMAGE_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {"image": {"type": "string", "format": "binary"}},
                    "required": ["image"],
                }
            },
            **{
                t: {"schema": {"type": "string", "format": "binary"}}
                for t in ("image/jpeg", "image/png", "image/webp", "image/tiff")
            },
        },
    }
}


def install_routes(app: FastAPI, settings: ServiceSettings, metrics: ServiceMetrics) -> None:
    limits = ImageLimits(settings.max_pixels, settings.min_side)

    def loaded_or_503(request: Request) -> Loaded:
        loaded: Loaded | None = getattr(request.app.state, "loaded", None)
        if loaded is None or not loaded.ready:
            raise Problem(
                503, "Not ready", "the model and indexes are still loading", headers={"Retry-After": "5"}
            )
        return loaded

    async def run_query(
        request: Request, index: GalleryIndex, loaded: Loaded, k: int, near: Near | None
    ) -> dict:
        started = time.perf_counter()
        data = await image_bytes(request, settings.max_body_bytes)
        loop = asyncio.get_running_loop()
        size = loaded.embedder.config.img_size
        with loaded.batcher.announce():
            t0 = time.perf_counter()
            image = await loop.run_in_executor(loaded.decoder, decode_upload, data, limits, size)
            t1 = time.perf_counter()
            tensor = await loop.run_in_executor(loaded.decoder, to_normalized_tensor, image)
            t2 = time.perf_counter()
            # the prior's R*Tree lookup and distance test run here, off the single inference thread
            allowed = None
            if near is not None:
                allowed = await loop.run_in_executor(
                    loaded.decoder, index.table.ids_near, near.lat, near.lon, near.radius_m
                )
        metrics.stage.labels("decode").observe(t1 - t0)
        metrics.stage.labels("preprocess").observe(t2 - t1)
        answer = await loaded.batcher.submit(tensor, index, k, allowed)
        timing = {
            "receive": (t0 - started) * 1000,
            "decode": (t1 - t0) * 1000,
            "preprocess": (t2 - t1) * 1000,
            **answer.timing_ms,
            "total": (time.perf_counter() - started) * 1000,
        }
        return feature_collection(
            answer.hits,
            model={
                "checkpoint_sha256": loaded.embedder.checkpoint_sha256,
                **loaded.embedder.config.model_dump(),
            },
            index={
                "view": index.manifest.view,
                "count": len(index),
                "factory": index.manifest.factory,
                "built_at": index.manifest.built_at,
                "format_version": index.manifest.format_version,
            },
            timing_ms={k: round(v, 3) for k, v in timing.items()},
            batch_size=answer.batch_size,
        )

    @app.post(
        "/localize",
        response_class=JSONResponse,
        openapi_extra=IMAGE_BODY,
        summary="Where is this drone image? Ranked geo-tagged satellite tiles (GeoJSON)",
    )
    async def localize(
        request: Request, top_k: TopK = 5, lat: Lat = None, lon: Lon = None, radius_m: Radius = None
    ) -> Response:
        loaded = loaded_or_503(request)
        near = parse_near(lat, lon, radius_m)
        body = await run_query(request, loaded.satellite, loaded, top_k, near)
        return JSONResponse(body, media_type=GEOJSON)

    @app.post(
        "/navigate",
        response_class=JSONResponse,
        openapi_extra=IMAGE_BODY,
        summary="Which flight-record images show this satellite tile? (GeoJSON)",
    )
    async def navigate(
        request: Request, top_k: TopK = 5, lat: Lat = None, lon: Lon = None, radius_m: Radius = None
    ) -> Response:
        loaded = loaded_or_503(request)
        if loaded.drone is None:
            raise Problem(404, "No drone index", "this server was started without --drone-index")
        near = parse_near(lat, lon, radius_m)
        body = await run_query(request, loaded.drone, loaded, top_k, near)
        return JSONResponse(body, media_type=GEOJSON)

    async def gallery_image(
        request: Request, index: GalleryIndex | None, item: int, size: int | None
    ) -> Response:
        if index is None:
            raise Problem(404, "No such index", "this server has no drone index")
        record = index.table.records([item]).get(item)
        if record is None:
            raise Problem(404, "Unknown id", f"no gallery item {item} (ids run 0..{len(index) - 1})")
        loaded = loaded_or_503(request)
        data = await asyncio.get_running_loop().run_in_executor(
            loaded.decoder,
            thumbnail_jpeg,
            record,
            min(size or settings.thumbnail_max, settings.thumbnail_max),
        )
        return Response(data, media_type="image/jpeg", headers={"Cache-Control": "public, max-age=3600"})

    @app.get("/tiles/{item}", summary="A satellite gallery tile as JPEG", response_class=Response)
    async def tile(request: Request, item: ItemId, size: Size = None) -> Response:
        return await gallery_image(request, loaded_or_503(request).satellite, item, size)

    @app.get("/flight-images/{item}", summary="A flight-record image as JPEG", response_class=Response)
    async def flight_image(request: Request, item: ItemId, size: Size = None) -> Response:
        return await gallery_image(request, loaded_or_503(request).drone, item, size)

    @app.get("/healthz", summary="Liveness")
    async def healthz() -> dict[str, str]:
        return {"status": "alive"}

    @app.get("/readyz", summary="Readiness: model and indexes loaded, consistent and warmed up")
    async def readyz(request: Request) -> dict[str, Any]:
        loaded = loaded_or_503(request)
        return {
            "status": "ready",
            "satellite_vectors": len(loaded.satellite),
            "drone_vectors": len(loaded.drone) if loaded.drone else None,
        }

    @app.get("/metrics", summary="Prometheus metrics", response_class=Response)
    async def prometheus() -> Response:
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    @app.get("/overview", summary="The gallery's extent and item positions, for the web page")
    async def overview(request: Request) -> dict[str, Any]:
        loaded = loaded_or_503(request)
        return {
            view: gallery_extent(index)
            for view, index in (("satellite", loaded.satellite), ("drone", loaded.drone))
            if index is not None
        }

    @app.get("/", include_in_schema=False)
    async def page() -> FileResponse:
        return FileResponse(STATIC / "index.html", media_type="text/html")


def gallery_extent(index: GalleryIndex) -> dict[str, Any]:
    """Bounding box [west, south, east, north] of the gallery's positions (RFC 7946 order) and its size."""
    bounds = index.table.bounds()
    return {"count": len(index), "bbox": list(bounds) if bounds else None}


def app_from_environment() -> FastAPI:
    """uvicorn factory (`asa-serve --workers N`): settings from the ASA_* variables `asa-serve` exported."""
    return create_app(ServiceSettings())
