"""One gallery item as the index stores it: where its pixels come from and where on Earth it is.

Every source (image folder + geotag table, GeoTIFF tiles, UAV flight records) produces `GalleryRecord`s;
the build embeds them in order and the store writes one SQLite row per record, whose row id is the FAISS id.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

SourceKind = Literal["images", "geotiff", "flight"]


@dataclass(frozen=True)
class Window:
    """A pixel window of a raster: column and row offset, width and height (rasterio's order)."""

    col_off: int
    row_off: int
    width: int
    height: int


@dataclass(frozen=True)
class GalleryRecord:
    """A gallery item. Positions are WGS-84 degrees; `footprint` is a GeoJSON Polygon geometry with
    `[lon, lat]` positions (RFC 7946). Unknown values are None: an item without a position is kept."""

    # the user-facing id: a location folder name, a file name, or "<raster stem>@s<scale>/r<row>c<col>"
    name: str
    source: SourceKind
    path: str  # absolute path of the image or raster file
    window: Window | None = None  # raster window (geotiff items only)
    lat: float | None = None
    lon: float | None = None
    footprint: dict[str, Any] | None = None
    altitude: float | None = None  # metres (flight records: GPS altitude)
    heading: float | None = None  # degrees clockwise from north
    timestamp: str | None = None  # ISO 8601 capture time
    flight: str | None = None  # flight-record name (the folder)
    extra: dict[str, Any] = field(default_factory=dict)  # anything else a source knows (JSON-serialisable)

    @property
    def has_position(self) -> bool:
        return self.lat is not None and self.lon is not None
