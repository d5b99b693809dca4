"""Orthomosaics (GeoTIFF or any raster GDAL reads) cut into square ground tiles for the gallery.

Rules:
- Grid: for each scale s, tiles are `tile_size_m * s` ground metres square and start every `stride_m * s`
  metres from the raster's first pixel (row 0, column 0). Sizes and offsets are rounded to whole pixels
  (each offset is rounded on its own, so rounding never accumulates). A tile that would extend past the
  last column or row is dropped: up to one stride at the right and bottom edges is not covered.
- Ground metres are the projected CRS's units times its unit factor (feet CRSs work); the map projection's
  scale error (UTM: 0.1 % at most) is ignored. Rasters in a geographic CRS (degrees) are refused: warp them.
- Rotated or sheared transforms: a pixel's ground size is the length of the transform's column vector
  `hypot(a, d)` and row vector `hypot(b, e)`, so windows of non-square pixels are not square in pixels.
- Nodata: only GDAL's dataset mask counts (nodata values, alpha band, internal mask; a pixel is valid if
  any band is, or if its alpha is above 0). It is read once per raster, sampled down to at most
  `_MASK_MAX_SIDE` cells on the long side, so planning never reads full-resolution tiles. Black or NaN
  pixels that the mask calls valid are valid. A tile is skipped when its masked share exceeds `max_nodata`.
- Records: `extra` holds crs ("EPSG:n", else WKT), scale, tile_size_m (ground size at that scale), gsd_m
  (native metres per pixel, mean of the column and row steps) and nodata (the tile's masked share).
- Pixels (`read_tile`): bands 1-3, or band 1 through its palette. uint8 is used as is; any other dtype is
  stretched linearly per band from its 2nd to 98th percentile (valid pixels of a decimated read, computed
  once per open raster) to 0-255. Masked pixels, and NaN, come out black.
- Handles: `read_tile` keeps a small LRU of open datasets per process and thread (rasterio/GDAL handles
  must not cross a fork or be used by two threads at once); a forked child opens its own.
"""

from __future__ import annotations

import itertools
import math
import os
import threading
import warnings
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyproj
import rasterio
import rasterio.windows
from PIL import Image
from rasterio.enums import ColorInterp, MaskFlags, Resampling
from rasterio.errors import CRSError, NotGeoreferencedWarning, RasterioError
from rasterio.transform import Affine

from index.errors import GeoTiffError
from index.records import GalleryRecord, Window

_MASK_MAX_SIDE = 4096  # planning mask cells on the long side: <= 16 MiB whatever the raster size
_STRETCH_MAX_SIDE = 512  # decimated read for the non-uint8 percentile stretch
_STRETCH_PERCENTILES = (2.0, 98.0)
_CACHE_SIZE = 8  # open datasets per process and thread
MAX_WHOLE_SIDE = 8192  # `read_whole`: a tile, not an orthomosaic


GEOLOCATE_CHUNK = 65_536  # tiles whose corners are transformed to WGS-84 in one call


def plan_tiles(
    path: str | os.PathLike[str],
    tile_size_m: float,
    stride_m: float,
    scales: Sequence[float] = (1.0,),
    max_nodata: float = 0.5,
) -> list[GalleryRecord]:
    """Gallery records for the tiles of one raster at each scale (see the module doc for the rules)."""
    return list(iter_tiles(path, tile_size_m, stride_m, scales, max_nodata))


def iter_tiles(
    path: str | os.PathLike[str],
    tile_size_m: float,
    stride_m: float,
    scales: Sequence[float] = (1.0,),
    max_nodata: float = 0.5,
) -> Iterator[GalleryRecord]:
    """`plan_tiles` produced a chunk at a time: a raster of millions of tiles is never held as records."""
    _check_params(path, tile_size_m, stride_m, scales, max_nodata)
    path = Path(path).resolve()
    with _open(path) as src:
        unit = _check_raster(src, path)
        t = src.transform  # ground metres per column and per row step:
        col_m, row_m = math.hypot(t.a, t.d) * unit, math.hypot(t.b, t.e) * unit
        to_wgs84 = pyproj.Transformer.from_crs(pyproj.CRS(src.crs.to_wkt()), "EPSG:4326", always_xy=True)
        crs_name = f"EPSG:{epsg}" if (epsg := src.crs.to_epsg()) else src.crs.to_wkt()
        mask = _planning_mask(src)
        for scale in scales:
            windows = _grid(src, path, tile_size_m * scale, stride_m * scale, col_m, row_m, scale)
            valid = _keep_valid(windows, mask, src.width, src.height, max_nodata)
            while kept := list(itertools.islice(valid, GEOLOCATE_CHUNK)):
                places = _geolocate(src.transform, [w for w, _ in kept], to_wgs84, path)
                for (window, nodata), (lon, lat, ring) in zip(kept, places, strict=True):
                    extra = {
                        "crs": crs_name,
                        "scale": scale,
                        "tile_size_m": tile_size_m * scale,
                        "gsd_m": (col_m + row_m) / 2,
                        "nodata": nodata,
                    }
                    yield GalleryRecord(
                        name=f"{path.stem}@s{scale:g}/r{window.row_off}c{window.col_off}",
                        source="geotiff",
                        path=str(path),
                        window=window,
                        lat=lat,
                        lon=lon,
                        footprint={"type": "Polygon", "coordinates": [ring]},
                        extra=extra,
                    )


def read_tile(path: str | os.PathLike[str], window: Window, size: int | None = None) -> Image.Image:
    """The window's pixels as an RGB uint8 image, resized to `size`×`size` during the read if given."""
    if size is not None and size <= 0:
        raise GeoTiffError(f"{path}: tile size must be positive, got {size}")
    return _reader(Path(path).resolve()).read(window, size)


@dataclass(frozen=True)
class GroundFrame:
    """Where the pixels of a piece of ground lie, without the pixels: `lonlat` maps pixel coordinates (x
    right, y down, pixel centres at integers: OpenCV's convention) to WGS-84 (lon, lat)."""

    width: int
    height: int
    transform: Any  # affine: (col, row) of pixel corners -> the CRS
    to_wgs84: pyproj.Transformer

    def lonlat(self, x: float, y: float) -> tuple[float, float]:
        east, north = self.transform @ (x + 0.5, y + 0.5)
        lon, lat = self.to_wgs84.transform(east, north)
        return float(lon), float(lat)


@dataclass(frozen=True)
class GroundPatch:
    """Pixels of a piece of ground and where each lies (`frame`)."""

    image: np.ndarray  # [H, W, 3] uint8
    transform: Any  # affine: (col, row) of pixel corners -> the CRS
    to_wgs84: pyproj.Transformer

    @property
    def frame(self) -> GroundFrame:
        rows, cols = self.image.shape[:2]
        return GroundFrame(cols, rows, self.transform, self.to_wgs84)

    def lonlat(self, x: float, y: float) -> tuple[float, float]:
        return self.frame.lonlat(x, y)


def read_ground(path: str | os.PathLike[str], lat: float, lon: float, half_m: float) -> GroundPatch:
    """The raster's pixels within `half_m` ground metres of (lat, lon), clipped to the raster (a square
    window in pixels of the raster's own grid: `ground_window`)."""
    window, frame = ground_window(path, lat, lon, half_m)
    image = np.asarray(_reader(Path(path).resolve()).read(window, None))
    return GroundPatch(image, frame.transform, frame.to_wgs84)


def ground_window(
    path: str | os.PathLike[str], lat: float, lon: float, half_m: float
) -> tuple[Window, GroundFrame]:
    """The raster window `read_ground` reads, and where its pixels lie (no pixels are read)."""
    src = _reader(Path(path).resolve()).src
    crs = pyproj.CRS(src.crs.to_wkt())
    east, north = pyproj.Transformer.from_crs("EPSG:4326", crs, always_xy=True).transform(lon, lat)
    col, row = ~src.transform @ (east, north)
    t = src.transform
    unit = float(src.crs.linear_units_factor[1])
    half_cols = half_m / (math.hypot(t.a, t.d) * unit)
    half_rows = half_m / (math.hypot(t.b, t.e) * unit)
    c0, r0 = max(0, _round(col - half_cols)), max(0, _round(row - half_rows))
    c1, r1 = min(src.width, _round(col + half_cols)), min(src.height, _round(row + half_rows))
    if c1 - c0 < 2 or r1 - r0 < 2:
        raise GeoTiffError(f"{path}: ({lat:.6f}, {lon:.6f}) is outside the raster")
    to_wgs84 = pyproj.Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    frame = GroundFrame(c1 - c0, r1 - r0, src.transform @ Affine.translation(c0, r0), to_wgs84)
    return Window(c0, r0, c1 - c0, r1 - r0), frame


def read_whole(path: str | os.PathLike[str], max_side: int = MAX_WHOLE_SIDE) -> GroundPatch | None:
    """A whole georeferenced raster's pixels and where they lie (a tile, not an orthomosaic: at most
    `max_side` pixels a side, else `GeoTiffError`); None when the file has no georeferencing."""
    raster = _reader(Path(path).resolve())
    src = raster.src
    if src.crs is None or src.transform.is_identity:
        return None
    if max(src.width, src.height) > max_side:
        raise GeoTiffError(
            f"{path}: {src.width}x{src.height} px is more than a tile ({max_side} px a side): cut the window "
            "to match against first (e.g. gdal_translate -srcwin)"
        )
    image = np.asarray(raster.read(Window(0, 0, src.width, src.height), None))
    to_wgs84 = pyproj.Transformer.from_crs(pyproj.CRS(src.crs.to_wkt()), "EPSG:4326", always_xy=True)
    return GroundPatch(image, src.transform, to_wgs84)


def footprint_of(data: bytes) -> dict[str, Any] | None:
    """The WGS-84 footprint (a GeoJSON Polygon) of a georeferenced raster given as bytes (an uploaded
    GeoTIFF tile), or None when it is not one: not a raster GDAL reads, no geotransform or no CRS."""
    from rasterio.io import MemoryFile

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            with MemoryFile(data) as memory, memory.open() as src:
                if src.crs is None or src.transform.is_identity:
                    return None
                to_wgs84 = pyproj.Transformer.from_crs(
                    pyproj.CRS(src.crs.to_wkt()), "EPSG:4326", always_xy=True
                )
                whole = Window(0, 0, src.width, src.height)
                ((_, _, ring),) = _geolocate(src.transform, [whole], to_wgs84, Path("upload"))
    except (RasterioError, CRSError, GeoTiffError, ValueError):
        return None
    return {"type": "Polygon", "coordinates": [ring]}


def close_rasters() -> None:
    """Close the datasets `read_tile` keeps open in this thread (they are also closed when evicted)."""
    cache = _cache()
    while cache:
        cache.popitem()[1].close()


# --- planning ---------------------------------------------------------------------------------------


def _check_params(
    path: Any, tile_size_m: float, stride_m: float, scales: Sequence[float], max_nodata: float
) -> None:
    for label, value in (("tile_size_m", tile_size_m), ("stride_m", stride_m)):
        if not (math.isfinite(value) and value > 0):
            raise GeoTiffError(f"{path}: {label} must be a positive number of metres, got {value}")
    if len(scales) == 0 or not all(math.isfinite(s) and s > 0 for s in scales):
        raise GeoTiffError(f"{path}: scales must be positive numbers, got {list(scales)}")
    if len({f"{s:g}" for s in scales}) != len(scales):
        raise GeoTiffError(f"{path}: scales repeat, got {list(scales)}")  # record names would collide
    if not 0 <= max_nodata <= 1:
        raise GeoTiffError(f"{path}: max_nodata must be in [0, 1], got {max_nodata}")


def _open(path: Path) -> Any:
    if not path.is_file():
        raise GeoTiffError(f"{path}: no such file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)  # _check_raster says it better
            return rasterio.open(path)
    except RasterioError as e:
        raise GeoTiffError(f"{path}: not a readable raster ({e})") from e


def _check_raster(src: Any, path: Path) -> float:
    """Refuse what cannot be tiled; return the CRS unit in metres."""
    if src.transform.is_identity:
        how = "only by GCPs or RPCs (warp it first)" if src.gcps[0] or src.rpcs else "not georeferenced"
        raise GeoTiffError(f"{path}: raster is {how}: it has no geotransform")
    if src.crs is None:
        raise GeoTiffError(f"{path}: raster has a geotransform but no CRS")
    if src.crs.is_geographic:
        raise GeoTiffError(f"{path}: CRS {src.crs} is geographic (degrees); warp it to a projected CRS")
    try:
        unit = float(src.crs.linear_units_factor[1])
    except CRSError as e:
        raise GeoTiffError(f"{path}: CRS {src.crs} has no linear unit ({e})") from e
    if abs(src.transform.determinant) == 0:
        raise GeoTiffError(f"{path}: degenerate geotransform {tuple(src.transform)[:6]}")
    _band_kind(src, path)
    return unit


def _band_kind(src: Any, path: Path) -> str:
    if src.count >= 3:
        return "rgb"
    if src.count == 1 and src.colorinterp[0] == ColorInterp.palette:
        return "palette"
    raise GeoTiffError(f"{path}: {src.count} band(s) and no palette: need RGB (3+ bands) or a paletted band")


def _grid(src: Any, path: Path, tile_m: float, stride_m: float, col_m: float, row_m: float, scale: float):
    width, height = _round(tile_m / col_m), _round(tile_m / row_m)
    col_step, row_step = stride_m / col_m, stride_m / row_m
    if width < 1 or height < 1:
        raise GeoTiffError(f"{path}: a {tile_m:g} m tile (scale {scale:g}) is smaller than a pixel")
    if col_step < 1 or row_step < 1:
        raise GeoTiffError(f"{path}: a {stride_m:g} m stride (scale {scale:g}) is smaller than a pixel")
    if width > src.width or height > src.height:
        raise GeoTiffError(
            f"{path}: a {tile_m:g} m tile (scale {scale:g}, {width}x{height} px) is larger than the raster "
            f"({src.width}x{src.height} px)"
        )
    cols = _offsets(src.width - width, col_step)
    rows = _offsets(src.height - height, row_step)
    return (Window(c, r, width, height) for r in rows for c in cols)  # lazily: millions of tiles


def _round(x: float) -> int:
    return math.floor(x + 0.5)  # half up, unlike round(): offsets must not depend on parity


def _offsets(last: int, step: float) -> list[int]:
    """Rounded multiples of `step` from 0 up to `last` (the last offset where a tile still fits)."""
    out = []
    i = 0
    while (off := _round(i * step)) <= last:
        out.append(off)
        i += 1
    return out


def _planning_mask(src: Any) -> np.ndarray | None:
    """Valid pixels of the dataset mask sampled on a grid of at most `_MASK_MAX_SIDE` cells a side; None
    if all are valid. Sampled (nearest), not averaged: an alpha band's mask is the alpha value itself, and
    any alpha > 0 counts as valid, so the mask is thresholded before its share is taken."""
    if all(MaskFlags.all_valid in flags for flags in src.mask_flag_enums):
        return None
    factor = max(1, math.ceil(max(src.width, src.height) / _MASK_MAX_SIDE))
    shape = (math.ceil(src.height / factor), math.ceil(src.width / factor))
    return src.dataset_mask(out_shape=shape, resampling=Resampling.nearest) > 0


def _keep_valid(
    windows: Iterable[Window], mask: np.ndarray | None, width: int, height: int, max_nodata: float
):
    """(window, nodata share) for the windows whose nodata share is at most `max_nodata`."""
    for w in windows:
        if mask is None:
            yield w, 0.0
            continue
        ry, rx = mask.shape[0] / height, mask.shape[1] / width
        r0, c0 = math.floor(w.row_off * ry), math.floor(w.col_off * rx)
        r1 = max(r0 + 1, math.ceil((w.row_off + w.height) * ry))
        c1 = max(c0 + 1, math.ceil((w.col_off + w.width) * rx))
        nodata = 1.0 - float(mask[r0:r1, c0:c1].mean())
        if nodata <= max_nodata:
            yield w, nodata


def _geolocate(transform: Any, windows: list[Window], to_wgs84: pyproj.Transformer, path: Path):
    """WGS-84 (lon, lat) of each window's centre and its closed, counter-clockwise corner ring.

    Batched: one transformer call per grid. `transform * (col_off + c, row_off + r)` is the window's own
    affine (`rasterio.windows.transform`) applied to (c, r), which costs ~60 µs per window as an Affine."""
    if not windows:
        return []
    off = np.array([(w.col_off, w.row_off) for w in windows], np.float64)[:, None, :]
    size = np.array([(w.width, w.height) for w in windows], np.float64)[:, None, :]
    unit = np.array([(0, 0), (0, 1), (1, 1), (1, 0), (0.5, 0.5)])  # corners in pixel order, then centre
    cols, rows = np.moveaxis(off + unit[None] * size, -1, 0)
    a, b, c, d, e, f = tuple(transform)[:6]
    lons, lats = to_wgs84.transform(a * cols + b * rows + c, d * cols + e * rows + f, errcheck=False)
    lons, lats = np.asarray(lons), np.asarray(lats)
    if not (np.isfinite(lons).all() and np.isfinite(lats).all()):
        raise GeoTiffError(f"{path}: tiles do not transform to WGS-84")
    out = []
    for lon, lat in zip(lons.tolist(), lats.tolist(), strict=True):
        ring = [[x, y] for x, y in zip(lon[:4], lat[:4], strict=True)]
        if _signed_area(ring) < 0:  # the pixel order's winding depends on the transform's handedness
            ring.reverse()
        out.append((lon[4], lat[4], [*ring, ring[0]]))
    return out


def _tuple(w: Window) -> tuple[int, int, int, int]:
    return (w.col_off, w.row_off, w.width, w.height)


def _signed_area(ring: list[list[float]]) -> float:
    """Shoelace sum: positive for counter-clockwise (lon east, lat north)."""
    return sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(ring, ring[1:] + ring[:1], strict=True))


# --- reading ----------------------------------------------------------------------------------------


class _Raster:
    """One open dataset and what reading RGB tiles from it needs."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.src = _open(path)
        try:
            self.kind = _band_kind(self.src, path)
            self.lut = self._palette() if self.kind == "palette" else None
            self.masked = not all(MaskFlags.all_valid in f for f in self.src.mask_flag_enums)
            self._stretch: np.ndarray | None = None
        except Exception:
            self.src.close()
            raise

    def close(self) -> None:
        self.src.close()

    def read(self, window: Window, size: int | None) -> Image.Image:
        self._check(window)
        rw = rasterio.windows.Window(*_tuple(window))
        shape = (size, size) if size else (window.height, window.width)
        if self.kind == "palette":
            index = self.src.read(1, window=rw, out_shape=shape)  # nearest: indices must not blend
            rgb = self.lut[np.clip(index, 0, len(self.lut) - 1)].transpose(2, 0, 1)
        else:
            shrink = size is not None and size <= min(window.width, window.height)
            resampling = Resampling.average if shrink else Resampling.bilinear
            data = self.src.read((1, 2, 3), window=rw, out_shape=(3, *shape), resampling=resampling)
            rgb = self._to_uint8(data)
        if self.masked:
            valid = self.src.dataset_mask(window=rw, out_shape=shape) > 0
            rgb = rgb * valid[None]
        return Image.fromarray(np.ascontiguousarray(rgb.transpose(1, 2, 0), dtype=np.uint8))

    def _check(self, w: Window) -> None:
        inside = w.col_off >= 0 and w.row_off >= 0 and w.col_off + w.width <= self.src.width
        if not (inside and w.width > 0 and w.height > 0 and w.row_off + w.height <= self.src.height):
            size = f"{self.src.width}x{self.src.height}"
            raise GeoTiffError(f"{self.path}: window {w} is empty or outside the {size} raster")

    def _palette(self) -> np.ndarray:
        cmap = self.src.colormap(1)
        lut = np.zeros((max(cmap) + 1, 3), np.uint8)
        for index, rgba in cmap.items():
            lut[index] = rgba[:3]
        return lut

    def _to_uint8(self, data: np.ndarray) -> np.ndarray:
        if data.dtype == np.uint8:
            return data
        bounds = self.stretch()
        lo, hi = bounds[:, 0, None, None], bounds[:, 1, None, None]
        scaled = (data.astype(np.float64) - lo) / (hi - lo) * 255.0
        return np.nan_to_num(np.clip(scaled, 0, 255), nan=0.0).astype(np.uint8)

    def stretch(self) -> np.ndarray:
        """Per band (low, high) input values mapped to 0 and 255, from a decimated read of valid pixels."""
        if self._stretch is None:
            factor = max(1, math.ceil(max(self.src.width, self.src.height) / _STRETCH_MAX_SIDE))
            shape = (3, math.ceil(self.src.height / factor), math.ceil(self.src.width / factor))
            sample = self.src.read((1, 2, 3), out_shape=shape, masked=True)
            bounds = []
            for band in sample:
                values = band.compressed().astype(np.float64)
                values = values[np.isfinite(values)]
                lo, hi = np.percentile(values, _STRETCH_PERCENTILES) if values.size else (0.0, 1.0)
                bounds.append((lo, hi if hi > lo else lo + 1.0))
            self._stretch = np.array(bounds)
        return self._stretch


_local = threading.local()


def _cache() -> OrderedDict[tuple[str, int], _Raster]:
    if getattr(_local, "pid", None) != os.getpid():  # a forked child must not use the parent's handles
        _local.pid, _local.rasters = os.getpid(), OrderedDict()
    return _local.rasters


def _reader(path: Path) -> _Raster:
    try:
        key = (str(path), path.stat().st_mtime_ns)  # a rewritten raster gets a fresh handle
    except OSError as e:
        raise GeoTiffError(f"{path}: no such file") from e
    cache = _cache()
    if key in cache:
        cache.move_to_end(key)
        return cache[key]
    raster = cache[key] = _Raster(path)
    while len(cache) > _CACHE_SIZE:
        cache.popitem(last=False)[1].close()
    return raster
