"""`GalleryIndex`: an index directory opened, validated and searched (the service's and the CLI's view)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import faiss
import numpy as np

from index.errors import IndexConfigError, IndexFormatError
from index.faiss_index import enable_reconstruction, search_index, widest_search_params
from index.local_features import LocalFeatureStore, open_feature_sets
from index.records import GalleryRecord
from index.store import FAISS_FILE, SQLITE_FILE, GalleryTable, Manifest, read_manifest
from index.vectors import VECTORS_FILE, VectorStore

NEAR_EXACT_LIMIT = 20_000  # allowed ids compared exactly (20k x 1536-d floats = 123 MB at most)


@dataclass(frozen=True)
class SearchHit:
    rank: int  # 1-based
    id: int
    distance: float  # squared L2 between unit descriptors (what FAISS returns)
    record: GalleryRecord

    @property
    def score(self) -> float:
        """Cosine similarity: 1 - d/2 for unit vectors; higher is better."""
        return 1.0 - self.distance / 2.0


@dataclass(frozen=True)
class Near:
    """A search prior: only gallery items within radius_m of (lat, lon)."""

    lat: float
    lon: float
    radius_m: float

    def __post_init__(self) -> None:
        if not (-90 <= self.lat <= 90 and -180 <= self.lon <= 180):
            raise IndexConfigError(f"near: lat/lon out of range ({self.lat}, {self.lon})")
        if not self.radius_m > 0:
            raise IndexConfigError(f"near: radius_m must be > 0, got {self.radius_m}")


class GalleryIndex:
    def __init__(
        self,
        path: Path,
        manifest: Manifest,
        index: faiss.Index,
        table: GalleryTable,
        local_features: dict[str, LocalFeatureStore] | None = None,
        store: VectorStore | None = None,
    ) -> None:
        self.path, self.manifest, self.index, self.table = path, manifest, index, table
        self.store = store  # full descriptors of a compressed index (`index.vectors`)
        self.local_features = local_features or {}  # by matcher name (`index.local_features`)

    @classmethod
    def open(cls, path: str | Path, checkpoint_sha256: str | None = None, mmap: bool = True) -> GalleryIndex:
        """Open and cross-check manifest, FAISS index and SQLite table; IndexFormatError names a mismatch.

        `mmap`: map the stored vectors and inverted lists from the file instead of copying them into memory:
        opening costs no full read, and worker processes share one copy through the page cache. The mapped
        index must never be added to (FAISS refuses for flat storage, and an add to mapped IVF lists can abort
        the process from inside its OpenMP loop): `merge` opens its shards with mmap=False.
        """
        path = Path(path)
        if not path.is_dir():
            raise IndexFormatError(f"index directory not found: {path}")
        manifest = read_manifest(path)
        index = _read_faiss(path / FAISS_FILE, mmap)
        if not (path / SQLITE_FILE).is_file():
            raise IndexFormatError(f"{path}: missing {SQLITE_FILE}")
        table, store = GalleryTable(path / SQLITE_FILE), None
        try:
            store = _open_store(path, manifest)
            _check_consistent(path, manifest, index, table, checkpoint_sha256, store)
            local_features = open_feature_sets(path, manifest.local_features)
        except IndexFormatError:
            table.close()
            if store is not None:
                store.close()
            raise
        if store is None:
            enable_reconstruction(index)  # a direct map: 8 bytes a vector, not needed beside a store
        return cls(path, manifest, index, table, local_features, store)

    @property
    def dim(self) -> int:
        return self.manifest.dim

    def __len__(self) -> int:
        return self.manifest.count

    def search(
        self, descriptors: np.ndarray, k: int, near: Near | None = None, params: dict[str, int] | None = None
    ) -> list[list[SearchHit]]:
        """Ranked hits for each query descriptor ([B, dim] or [dim]).

        `near` restricts the search to items within the radius (R*Tree candidates, then `search_near`); a
        query may then get fewer than k hits. `params` override the manifest's search parameters for this
        call only. Safe to call from several threads at once.
        """
        queries = np.ascontiguousarray(np.atleast_2d(descriptors), dtype=np.float32)
        if queries.shape[1] != self.dim:
            raise IndexConfigError(f"descriptor dimension {queries.shape[1]} != index dimension {self.dim}")
        if k < 1:
            raise IndexConfigError(f"k must be >= 1, got {k}")
        if near is None:
            distances, ids = self._search_all(queries, min(k, len(self)), params or {})
        else:
            distances, ids = self.search_near(
                queries, k, self.table.ids_near(near.lat, near.lon, near.radius_m)
            )
        return self.hits(distances, ids)

    def _search_all(
        self, queries: np.ndarray, k: int, params: dict[str, int]
    ) -> tuple[np.ndarray, np.ndarray]:
        if k == 0:
            return np.zeros((len(queries), 0), np.float32), np.zeros((len(queries), 0), np.int64)
        return search_index(self.index, queries, k, {**self.manifest.search_params, **params}, self.store)

    def vectors(self, ids: np.ndarray) -> np.ndarray:
        """float32 descriptors of gallery ids: exact from the index or, for a compressed one, from its
        vector store (float16)."""
        ids = np.asarray(ids, dtype=np.int64)
        if self.store is not None:
            return self.store.rows(ids)
        return np.ascontiguousarray(self.index.reconstruct_batch(ids), dtype=np.float32)

    def search_near(self, queries: np.ndarray, k: int, allowed: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """Search only the `allowed` ids. Up to NEAR_EXACT_LIMIT of them are compared exactly with their
        stored vectors (an IVF or HNSW search with a selector would miss allowed items outside the probed
        lists or graph neighbourhood); beyond, a FAISS IDSelector search with the widest search parameters."""
        allowed_ids = np.asarray(allowed, dtype=np.int64)
        k = min(k, len(allowed_ids))
        if k == 0:
            return self._search_all(queries, 0, {})
        if len(allowed_ids) <= NEAR_EXACT_LIMIT:
            stored = self.vectors(allowed_ids)
            distances = (
                (queries**2).sum(1, keepdims=True) - 2 * queries @ stored.T + (stored**2).sum(1)[None]
            ).clip(min=0)
            order = np.argsort(distances, axis=1, kind="stable")[:, :k]
            return np.take_along_axis(distances, order, axis=1), allowed_ids[order]
        selector = faiss.IDSelectorBatch(allowed_ids)
        params = {**widest_search_params(self.index, k), **self._rerank_params()}
        return search_index(self.index, queries, k, params, self.store, selector)

    def _rerank_params(self) -> dict[str, int]:
        depth = self.manifest.search_params.get("rerank")
        return {"rerank": depth} if depth else {}

    def hits(self, distances: np.ndarray, ids: np.ndarray) -> list[list[SearchHit]]:
        """FAISS-style results ([B, k] distances and ids, -1 = none) as ranked hits with their records."""
        records = self.table.records(sorted({int(i) for i in ids.ravel() if i >= 0}))
        return [
            [
                SearchHit(rank, int(i), float(d), records[int(i)])
                for rank, (d, i) in enumerate(
                    ((d, i) for d, i in zip(row_d, row_i, strict=True) if i >= 0), 1
                )
            ]
            for row_d, row_i in zip(distances, ids, strict=True)
        ]

    def close(self) -> None:
        self.table.close()
        if self.store is not None:
            self.store.close()


def _read_faiss(path: Path, mmap: bool) -> faiss.Index:
    if not path.is_file():
        raise IndexFormatError(f"{path.parent}: missing {path.name}")
    try:  # IO_FLAG_MMAP_IFC: flat codes (Flat, HNSW storage) and IVF lists are views of the mapped file
        return faiss.read_index(str(path), faiss.IO_FLAG_MMAP_IFC if mmap else 0)
    except RuntimeError as exc:
        raise IndexFormatError(f"{path}: not a readable FAISS index") from exc


def _open_store(path: Path, manifest: Manifest) -> VectorStore | None:
    if not manifest.vector_store:
        return None
    if not (path / VECTORS_FILE).is_file():
        raise IndexFormatError(f"{path}: missing {VECTORS_FILE} (the manifest names a vector store)")
    return VectorStore(path / VECTORS_FILE)


def _check_consistent(
    path: Path,
    manifest: Manifest,
    index: faiss.Index,
    table: GalleryTable,
    checkpoint_sha256: str | None,
    store: VectorStore | None,
) -> None:
    problems = []
    if store is not None and (len(store), store.dim) != (manifest.count, manifest.dim):
        problems.append(
            f"{VECTORS_FILE} holds {len(store)} x {store.dim}, manifest has {manifest.count} x {manifest.dim}"
        )
    if index.d != manifest.dim:
        problems.append(f"FAISS dimension {index.d} != manifest dim {manifest.dim}")
    if index.ntotal != manifest.count:
        problems.append(f"FAISS holds {index.ntotal} vectors, manifest count is {manifest.count}")
    rows = table.count()
    if rows != manifest.count:
        problems.append(f"{SQLITE_FILE} has {rows} rows, manifest count is {manifest.count}")
    low, high = table.id_range()
    if rows and (low, high) != (0, rows - 1):
        problems.append(f"{SQLITE_FILE} ids span {low}..{high}, expected 0..{rows - 1}")
    for entry in manifest.local_features:
        if entry.count != manifest.count:
            problems.append(
                f"local features {entry.name!r} cover {entry.count} items, manifest count is {manifest.count}"
            )
    if checkpoint_sha256 is not None and checkpoint_sha256 != manifest.checkpoint_sha256:
        problems.append(
            f"built with checkpoint {manifest.checkpoint_sha256[:12]}…, "
            f"not the loaded {checkpoint_sha256[:12]}…"
        )
    if problems:
        raise IndexFormatError(f"{path}: " + "; ".join(problems))
