"""The geotag table (`geotags.csv`): where each location of a data set is. The one reader of it.

Columns: `id` (the location's folder name, e.g. 0042), `split` (train / test / distractor), `lat`, `lon`
(WGS-84 degrees of the target) and `footprint` (the satellite tile's footprint as a GeoJSON Polygon
geometry, `[lon, lat]` positions). `asa-synth` writes it; `asa-eval --geotags` reads it keyed by label
(`read_geotags`), the index keyed by any string (`read_geotag_table`: an `id` or a `path` column).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.errors import GeotagError

COLUMNS = ("id", "split", "lat", "lon", "footprint")


@dataclass(frozen=True)
class Geotag:
    id: str  # the row's key: a location id, or an image path in a `path`-keyed table
    split: str
    lat: float
    lon: float
    footprint: dict | None

    @property
    def label(self) -> int:
        """The University-1652 label of the location: int(folder name)."""
        return int(self.id)


def read_geotags(path: str | Path) -> dict[int, Geotag]:
    """Geotags keyed by label (the `id` column, an integer folder name). `footprint` and `split` may be
    absent or empty."""
    tags = {}
    for line, tag in _read(Path(path), ("id",)):
        try:
            tags[tag.label] = tag
        except ValueError:
            raise GeotagError(f"{path}:{line}: id {tag.id!r} is not an integer folder name") from None
    return tags


def read_geotag_table(path: str | Path) -> dict[str, Geotag]:
    """Geotags keyed by the `id` column, else the `path` column, as written (any string, spaces stripped):
    the index matches the keys against image paths, file names, stems and folder names."""
    return {tag.id: tag for _, tag in _read(Path(path), ("id", "path"))}


def _read(path: Path, key_columns: tuple[str, ...]) -> Iterator[tuple[int, Geotag]]:
    """(line number, geotag) of each row; the key is the first of `key_columns` the header has."""
    if not path.is_file():
        raise GeotagError(f"geotag table not found: {path}")
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        header = reader.fieldnames or []
        key = next((k for k in key_columns if k in header), None)
        missing = ([] if key else [" or ".join(key_columns)]) + [c for c in ("lat", "lon") if c not in header]
        if key is None or missing:
            raise GeotagError(f"{path}: missing column(s) {missing} (header: {header})")
        for line, row in enumerate(reader, start=2):
            yield line, _parse_row(row, key, f"{path}:{line}")


def _parse_row(row: dict[str, str], key: str, where: str) -> Geotag:
    try:
        lat, lon = float(row["lat"]), float(row["lon"])
        footprint = json.loads(row["footprint"]) if row.get("footprint") else None
    except (TypeError, ValueError) as exc:
        raise GeotagError(f"{where}: {exc}") from exc
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise GeotagError(f"{where}: lat/lon out of range ({lat}, {lon})")
    if footprint is not None and not is_polygon(footprint):
        raise GeotagError(f"{where}: footprint must be a GeoJSON Polygon of [lon, lat] positions")
    return Geotag((row[key] or "").strip(), row.get("split") or "", lat, lon, footprint)


def is_polygon(geometry: object) -> bool:
    """A GeoJSON Polygon whose outer ring is a closed list of >= 4 in-range [lon, lat] positions."""
    if not isinstance(geometry, dict) or geometry.get("type") != "Polygon":
        return False
    rings = geometry.get("coordinates")
    if not isinstance(rings, list) or not rings or not isinstance(rings[0], list) or len(rings[0]) < 4:
        return False
    ring = rings[0]
    try:
        valid = all(-180 <= float(p[0]) <= 180 and -90 <= float(p[1]) <= 90 for p in ring)
    except (TypeError, ValueError, IndexError):
        return False
    return valid and list(ring[0]) == list(ring[-1])


def positions(tags: dict[int, Geotag], labels: np.ndarray) -> np.ndarray:
    """[N, 2] (lat, lon) of each label; a label without a geotag is an error naming it."""
    unknown = sorted({int(x) for x in labels} - set(tags))
    if unknown:
        raise GeotagError(f"no geotag for location(s) {unknown[:10]}{'...' if len(unknown) > 10 else ''}")
    return np.array([(tags[int(x)].lat, tags[int(x)].lon) for x in labels], dtype=np.float64)
