"""The server's lifespan: everything loaded, cross-checked and warmed up once before it is ready
(`service.lifecycle`), the watcher of the index directories started (`service.reload.watch_indexes`), and
all of it released on shut-down."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from service.lifecycle import Loaded, load_everything, release, warm_up
from service.metrics import ServiceMetrics
from service.reload import watch_indexes
from service.settings import ServiceSettings
from service.tracks import TrackStore

log = logging.getLogger("asa.service")


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Load, warm up and mark ready (`app.state.loaded`); on shut-down stop the batcher, close the indexes."""
    settings: ServiceSettings = app.state.settings
    metrics: ServiceMetrics = app.state.metrics
    loaded = await asyncio.to_thread(load_everything, settings, metrics)
    app.state.loaded = loaded
    # without a gallery, opening a track is a 501
    app.state.tracks = TrackStore(loaded.live, settings, loaded.matcher)
    loaded.batcher.start()
    await warm_up(loaded)
    loaded.ready = True
    metrics.ready.set(1)
    log.info(
        "ready: %s vectors (satellite)%s",
        len(loaded.satellite),
        f", {len(loaded.drone)} (drone)" if loaded.drone else "",
    )
    watcher = start_watching(app, loaded, settings)
    try:
        yield
    finally:
        metrics.ready.set(0)
        if watcher is not None:
            watcher.cancel()
        await release(loaded)


def start_watching(app: FastAPI, loaded: Loaded, settings: ServiceSettings) -> asyncio.Task | None:
    """The task that swaps in new builds found on disk (`reload.watch_indexes`), if watching is on."""
    if not settings.watch_interval_s:
        return None
    log.info("watching the index directories every %g s for new builds", settings.watch_interval_s)
    return asyncio.create_task(watch_indexes(loaded, settings, app.state.metrics, app.state.tracks))
