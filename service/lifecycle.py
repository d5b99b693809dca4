"""Start-up and shut-down: load the model and indexes, cross-check them, warm them up, and release them.

Everything heavy happens once, in the lifespan: the model and indexes are loaded, cross-checked, warmed up
with a real query, and only then is the service ready (`app.state.loaded.ready`). `asa-serve` runs the same
checks before starting uvicorn (`check_startup`), so a bad setting stops it with one line.
"""

from __future__ import annotations

import asyncio
import logging
import os
import warnings
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Any

import torch
from fastapi import FastAPI
from PIL import Image

from index.embed import Embedder
from index.errors import IndexConfigError
from index.gallery import GalleryIndex
from index.live import LiveGallery
from service.batching import BatchSettings, MicroBatcher
from service.images import ImageLimits
from service.metrics import ServiceMetrics
from service.settings import ServiceSettings
from service.tracks import TrackStore

log = logging.getLogger("asa.service")
GAUGED_SETTINGS = (  # published as asa_setting{name}
    "max_batch_size",
    "max_wait_ms",
    "queue_size",
    "request_timeout_s",
    "max_body_bytes",
    "max_pixels",
    "torch_threads",
    "faiss_threads",
    "decode_threads",
)


class StartupError(RuntimeError):
    """The model and indexes do not fit together (or cannot be loaded); one line for the operator."""


@dataclass
class Loaded:
    embedder: Embedder
    satellite: GalleryIndex
    drone: GalleryIndex | None
    batcher: MicroBatcher
    decoder: ThreadPoolExecutor
    limits: ImageLimits
    live: LiveGallery | None = None  # the satellite gallery as live tracks need it (None: not trackable)
    ready: bool = False
    model_info: dict[str, Any] = field(init=False)  # the answers' `model` member, the same for every query

    def __post_init__(self) -> None:
        self.model_info = {
            "checkpoint_sha256": self.embedder.checkpoint_sha256,
            **self.embedder.config.model_dump(),
        }

    def indexes(self) -> list[tuple[str, GalleryIndex]]:
        """(view, index) of the indexes this server has."""
        pairs = (("satellite", self.satellite), ("drone", self.drone))
        return [(view, index) for view, index in pairs if index is not None]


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


def batch_settings(settings: ServiceSettings) -> BatchSettings:
    return BatchSettings(
        settings.max_batch_size,
        settings.max_wait_ms,
        settings.queue_size,
        settings.request_timeout_s,
        settings.faiss_threads,
    )


def load_everything(settings: ServiceSettings, metrics: ServiceMetrics) -> Loaded:
    torch.set_num_threads(settings.torch_threads or os.cpu_count() or 1)
    Image.MAX_IMAGE_PIXELS = settings.max_pixels  # Pillow's own bomb check agrees with ours (413 above it)
    warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # check_dimensions answers those
    embedder = load_embedder(settings)
    satellite, drone = open_checked(settings, embedder)
    batcher = MicroBatcher(embedder, batch_settings(settings), metrics)
    decoder = ThreadPoolExecutor(settings.decode_threads, thread_name_prefix="decode")
    limits = ImageLimits(settings.max_pixels, settings.min_side)
    loaded = Loaded(embedder, satellite, drone, batcher, decoder, limits, live_gallery(satellite))
    for view, index in loaded.indexes():
        metrics.index_size.labels(view).set(len(index))
    for name in GAUGED_SETTINGS:
        metrics.setting.labels(name).set(float(getattr(settings, name)))
    return loaded


def live_gallery(satellite: GalleryIndex) -> LiveGallery | None:
    """Every positioned satellite item for the live tracks, loaded once; None (and /tracks answers 501)
    when the gallery has no positions or more than the grid filter holds."""
    try:
        return LiveGallery(satellite)
    except IndexConfigError as exc:
        log.warning("live tracks are off: %s", exc)
        return None


async def warm_up(loaded: Loaded) -> None:
    """One real query through the batcher (first oneDNN kernels, FAISS and SQLite paths)."""
    size = loaded.embedder.config.img_size
    tensor = loaded.embedder.preprocess(Image.new("RGB", (size, size), (128, 128, 128)))
    for _, index in loaded.indexes():
        await loaded.batcher.submit(tensor, index, 1, None)


async def release(loaded: Loaded) -> None:
    await loaded.batcher.stop()
    loaded.decoder.shutdown(wait=False)
    for _, index in loaded.indexes():
        index.close()


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Load, warm up and mark ready (`app.state.loaded`); on shut-down stop the batcher, close the indexes."""
    settings: ServiceSettings = app.state.settings
    metrics: ServiceMetrics = app.state.metrics
    loaded = await asyncio.to_thread(load_everything, settings, metrics)
    app.state.loaded = loaded
    app.state.tracks = TrackStore(loaded.live, settings) if loaded.live is not None else None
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
        await release(loaded)
