"""Full descriptors kept on disk beside a compressed index, at float16, memory-mapped (`vectors.f16.npy`).

A PQ or SQ index answers from lossy codes: close neighbours of unit descriptors differ by less than PQ's
quantization error (bench_search: IVF-PQ alone tops out at recall@10 0.6-0.7). The store lets a search take
the index's top candidates and re-rank them by exact distance, and gives back any item's descriptor (the
`--near` prior, the flight filter) without a direct map in memory. float16 keeps a 1536-d unit vector's
dot products within about 1e-5 of float32, far below the gaps between neighbours, at half the disk.

Reads gather rows through the page cache (random access: no read-ahead), so a server's resident memory
grows with the rows it touches, not with the gallery; those pages are clean and the kernel can drop them.
"""

from __future__ import annotations

import mmap
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from index.errors import IndexFormatError

VECTORS_FILE = "vectors.f16.npy"
STORE_DTYPE = np.float16
RERANK_BATCH = 8  # queries re-ranked at a time (8 x 128 candidates x 1536-d: 6 MB gathered)
EXACT_CHUNK = 65_536  # rows compared at a time by exact_neighbours (65k x 1536-d float32: 400 MB)


class VectorWriter:
    """Rows appended in id order into a preallocated `.npy` of [count, dim] float16."""

    def __init__(self, path: Path, count: int, dim: int) -> None:
        self.path, self.count = path, count
        self._rows = np.lib.format.open_memmap(path, mode="w+", dtype=STORE_DTYPE, shape=(count, dim))
        self.written = 0

    def append(self, vectors: np.ndarray) -> None:
        end = self.written + len(vectors)
        if end > self.count:
            raise ValueError(f"{self.path}: {end} rows written, the store holds {self.count}")
        self._rows[self.written : end] = vectors
        self.written = end

    def close(self) -> None:
        if self.written != self.count:
            raise ValueError(f"{self.path}: {self.written} of {self.count} rows written")
        self._rows.flush()
        del self._rows


class VectorStore:
    """The stored descriptors of an index, read-only."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self._rows = np.load(path, mmap_mode="r")
        except (OSError, ValueError) as exc:
            raise IndexFormatError(f"{path}: not a readable vector store ({exc})") from exc
        if self._rows.ndim != 2 or self._rows.dtype != STORE_DTYPE:
            raise IndexFormatError(f"{path}: expected a 2-d float16 array, found {self._rows.dtype}")
        _advise_random(self._rows)

    def __len__(self) -> int:
        return self._rows.shape[0]

    @property
    def dim(self) -> int:
        return self._rows.shape[1]

    def rows(self, ids: np.ndarray) -> np.ndarray:
        """float32 [len(ids), dim] (ids need not be sorted; -1 is not allowed)."""
        ids = np.asarray(ids, dtype=np.int64)
        order = np.argsort(ids, kind="stable")  # ascending reads touch each page once
        out = np.empty((len(ids), self.dim), dtype=np.float32)
        out[order] = self._rows[ids[order]]
        return out

    def chunks(self, size: int = EXACT_CHUNK) -> Iterator[tuple[int, np.ndarray]]:
        """(first id, float32 rows) over the whole store."""
        for start in range(0, len(self), size):
            yield start, np.asarray(self._rows[start : start + size], dtype=np.float32)

    def rerank(self, queries: np.ndarray, candidates: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest of each query's candidate ids ([B, R], -1 = none) by exact squared L2, as FAISS
        gives results ([B, k] distances and ids, -1 padded). Queries go RERANK_BATCH at a time, so the
        gathered rows stay small whatever the batch."""
        parts = [
            self._rerank(queries[i : i + RERANK_BATCH], candidates[i : i + RERANK_BATCH], k)
            for i in range(0, len(queries), RERANK_BATCH)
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


def _advise_random(rows: np.memmap) -> None:
    """No read-ahead: a re-rank reads scattered rows, and read-ahead would fill memory with neighbours."""
    base = getattr(rows, "_mmap", None)
    if base is not None and hasattr(base, "madvise"):
        base.madvise(mmap.MADV_RANDOM)
