"""Index updates without downtime (`POST /admin/reload`): the indexes whose directory now holds another build
are reopened, checked as at start-up, warmed up and swapped in, all or nothing.

- Changed: a view's directory holds another `IndexVersion` (manifest digest, manifest file identity) than
  the one served. The directories are the ones the server started with.
- Checked: `lifecycle.open_versioned`, the start-up checks (view, descriptor dimension, checkpoint hash,
  the files against each other); then one real query through the batcher (`warm_up_index`) and, for the
  satellite view, the live tracks' gallery. The heavy parts run off the event loop.
- Swapped: on the event loop in one step without an await, so a request sees the old builds or the new
  ones. A request holds a lease on the build it started with (`Loaded.lease`) and finishes on it; a
  replaced build is closed once its last lease ends, on the inference thread after the batches already
  handed to it (`MicroBatcher.call_after_batches`). New live tracks use the new satellite gallery; open
  ones finish on theirs (`TrackStore.use_gallery`).
- Refused: a failed check swaps nothing and closes what it opened; 409 problem that says which view and why.
- One at a time (`Loaded.reload_lock`): a second reload waits, then finds the builds the first swapped in.
  A reload runs to its end even if its client goes away, so nothing it opened is left open.
- Watched (`watch_indexes`, on by default under `--workers N`): each worker process looks at the index
  directories every few seconds and runs the same reload when one holds a new build, so a rebuild (or one
  POST /admin/reload, which reaches one worker) swaps every worker. A refused build is logged once and
  not retried until the directory changes again.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Iterable
from pathlib import Path

from locate.states import GalleryStates, LargeGallery
from service.lifecycle import (
    Loaded,
    StartupError,
    check_candidates,
    current_version,
    index_paths,
    live_gallery,
    log_references,
    open_versioned,
    warm_up_index,
)
from service.metrics import ServiceMetrics
from service.problems import Problem
from service.schemas import ReloadAnswer, ReloadedIndex
from service.served import ServedIndex
from service.settings import ServiceSettings
from service.tracks import TrackStore

log = logging.getLogger("asa.service")
REFUSED = "Index not reloaded"


async def reload_indexes(
    loaded: Loaded, settings: ServiceSettings, metrics: ServiceMetrics, tracks: TrackStore
) -> ReloadAnswer:
    """Reopen, check, warm up and swap in the changed indexes; a Problem (409) keeps the old ones."""
    task = asyncio.ensure_future(_reload(loaded, settings, metrics, tracks))
    return await asyncio.shield(task)  # a client that goes away does not cut a reload in half


async def _reload(
    loaded: Loaded, settings: ServiceSettings, metrics: ServiceMetrics, tracks: TrackStore
) -> ReloadAnswer:
    async with loaded.reload_lock:
        fresh = await asyncio.to_thread(open_changed, loaded, settings)
        try:
            live = await warm_up_fresh(loaded, fresh)
        except BaseException:
            retire(loaded, fresh.values())
            raise
        previous = swap(loaded, fresh, live, metrics, tracks)
        return answer(loaded, previous)


async def watch_indexes(
    loaded: Loaded, settings: ServiceSettings, metrics: ServiceMetrics, tracks: TrackStore
) -> None:
    """Reload whenever an index directory holds a build this process does not serve (until cancelled)."""
    refused_versions: set[tuple[str, object]] = set()
    while True:
        await asyncio.sleep(settings.watch_interval_s)
        on_disk = await asyncio.to_thread(versions_on_disk, settings)
        new = {
            (view, version)
            for view, version in on_disk.items()
            if version != loaded.served[view].version and (view, version) not in refused_versions
        }
        if not new:
            continue
        try:
            answer = await reload_indexes(loaded, settings, metrics, tracks)
            log.info("a new build on disk: reloaded %s", ", ".join(answer.reloaded) or "nothing")
        except Problem as problem:  # refused (409), or the queue was full (503): a refusal is not retried
            log.warning("a new build on disk was not swapped in: %s", problem.detail)
            if problem.status == 409:
                refused_versions |= new
        except Exception:
            log.exception("reloading a new build on disk failed")
            refused_versions |= new


def versions_on_disk(settings: ServiceSettings) -> dict[str, object]:
    """The version each index directory holds now; a directory without a readable manifest is left out
    (a reload would refuse it; the next look may find it complete)."""
    found = {}
    for view, path in index_paths(settings):
        try:
            found[view] = current_version(view, path)
        except StartupError:
            continue
    return found


def open_changed(loaded: Loaded, settings: ServiceSettings) -> dict[str, ServedIndex]:
    """Off the event loop: the views whose directory holds another build than the one served, opened and
    checked; a Problem for the first that fails (those opened before it are closed)."""
    fresh: dict[str, ServedIndex] = {}
    try:
        for view, path in index_paths(settings):
            opened = open_if_changed(loaded, view, path, settings.index_mmap)
            if opened is not None:
                fresh[view] = opened
                if view == "satellite":
                    try:
                        check_candidates(settings, opened.index, loaded.matcher)
                    except StartupError as exc:
                        raise refused(loaded, view, path, str(exc)) from None
    except BaseException:
        for served in fresh.values():  # no query has used them yet: closed at once
            served.index.close()
        raise
    return fresh


def open_if_changed(loaded: Loaded, view: str, path: Path, mmap: bool) -> ServedIndex | None:
    try:
        if current_version(view, path) == loaded.served[view].version:
            return None
        return open_versioned(view, path, loaded.describer, mmap)
    except StartupError as exc:
        raise refused(loaded, view, path, str(exc)) from None


async def warm_up_fresh(loaded: Loaded, fresh: dict[str, ServedIndex]) -> GalleryStates | LargeGallery | None:
    """A real query on each new build; the live tracks' gallery of a new satellite build (None: no new
    satellite build, or one that cannot be tracked over)."""
    for view, served in fresh.items():
        try:
            await warm_up_index(loaded, served.index)
        except Problem:  # the queue is full or the query timed out: 503 with Retry-After, as for any query
            raise
        except Exception as exc:
            reason = f"{view} index: the warm-up query failed ({exc})"
            raise refused(loaded, view, served.index.path, reason) from exc
    if "satellite" not in fresh:
        return None
    log_references(fresh["satellite"].index, loaded.matcher)
    return await asyncio.to_thread(live_gallery, fresh["satellite"].index)


def swap(
    loaded: Loaded,
    fresh: dict[str, ServedIndex],
    live: GalleryStates | LargeGallery | None,
    metrics: ServiceMetrics,
    tracks: TrackStore,
) -> dict[str, str]:
    """On the event loop, without an await: the new builds in, the old ones retired; returns the replaced
    versions by view."""
    previous = {}
    for view, served in fresh.items():
        old = loaded.served[view]
        loaded.served[view] = served
        retire(loaded, [old])
        metrics.show_index(view, served.version.name, len(served.index), replaces=old.version.name)
        previous[view] = old.version.name
        log.info("reloaded the %s index: %s -> %s", view, old.version.name, served.version.name)
    if "satellite" in fresh:
        loaded.live = live
        tracks.use_gallery(live)
    return previous


def retire(loaded: Loaded, served: Iterable[ServedIndex]) -> None:
    """Close each once no request holds it, after the batches that may still search it."""
    for each in served:
        each.retire(lambda index: loaded.batcher.call_after_batches(index.close))


def answer(loaded: Loaded, previous: dict[str, str]) -> ReloadAnswer:
    indexes = {
        view: ReloadedIndex(
            **served.describe().model_dump(),
            status="reloaded" if view in previous else "unchanged",
            previous_version=previous.get(view),
        )
        for view, served in loaded.served.items()
    }
    return ReloadAnswer(
        reloaded=[view for view in indexes if view in previous],
        unchanged=[view for view in indexes if view not in previous],
        indexes=indexes,
    )


def refused(loaded: Loaded, view: str, path: Path, reason: str) -> Problem:
    """409: why the view's new build was refused, and the version still served."""
    kept = loaded.served[view].version.name
    reason = without_path(reason.removeprefix(f"{view} index: "), path)
    detail = f"{view} index: {reason}; still serving {view} index {kept}"
    return Problem(409, REFUSED, detail, view=view, version=kept)


def without_path(message: str, path: Path) -> str:
    """Answers name no filesystem path: the directory's own path is cut (its files keep their names)."""
    for form in sorted({str(path.resolve()), str(path)}, key=len, reverse=True):
        message = message.replace(f"{form}: ", "").replace(f"{form}/", "").replace(form, "the directory")
    return message
