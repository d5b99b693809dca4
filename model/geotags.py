"""The geotag table (`geotags.csv`): where each location of a data set is.

Columns: `id` (the location's folder name, e.g. 0042), `split` (train / test / distractor), `lat`, `lon`
(WGS-84 degrees of the target) and `footprint` (the satellite tile's footprint as a GeoJSON Polygon
geometry, `[lon, lat]` positions). `asa-synth` writes it; `asa-eval --geotags` and the index read it.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

COLUMNS = ("id", "split", "lat", "lon", "footprint")


class GeotagError(ValueError):
    """A geotag table that cannot be read; the message names the file, row and problem."""


@dataclass(frozen=True)
class Geotag:
    id: str
    split: str
    lat: float
    lon: float
    footprint: dict | None

    @property
    def label(self) -> int:
        """The University-1652 label of the location: int(folder name)."""
        return int(self.id)


def read_geotags(path: str | Path) -> dict[int, Geotag]:
    """Geotags keyed by label. `footprint` and `split` may be absent or empty."""
    path = Path(path)
    if not path.is_file():
        raise GeotagError(f"geotag table not found: {path}")
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        missing = {"id", "lat", "lon"} - set(reader.fieldnames or ())
        if missing:
            raise GeotagError(f"{path}: missing column(s) {sorted(missing)} (header: {reader.fieldnames})")
        tags = {}
        for line, row in enumerate(reader, start=2):
            tag = _parse_row(row, path, line)
            tags[tag.label] = tag
    return tags


def _parse_row(row: dict[str, str], path: Path, line: int) -> Geotag:
    try:
        lat, lon = float(row["lat"]), float(row["lon"])
        footprint = json.loads(row["footprint"]) if row.get("footprint") else None
        int(row["id"])
    except (TypeError, ValueError) as exc:
        raise GeotagError(f"{path}:{line}: {exc}") from exc
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise GeotagError(f"{path}:{line}: lat/lon out of range ({lat}, {lon})")
    return Geotag(row["id"], row.get("split") or "", lat, lon, footprint)


def positions(tags: dict[int, Geotag], labels: np.ndarray) -> np.ndarray:
    """[N, 2] (lat, lon) of each label; a label without a geotag is an error naming it."""
    unknown = sorted({int(x) for x in labels} - set(tags))
    if unknown:
        raise GeotagError(f"no geotag for location(s) {unknown[:10]}{'...' if len(unknown) > 10 else ''}")
    return np.array([(tags[int(x)].lat, tags[int(x)].lon) for x in labels], dtype=np.float64)
