"""The world's local metric frame and the WGS-84 geotags derived from it.

Worlds are built in (east, north) metres around an origin; a transverse Mercator projection centred on
that origin (scale 1 on its meridian) maps them to WGS-84, so distances in the frame are ground metres to
better than 1e-6 over a few kilometres and a tile's geotag is exact.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from pyproj import Transformer

WGS84 = "EPSG:4326"


@lru_cache(maxsize=16)
def transformer(source: str, target: str) -> Transformer:
    """A cached ``always_xy`` transformer (x = east/lon, y = north/lat)."""
    return Transformer.from_crs(source, target, always_xy=True)


@dataclass(frozen=True)
class LocalFrame:
    """East/north metres around (``lat0``, ``lon0``)."""

    lat0: float
    lon0: float

    @property
    def proj4(self) -> str:
        return (
            f"+proj=tmerc +lat_0={self.lat0!r} +lon_0={self.lon0!r} +k=1 +x_0=0 +y_0=0 "
            "+datum=WGS84 +units=m +no_defs"
        )

    def to_lonlat(self, east: np.ndarray, north: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lon, lat = transformer(self.proj4, WGS84).transform(np.asarray(east), np.asarray(north))
        return np.asarray(lon, dtype=np.float64), np.asarray(lat, dtype=np.float64)

    def from_crs(self, crs: str, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points of another CRS (``x``, ``y`` in its always_xy order) in this frame."""
        east, north = transformer(crs, self.proj4).transform(np.asarray(x), np.asarray(y))
        return np.asarray(east, dtype=np.float64), np.asarray(north, dtype=np.float64)

    def to_crs(self, crs: str, east: np.ndarray, north: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x, y = transformer(self.proj4, crs).transform(np.asarray(east), np.asarray(north))
        return np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)


def tile_corners(east: float, north: float, half: float) -> np.ndarray:
    """SW, SE, NE, NW, SW: the closed, counter-clockwise ring of a north-up square tile."""
    dx = np.array([-1.0, 1.0, 1.0, -1.0, -1.0]) * half
    dy = np.array([-1.0, -1.0, 1.0, 1.0, -1.0]) * half
    return np.stack([east + dx, north + dy], axis=1)


def footprint_geojson(frame: LocalFrame, east: float, north: float, half: float) -> str:
    """The tile footprint as a compact RFC 7946 Polygon geometry ([lon, lat], 8 decimals)."""
    ring = tile_corners(east, north, half)
    lon, lat = frame.to_lonlat(ring[:, 0], ring[:, 1])
    positions = [[round(float(x), 8), round(float(y), 8)] for x, y in zip(lon, lat, strict=True)]
    positions[-1] = positions[0]  # closed exactly, whatever the rounding
    return json.dumps({"type": "Polygon", "coordinates": [positions]}, separators=(",", ":"))
