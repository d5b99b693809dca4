"""`GalleryIndex`: an index directory opened, validated and searched (the service's and the CLI's view)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import faiss
import numpy as np

from index.faiss_index import IndexConfigError, search_parameters
from index.records import GalleryRecord
from index.store import FAISS_FILE, SQLITE_FILE, GalleryTable, IndexFormatError, Manifest, read_manifest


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
    def __init__(self, path: Path, manifest: Manifest, index: faiss.Index, table: GalleryTable) -> None:
        self.path, self.manifest, self.index, self.table = path, manifest, index, table

    @classmethod
    def open(cls, path: str | Path, checkpoint_sha256: str | None = None) -> GalleryIndex:
        """Open and cross-check manifest, FAISS index and SQLite table; IndexFormatError names a mismatch."""
        path = Path(path)
        if not path.is_dir():
            raise IndexFormatError(f"index directory not found: {path}")
        manifest = read_manifest(path)
        index = _read_faiss(path / FAISS_FILE)
        if not (path / SQLITE_FILE).is_file():
            raise IndexFormatError(f"{path}: missing {SQLITE_FILE}")
        table = GalleryTable(path / SQLITE_FILE)
        try:
            _check_consistent(path, manifest, index, table, checkpoint_sha256)
        except IndexFormatError:
            table.close()
            raise
        return cls(path, manifest, index, table)

    @property
    def dim(self) -> int:
        return self.manifest.dim

    def __len__(self) -> int:
        return self.manifest.count

    def search(
        self, descriptors: np.ndarray, k: int, near: Near | None = None, params: dict[str, int] | None = None
    ) -> list[list[SearchHit]]:
        """Ranked hits for each query descriptor ([B, dim] or [dim]).

        `near` restricts the search to items within the radius (R*Tree candidates -> FAISS IDSelector); a
        query may then get fewer than k hits. `params` override the manifest's search parameters for this
        call only. Safe to call from several threads at once.
        """
        queries = np.ascontiguousarray(np.atleast_2d(descriptors), dtype=np.float32)
        if queries.shape[1] != self.dim:
            raise IndexConfigError(f"descriptor dimension {queries.shape[1]} != index dimension {self.dim}")
        if k < 1:
            raise IndexConfigError(f"k must be >= 1, got {k}")
        selector, allowed = None, None
        if near is not None:
            allowed = np.asarray(self.table.ids_near(near.lat, near.lon, near.radius_m), dtype=np.int64)
            if len(allowed) == 0:
                return [[] for _ in queries]
            selector = faiss.IDSelectorBatch(allowed)
        k = min(k, len(self) if allowed is None else len(allowed))
        call_params = search_parameters(
            self.index, {**self.manifest.search_params, **(params or {})}, selector
        )
        distances, ids = self.index.search(queries, k, params=call_params)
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


def _read_faiss(path: Path) -> faiss.Index:
    if not path.is_file():
        raise IndexFormatError(f"{path.parent}: missing {path.name}")
    try:
        return faiss.read_index(str(path))
    except RuntimeError as exc:
        raise IndexFormatError(f"{path}: not a readable FAISS index") from exc


def _check_consistent(
    path: Path, manifest: Manifest, index: faiss.Index, table: GalleryTable, checkpoint_sha256: str | None
) -> None:
    problems = []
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
    if checkpoint_sha256 is not None and checkpoint_sha256 != manifest.checkpoint_sha256:
        problems.append(
            f"built with checkpoint {manifest.checkpoint_sha256[:12]}…, "
            f"not the loaded {checkpoint_sha256[:12]}…"
        )
    if problems:
        raise IndexFormatError(f"{path}: " + "; ".join(problems))
