"""The on-disk index directory: `manifest.json`, `index.faiss` and `gallery.sqlite`.

Row ids of `gallery.sqlite` are the FAISS ids: row i holds the metadata of the i-th vector added, so the
FAISS index needs no id map and a merge only has to offset ids. Positions live in an R*Tree (bounding box of
the footprint, or the point itself) so that "items near (lat, lon)" is an index lookup, not a scan.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sqlite3
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict

from index.errors import IndexFormatError
from index.local_features import FEATURES_DIR, FeatureSet
from index.records import GalleryRecord, Window

FORMAT = "asa-geoloc-index"
FORMAT_VERSION = 1
MANIFEST_FILE = "manifest.json"
FAISS_FILE = "index.faiss"
SQLITE_FILE = "gallery.sqlite"
TRAINED_FILE = "trained.faiss"  # the empty trained index (IVF/PQ only): what shards must share to merge
EARTH_RADIUS_M = 6_371_008.8  # mean Earth radius (IUGG)
MAX_VARIABLES = 30_000  # ids bound in one SQLite query


class Recall(BaseModel):
    """Recall of an approximate index against exact search, measured at build time."""

    model_config = ConfigDict(extra="forbid")
    at_1: float
    at_10: float
    queries: int
    method: str


class Manifest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    format: str = FORMAT
    format_version: int = FORMAT_VERSION
    view: str
    checkpoint_sha256: str
    model: dict[str, Any]  # the checkpoint's ModelConfig
    flip: bool
    dim: int
    metric: str = "L2"
    factory: str
    search_params: dict[str, int]
    count: int
    trained_sha256: str | None = None
    train_vectors: int | None = None  # gallery vectors the trained types learnt their quantizer from
    recall: Recall | None = None
    vector_store: bool = False  # `index.vectors`: float16 descriptors to re-rank with (compressed types)
    built_at: str
    build_seconds: float
    sources: list[str]
    local_features: list[FeatureSet] = []  # the matchers' features of the items (`index.local_features`)


def write_manifest(directory: Path, manifest: Manifest, started: float) -> Manifest:
    """Write the manifest (the last file of a new index), stamped with the end time and the seconds since
    `started` (a time.perf_counter value); returns the stamped manifest."""
    manifest = manifest.model_copy(
        update={
            "built_at": datetime.now(UTC).isoformat(timespec="seconds"),
            "build_seconds": round(time.perf_counter() - started, 3),
        }
    )
    (directory / MANIFEST_FILE).write_text(manifest.model_dump_json(indent=2) + "\n")
    return manifest


def add_feature_set(directory: Path, entry: FeatureSet) -> Manifest:
    """Name a feature set just written under `directory` in its manifest (replacing one of that name);
    the manifest is replaced in one rename, so a reader sees it before or after, never half written."""
    manifest = read_manifest(directory)
    kept = [e for e in manifest.local_features if e.name != entry.name]
    manifest = replace_manifest(directory, manifest.model_copy(update={"local_features": [*kept, entry]}))
    # Sets the manifest no longer names (replaced, or left by a run stopped before this step) are deleted;
    # a server still reading one keeps its mapped files until it reloads.
    named = {directory / e.directory for e in manifest.local_features}
    for child in (directory / FEATURES_DIR).iterdir():
        if child.is_dir() and not child.name.startswith(".") and child not in named:
            shutil.rmtree(child, ignore_errors=True)
    return manifest


def replace_manifest(directory: Path, manifest: Manifest) -> Manifest:
    """Replace a published index's manifest in one rename (a reader sees it before or after, never half
    written); its build stamp is kept."""
    temporary = directory / f".{MANIFEST_FILE}.tmp"
    temporary.write_text(manifest.model_dump_json(indent=2) + "\n")
    os.replace(temporary, directory / MANIFEST_FILE)
    return manifest


def read_manifest(directory: Path) -> Manifest:
    path = directory / MANIFEST_FILE
    if not path.is_file():
        raise IndexFormatError(f"{directory}: not an index directory (no {MANIFEST_FILE})")
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise IndexFormatError(f"{path}: unreadable manifest ({exc})") from exc
    if raw.get("format") != FORMAT:
        raise IndexFormatError(f"{path}: not an asa-geoloc index manifest (format {raw.get('format')!r})")
    if raw.get("format_version") != FORMAT_VERSION:
        raise IndexFormatError(
            f"{path}: index format version {raw.get('format_version')!r}, this code reads {FORMAT_VERSION}"
        )
    try:
        return Manifest.model_validate(raw)
    except ValueError as exc:
        raise IndexFormatError(f"{path}: invalid manifest: {exc}") from exc


# --- gallery.sqlite ----------------------------------------------------------------------------------------

_SCHEMA = """
CREATE TABLE items (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL,
    source TEXT NOT NULL,
    path TEXT NOT NULL,
    window TEXT,
    lat REAL,
    lon REAL,
    footprint TEXT,
    altitude REAL,
    heading REAL,
    timestamp TEXT,
    flight TEXT,
    extra TEXT NOT NULL
);
CREATE INDEX items_name ON items(name);
CREATE VIRTUAL TABLE items_rtree USING rtree(id, min_lon, max_lon, min_lat, max_lat);
"""

_COLUMNS = (
    "id",
    "name",
    "source",
    "path",
    "window",
    "lat",
    "lon",
    "footprint",
    "altitude",
    "heading",
    "timestamp",
    "flight",
    "extra",
)


def _bbox(record: GalleryRecord) -> tuple[float, float, float, float] | None:
    """(min_lon, max_lon, min_lat, max_lat) of the footprint, else of the point; None without a position."""
    if record.footprint:
        ring = record.footprint["coordinates"][0]
        lons, lats = [p[0] for p in ring], [p[1] for p in ring]
        return min(lons), max(lons), min(lats), max(lats)
    if record.has_position:
        return record.lon, record.lon, record.lat, record.lat
    return None


def _row(row_id: int, r: GalleryRecord) -> tuple:
    window = json.dumps(asdict(r.window)) if r.window else None
    footprint = json.dumps(r.footprint, separators=(",", ":")) if r.footprint else None
    return (
        row_id,
        r.name,
        r.source,
        r.path,
        window,
        r.lat,
        r.lon,
        footprint,
        r.altitude,
        r.heading,
        r.timestamp,
        r.flight,
        json.dumps(r.extra, separators=(",", ":")),
    )


def write_gallery(path: Path, records: Iterable[GalleryRecord], first_id: int = 0) -> int:
    """Create `gallery.sqlite` with rows first_id, first_id + 1, ...; returns the number of rows."""
    connection = sqlite3.connect(path)
    try:
        connection.execute("PRAGMA journal_mode=OFF")  # a new file: a failed write leaves it unpublished
        connection.executescript(_SCHEMA)
        count = append_gallery(connection, records, first_id)
        connection.commit()
    finally:
        connection.close()
    return count


def append_gallery(
    connection: sqlite3.Connection, records: Iterable[GalleryRecord], first_id: int, chunk: int = 10_000
) -> int:
    """Insert `records` as rows first_id, first_id + 1, ... in chunks (a gallery of millions is streamed,
    never held); returns the number of rows."""
    count = 0
    rows, boxes = [], []
    for count, record in enumerate(records, start=1):
        row_id = first_id + count - 1
        rows.append(_row(row_id, record))
        box = _bbox(record)
        if box is not None:
            boxes.append((row_id, *box))
        if len(rows) == chunk:
            _insert(connection, rows, boxes)
            rows, boxes = [], []
    _insert(connection, rows, boxes)
    return count


def _insert(connection: sqlite3.Connection, rows: list[tuple], boxes: list[tuple]) -> None:
    connection.executemany(f"INSERT INTO items VALUES ({', '.join('?' * len(_COLUMNS))})", rows)
    connection.executemany("INSERT INTO items_rtree VALUES (?, ?, ?, ?, ?)", boxes)


def record_from_row(row: sqlite3.Row | Sequence) -> tuple[int, GalleryRecord]:
    values = dict(zip(_COLUMNS, row, strict=True))
    window = Window(**json.loads(values["window"])) if values["window"] else None
    record = GalleryRecord(
        name=values["name"],
        source=values["source"],
        path=values["path"],
        window=window,
        lat=values["lat"],
        lon=values["lon"],
        footprint=json.loads(values["footprint"]) if values["footprint"] else None,
        altitude=values["altitude"],
        heading=values["heading"],
        timestamp=values["timestamp"],
        flight=values["flight"],
        extra=json.loads(values["extra"]),
    )
    return values["id"], record


class GalleryTable:
    """Read access to `gallery.sqlite` through one connection opened at once, so that a reader keeps the
    file it opened even if the index directory is replaced meanwhile. A lock serialises use across threads
    (queries are short)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        uri = f"{path.resolve().as_uri()}?mode=ro"  # read-only; as_uri escapes odd characters
        try:
            self._db = sqlite3.connect(uri, uri=True, check_same_thread=False)
            self._db.execute("SELECT 1 FROM items LIMIT 1")
        except sqlite3.DatabaseError as exc:
            raise IndexFormatError(f"{path}: not a readable gallery table ({exc})") from exc
        self._lock = threading.Lock()

    def _query(self, sql: str, parameters: Sequence = ()) -> list[tuple]:
        with self._lock:
            return self._db.execute(sql, parameters).fetchall()

    def count(self) -> int:
        return self._query("SELECT COUNT(*) FROM items")[0][0]

    def id_range(self) -> tuple[int | None, int | None]:
        return self._query("SELECT MIN(id), MAX(id) FROM items")[0]

    def records(self, ids: Sequence[int]) -> dict[int, GalleryRecord]:
        ids = [int(i) for i in ids if 0 <= int(i) < 2**63]  # SQLite integers are 64-bit
        if not ids:
            return {}
        found = {}
        for start in range(0, len(ids), MAX_VARIABLES):  # SQLite binds at most 32,766 by default
            chunk = ids[start : start + MAX_VARIABLES]
            placeholders = ", ".join("?" * len(chunk))
            rows = self._query(f"SELECT {', '.join(_COLUMNS)} FROM items WHERE id IN ({placeholders})", chunk)
            found.update(record_from_row(row) for row in rows)
        return found

    def positions(self, ids: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """(sorted ids, [n, 2] lat, lon) of those of `ids` that have a position: what a flight's states
        need of their records, without decoding the rest (footprints, windows)."""
        ids = sorted({int(i) for i in ids if 0 <= int(i) < 2**63})
        rows: list[tuple] = []
        for start in range(0, len(ids), MAX_VARIABLES):
            chunk = ids[start : start + MAX_VARIABLES]
            placeholders = ", ".join("?" * len(chunk))
            rows += self._query(
                f"SELECT id, lat, lon FROM items WHERE id IN ({placeholders}) AND lat IS NOT NULL "
                "AND lon IS NOT NULL ORDER BY id",
                chunk,
            )
        table = np.asarray(rows, dtype=np.float64).reshape(-1, 3)
        return table[:, 0].astype(np.int64), table[:, 1:]

    def all_positions(self, chunk: int = 250_000) -> tuple[np.ndarray, np.ndarray]:
        """(ids, [n, 2] lat, lon) of every item with a position, in id order, read in chunks (what a large
        gallery's live tracks hold in memory: `locate.places`)."""
        ids, latlon, next_id = [], [], 0
        while rows := self._query(
            "SELECT id, lat, lon FROM items WHERE id >= ? AND lat IS NOT NULL AND lon IS NOT NULL "
            "ORDER BY id LIMIT ?",
            (next_id, chunk),
        ):
            table = np.asarray(rows, dtype=np.float64)
            ids.append(table[:, 0].astype(np.int64))
            latlon.append(table[:, 1:])
            next_id = rows[-1][0] + 1
        if not ids:
            return np.zeros(0, np.int64), np.zeros((0, 2))
        return np.concatenate(ids), np.concatenate(latlon)

    def all_records(self, chunk: int = 10_000) -> Iterator[GalleryRecord]:
        """Every record in id order, read in chunks (the lock is never held between them)."""
        next_id = 0
        while rows := self._query(
            f"SELECT {', '.join(_COLUMNS)} FROM items WHERE id >= ? ORDER BY id LIMIT ?", (next_id, chunk)
        ):
            for row in rows:
                yield record_from_row(row)[1]
            next_id = rows[-1][0] + 1

    def bounds(self) -> tuple[float, float, float, float] | None:
        """[west, south, east, north] of all footprints and positions (the R*Tree's extent); None if empty."""
        row = self._query("SELECT MIN(min_lon), MIN(min_lat), MAX(max_lon), MAX(max_lat) FROM items_rtree")[0]
        return None if row[0] is None else tuple(row)

    def ids_in_box(self, west: float, south: float, east: float, north: float, limit: int) -> list[int]:
        """Up to `limit` ids whose footprint (or position) box meets [west, east] x [south, north] (degrees,
        west <= east: a box across the antimeridian is two calls), the smallest ids first."""
        rows = self._query(
            "SELECT id FROM items_rtree WHERE max_lon >= ? AND min_lon <= ? "
            "AND max_lat >= ? AND min_lat <= ? ORDER BY id LIMIT ?",
            (west, east, south, north, limit),
        )
        return [int(r[0]) for r in rows]

    def ids_near(self, lat: float, lon: float, radius_m: float) -> list[int]:
        """Ids whose footprint (or position) comes within radius_m of (lat, lon).

        The R*Tree gives candidates whose bounding box meets the circle's bounding box (split in two where
        it crosses the antimeridian, every longitude where it holds a pole); the exact test is the
        great-circle distance from the point to the nearest point of each box (vectorised).
        """
        rows = []
        for box in circle_boxes(lat, lon, radius_m):
            rows += self._query(_RTREE_SELECT, box)
        return _within(lat, lon, radius_m, np.asarray(rows, dtype=np.float64).reshape(-1, 5)).tolist()

    def close(self) -> None:
        with self._lock:  # after a query another thread is running (a reload closes a replaced index)
            self._db.close()


def circle_boxes(lat: float, lon: float, radius_m: float) -> list[tuple[float, float, float, float]]:
    """(min_lon, max_lon, min_lat, max_lat) boxes, within [-180, 180] x [-90, 90], that together cover
    the spherical cap of radius_m around (lat, lon)."""
    angle = radius_m / EARTH_RADIUS_M
    dlat = math.degrees(angle)
    south, north = lat - dlat, lat + dlat
    if north >= 90 or south <= -90 or angle >= math.pi / 2:  # the cap holds a pole: every longitude
        return [(-180.0, 180.0, max(south, -90.0), min(north, 90.0))]
    # the cap's widest longitude half-width (at the tangent point, not at lat itself)
    dlon = math.degrees(math.asin(min(1.0, math.sin(angle) / math.cos(math.radians(lat)))))
    west, east = lon - dlon, lon + dlon
    if west < -180:
        return [(west + 360, 180.0, south, north), (-180.0, east, south, north)]
    if east > 180:
        return [(west, 180.0, south, north), (-180.0, east - 360, south, north)]
    return [(west, east, south, north)]


_RTREE_SELECT = (
    "SELECT id, min_lon, max_lon, min_lat, max_lat FROM items_rtree "
    "WHERE max_lon >= ? AND min_lon <= ? AND max_lat >= ? AND min_lat <= ?"
)


def _within(lat: float, lon: float, radius_m: float, boxes: np.ndarray) -> np.ndarray:
    """Sorted unique ids of the R*Tree rows [n, 5] (id, min_lon, max_lon, min_lat, max_lat) whose box
    comes within radius_m of (lat, lon)."""
    nearest_lon = _nearest_longitude(lon, boxes[:, 1], boxes[:, 2])
    nearest_lat = np.clip(lat, boxes[:, 3], boxes[:, 4])
    inside = haversine_m(lat, lon, nearest_lat, nearest_lon) <= radius_m
    return np.unique(boxes[inside, 0].astype(np.int64))


def _nearest_longitude(lon: float, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The longitude in each box [lo, hi] nearest to lon, measured around the circle (mod 360)."""
    inside = np.mod(lon - lo, 360.0) <= hi - lo

    def gap(edge: np.ndarray) -> np.ndarray:
        return np.abs(np.mod(lon - edge + 180.0, 360.0) - 180.0)

    return np.where(inside, lon, np.where(gap(lo) <= gap(hi), lo, hi))


def haversine_m(
    lat1: float, lon1: float, lat2: float | np.ndarray, lon2: float | np.ndarray
) -> float | np.ndarray:
    """Great-circle distance in metres on the mean-radius sphere (enough for a search radius)."""
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dp, dl = p2 - p1, np.radians(np.asarray(lon2) - lon1)
    a = np.sin(dp / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    distance = 2 * EARTH_RADIUS_M * np.arcsin(np.minimum(1.0, np.sqrt(a)))
    return float(distance) if np.ndim(distance) == 0 else distance
