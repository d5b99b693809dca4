"""Full descriptors kept on disk beside a compressed index, at float16 (`vectors.f16.npy`, a plain `.npy`).

A PQ or SQ index answers from lossy codes: close neighbours of unit descriptors differ by less than PQ's
quantization error (bench_search: IVF-PQ alone tops out at recall@10 0.6-0.7). The store lets a search take
the index's top candidates and re-rank them by exact distance, and gives back any item's descriptor (the
`--near` prior, the flight filter) without a direct map in memory. float16 keeps a 1536-d unit vector's
dot products within about 1e-5 of float32, far below the gaps between neighbours, at half the disk.

Rows are read and written with positional file I/O through the page cache, not through a memory map: a
mapping's faults also map the cached neighbours of every page touched (the kernel's fault-around), so a
server's resident set grew to the whole 3 GB store of a 1M index after 1,000 queries (bench_scale), and a
build's to every page it wrote. Read this way, resident memory holds only the rows of the batch at hand.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from index.errors import IndexFormatError

VECTORS_FILE = "vectors.f16.npy"
STORE_DTYPE = np.float16
RERANK_ROWS = 1024  # candidate rows gathered at a time by a re-rank (1024 x 1536-d float32: 6 MB)
READ_THREADS = 8  # positional reads of one rows() call in flight at once
CONCURRENT_FROM = 32  # rows from which a rows() call reads with threads
EXACT_CHUNK = 65_536  # rows compared at a time by exact_neighbours (65k x 1536-d float32: 400 MB)


@functools.cache
def _reader() -> ThreadPoolExecutor:
    """The process's reading threads, started once (preadv releases the GIL)."""
    return ThreadPoolExecutor(READ_THREADS, thread_name_prefix="vector-store")


def _runs(ids: np.ndarray) -> np.ndarray:
    """The runs of consecutive ids in `ids` (in their order): [n, 3] of (position of the run's first id,
    that id, the run's length)."""
    if not len(ids):
        return np.zeros((0, 3), np.int64)
    starts = np.flatnonzero(np.diff(ids, prepend=ids[0] - 2) != 1)
    return np.stack([starts, ids[starts], np.diff(starts, append=len(ids))], axis=1)


class VectorWriter:
    """Rows appended in id order to a new `.npy` of [count, dim] float16."""

    def __init__(self, path: Path, count: int, dim: int) -> None:
        self.path, self.count = path, count
        self._file = path.open("wb")
        header = {"descr": np.lib.format.dtype_to_descr(np.dtype(STORE_DTYPE)), "fortran_order": False}
        np.lib.format.write_array_header_1_0(self._file, {**header, "shape": (count, dim)})
        self.written = 0

    def append(self, vectors: np.ndarray) -> None:
        end = self.written + len(vectors)
        if end > self.count:
            raise ValueError(f"{self.path}: {end} rows written, the store holds {self.count}")
        self._file.write(np.ascontiguousarray(vectors, dtype=STORE_DTYPE).tobytes())
        self.written = end

    def close(self) -> None:
        self._file.close()
        if self.written != self.count:
            raise ValueError(f"{self.path}: {self.written} of {self.count} rows written")


class VectorStore:
    """The stored descriptors of an index, read-only; safe to read from several threads (positional
    reads share no file offset)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            with path.open("rb") as handle:
                version = np.lib.format.read_magic(handle)
                read_header = {(1, 0): np.lib.format.read_array_header_1_0}.get(
                    version, np.lib.format.read_array_header_2_0
                )
                shape, fortran, dtype = read_header(handle)
                self._offset = handle.tell()
            size = path.stat().st_size
        except (OSError, ValueError) as exc:
            raise IndexFormatError(f"{path}: not a readable vector store ({exc})") from exc
        if len(shape) != 2 or dtype != STORE_DTYPE or fortran:
            raise IndexFormatError(f"{path}: expected a 2-d float16 array, found {dtype} {shape}")
        self._shape = shape
        self._row_bytes = shape[1] * np.dtype(STORE_DTYPE).itemsize
        if size != self._offset + shape[0] * self._row_bytes:
            raise IndexFormatError(
                f"{path}: {size} bytes, a {shape[0]} x {shape[1]} store needs more or fewer"
            )
        self._fd = os.open(path, os.O_RDONLY)

    def __len__(self) -> int:
        return self._shape[0]

    @property
    def dim(self) -> int:
        return self._shape[1]

    def rows(self, ids: np.ndarray) -> np.ndarray:
        """float32 [len(ids), dim] (any order; -1 is not allowed). A run of consecutive ids is one read (a
        flight's states come in runs: the tiles of a window along a raster row); many runs are read by
        READ_THREADS threads at once: a store larger than the page cache answers each from the disk, and
        the disk serves concurrent reads in about the time of one."""
        ids = np.asarray(ids, dtype=np.int64)
        if len(ids) and (ids.min() < 0 or ids.max() >= len(self)):
            raise IndexError(f"{self.path}: ids outside 0..{len(self) - 1}")
        out = np.empty((len(ids), self.dim), dtype=STORE_DTYPE)
        buffer = memoryview(out.reshape(-1).view(np.uint8))
        runs = _runs(ids)  # [n, 3]: (first row in out, first id, count)
        if len(ids) < CONCURRENT_FROM or len(runs) == 1:
            self._read_into(buffer, runs)
        else:
            parts = np.array_split(runs, min(READ_THREADS, len(runs)))
            list(_reader().map(lambda part: self._read_into(buffer, part), parts))
        return out.astype(np.float32)

    def _read_into(self, buffer: memoryview, runs: np.ndarray) -> None:
        size = self._row_bytes
        for row, first, count in runs.tolist():
            os.preadv(self._fd, [buffer[row * size : (row + count) * size]], self._offset + first * size)

    def _block(self, start: int, count: int) -> np.ndarray:
        data = os.pread(self._fd, count * self._row_bytes, self._offset + start * self._row_bytes)
        if len(data) != count * self._row_bytes:
            raise IndexFormatError(f"{self.path}: short read at row {start}")
        return np.frombuffer(data, dtype=STORE_DTYPE).reshape(count, self.dim).astype(np.float32)

    def close(self) -> None:
        os.close(self._fd)

    def chunks(self, size: int = EXACT_CHUNK) -> Iterator[tuple[int, np.ndarray]]:
        """(first id, float32 rows) over the whole store."""
        for start in range(0, len(self), size):
            yield start, self._block(start, min(size, len(self) - start))

    def rerank(self, queries: np.ndarray, candidates: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest of each query's candidate ids ([B, R], -1 = none) by exact squared L2, as FAISS
        gives results ([B, k] distances and ids, -1 padded). Queries go a few at a time, so that about
        RERANK_ROWS rows are gathered at once whatever the batch and the depth."""
        batch = max(1, RERANK_ROWS // max(candidates.shape[1], 1))
        parts = [
            self._rerank(queries[i : i + batch], candidates[i : i + batch], k)
            for i in range(0, len(queries), batch)
        ]
        return np.concatenate([d for d, _ in parts]), np.concatenate([i for _, i in parts])

    def _rerank(self, queries: np.ndarray, candidates: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        batch, depth = candidates.shape
        valid = candidates >= 0
        stored = self.rows(np.where(valid, candidates, 0).ravel()).reshape(batch, depth, self.dim)
        distances = (
            (queries**2).sum(1)[:, None]
            - 2 * np.einsum("bd,brd->br", queries, stored)
            + np.einsum("brd,brd->br", stored, stored)
        ).clip(min=0)
        distances[~valid] = np.inf
        order = np.argsort(distances, axis=1, kind="stable")[:, :k]
        top = np.take_along_axis(distances, order, axis=1)
        ids = np.where(np.isfinite(top), np.take_along_axis(candidates, order, axis=1), -1)
        return top.astype(np.float32), ids


class ExactNeighbours:
    """Each query's k nearest rows by squared L2, accumulated over (first id, rows) chunks: exact search
    over a gallery that is never held in memory at once."""

    def __init__(self, queries: np.ndarray, k: int) -> None:
        self.queries, self.k = np.ascontiguousarray(queries, dtype=np.float32), k
        self._norms = (self.queries**2).sum(1, keepdims=True)
        self._distances = np.full((len(queries), 0), np.inf, dtype=np.float32)
        self._ids = np.zeros((len(queries), 0), dtype=np.int64)

    def add(self, first: int, rows: np.ndarray) -> None:
        d = self._norms - 2 * self.queries @ rows.T + (rows**2).sum(1)[None]
        ids = np.broadcast_to(np.arange(first, first + len(rows)), d.shape)
        d, ids = np.concatenate([self._distances, d], axis=1), np.concatenate([self._ids, ids], axis=1)
        keep = np.argpartition(d, self.k - 1, axis=1)[:, : self.k] if d.shape[1] > self.k else None
        if keep is not None:
            d, ids = np.take_along_axis(d, keep, axis=1), np.take_along_axis(ids, keep, axis=1)
        self._distances, self._ids = d, ids

    @property
    def ids(self) -> np.ndarray:
        """[B, k] ids, nearest first."""
        order = np.argsort(self._distances, axis=1, kind="stable")
        return np.take_along_axis(self._ids, order, axis=1)


def exact_neighbours(chunks: Iterable[tuple[int, np.ndarray]], queries: np.ndarray, k: int) -> np.ndarray:
    """`ExactNeighbours` over all of `chunks` at once."""
    search = ExactNeighbours(queries, k)
    for first, rows in chunks:
        search.add(first, rows)
    return search.ids
