"""Micro-batching: concurrent queries share one model forward.

Requests put a `Query` (a preprocessed tensor and what to search) on a bounded asyncio queue. One collector
task takes the first waiting query, then more until `max_batch_size` or `max_wait_ms` after the first, and
hands the batch to a single inference thread (describe + search), so the event loop never runs tensor work.
The batch only waits while other requests are still being decoded (a lone request is never delayed).
A full queue is refused at once (503 + Retry-After); a query that waits past its timeout is answered 503
and dropped from any batch not yet started.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import faiss
import numpy as np

from index.describer import Describer, ModelInput
from index.gallery import GalleryIndex, SearchHit
from service.metrics import ServiceMetrics
from service.problems import Problem


@dataclass
class Query:
    image: ModelInput  # [3, S, S], normalised
    index: GalleryIndex
    k: int
    allowed: list[int] | None  # a search prior, resolved to gallery ids before queueing (None: everything)
    future: asyncio.Future = field(repr=False)
    enqueued: float = field(default_factory=time.perf_counter)


@dataclass(frozen=True)
class Answer:
    hits: list[SearchHit]
    timing_ms: dict[str, float]  # queue, inference (the batch's forward), search
    batch_size: int
    descriptor: np.ndarray  # [dim] the query's unit descriptor (a live track scores it against every item)


@dataclass(frozen=True)
class BatchSettings:
    max_batch_size: int
    max_wait_ms: float
    queue_size: int
    request_timeout_s: float
    faiss_threads: int = 1


class MicroBatcher:
    def __init__(self, describer: Describer, settings: BatchSettings, metrics: ServiceMetrics) -> None:
        self.describer, self.settings, self.metrics = describer, settings, metrics
        self.queue: asyncio.Queue[Query] = asyncio.Queue(maxsize=settings.queue_size)
        # OpenMP thread counts are per calling thread: FAISS's must be set on the thread that searches.
        self.executor = ThreadPoolExecutor(
            max_workers=1,
            thread_name_prefix="inference",
            initializer=faiss.omp_set_num_threads,
            initargs=(settings.faiss_threads,),
        )
        self._task: asyncio.Task | None = None
        self.incoming = 0  # requests being decoded: the only ones worth waiting for

    @contextlib.contextmanager
    def announce(self) -> Iterator[None]:
        """Wrap a request's decoding: while any is in progress, a batch may wait for it (up to max_wait_ms);
        with none, a batch closes at once, so a lone request pays no batching delay."""
        self.incoming += 1
        try:
            yield
        finally:
            self.incoming -= 1

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._collect_forever())

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        self.executor.shutdown(wait=True)

    def call_after_batches(self, fn: Callable[[], object]) -> None:
        """Run `fn` on the inference thread after the batches already handed to it (one thread, first in
        first out): what a released query used may be freed there, because a batch handed over later
        holds only queries whose requests are still waiting for it (`_collect_forever` drops the others
        just before handing a batch over)."""
        try:
            self.executor.submit(fn)
        except RuntimeError:  # the batcher has stopped: no batch runs any more
            fn()

    async def submit(
        self, image: ModelInput, index: GalleryIndex, k: int, allowed: list[int] | None = None
    ) -> Answer:
        query = Query(image, index, k, allowed, asyncio.get_running_loop().create_future())
        try:
            self.queue.put_nowait(query)
        except asyncio.QueueFull:
            self.metrics.rejected.labels("queue_full").inc()
            raise Problem(
                503,
                "Service busy",
                "the inference queue is full; retry shortly",
                headers={"Retry-After": "1"},
            ) from None
        self.metrics.queue_depth.set(self.queue.qsize())
        try:
            return await asyncio.wait_for(asyncio.shield(query.future), self.settings.request_timeout_s)
        except asyncio.CancelledError:  # the client went away or the server stops: drop the work too
            query.future.cancel()
            raise
        except TimeoutError:
            query.future.cancel()  # a batch not yet started skips it
            self.metrics.rejected.labels("timeout").inc()
            raise Problem(
                503,
                "Timed out",
                f"no answer within {self.settings.request_timeout_s:g} s (queue and inference)",
                headers={"Retry-After": "1"},
            ) from None

    async def _collect_forever(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = await self._collect()
            self.metrics.queue_depth.set(self.queue.qsize())
            batch = [q for q in batch if not q.future.done()]  # timed out while waiting
            if not batch:
                continue
            try:
                answers = await loop.run_in_executor(self.executor, self._infer, batch)
            except Exception as exc:
                for query in batch:
                    if not query.future.done():
                        query.future.set_exception(exc)
                continue
            for query, answer in zip(batch, answers, strict=True):
                if not query.future.done():
                    query.future.set_result(answer)

    async def _collect(self) -> list[Query]:
        batch = [await self.queue.get()]
        deadline = time.perf_counter() + self.settings.max_wait_ms / 1000
        while len(batch) < self.settings.max_batch_size:
            try:
                batch.append(self.queue.get_nowait())
                continue
            except asyncio.QueueEmpty:
                pass
            remaining = deadline - time.perf_counter()
            if remaining <= 0 or self.incoming == 0:
                break
            try:  # short waits: a request that finishes decoding meanwhile is taken at once
                batch.append(await asyncio.wait_for(self.queue.get(), min(remaining, 0.001)))
            except TimeoutError:
                continue
        return batch

    def _infer(self, batch: list[Query]) -> list[Answer]:
        """Runs on the inference thread: one forward for the batch, one search per (index, prior) group."""
        started = time.perf_counter()
        descriptors = self.describer.describe_batch([q.image for q in batch])
        inferred = time.perf_counter()
        hits: list[list[SearchHit]] = [[] for _ in batch]
        groups: dict[int, list[int]] = defaultdict(list)  # queries without a prior, by index: one search each
        for i, q in enumerate(batch):
            if q.allowed is None:
                groups[id(q.index)].append(i)
            else:
                hits[i] = q.index.hits(*q.index.search_near(descriptors[i : i + 1], q.k, q.allowed))[0]
        for members in groups.values():
            first = batch[members[0]]
            k = max(batch[i].k for i in members)
            found = first.index.search(np.ascontiguousarray(descriptors[members]), k)
            for i, result in zip(members, found, strict=True):
                hits[i] = result[: batch[i].k]
        searched = time.perf_counter()
        self.metrics.batch_size.observe(len(batch))
        self.metrics.stage.labels("inference").observe(inferred - started)
        self.metrics.stage.labels("search").observe(searched - inferred)
        timing = {"inference": (inferred - started) * 1000, "search": (searched - inferred) * 1000}
        answers = []
        for i, (q, h) in enumerate(zip(batch, hits, strict=True)):
            queued = (started - q.enqueued) * 1000
            self.metrics.stage.labels("queue").observe(queued / 1000)
            answers.append(Answer(h, {"queue": queued, **timing}, len(batch), descriptors[i].copy()))
        return answers
