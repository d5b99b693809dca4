"""A world on a real RGB(A) GeoTIFF: flat ground, no buildings, locations sampled inside the valid area.

The local frame is a transverse Mercator centred on the raster, so tiles are north-up and metric whatever
the raster's CRS; each location's ground patch is a windowed read reprojected into that frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import rasterio
from PIL import Image
from rasterio.crs import CRS
from rasterio.enums import ColorInterp, Resampling
from rasterio.errors import RasterioError
from rasterio.io import DatasetReader
from rasterio.transform import Affine
from rasterio.warp import reproject, transform_bounds
from rasterio.windows import Window, from_bounds

from synth import scene as S
from synth.geo import WGS84, LocalFrame, transformer
from synth.scene import GroundPatch, Location, SynthError
from synth.world import World, assign_ids

SITES = 501
MASK_SIDE = 1024  # the validity mask is read decimated to at most this many pixels a side
MIN_VALID = 0.95  # share of a tile that must hold data


@dataclass(frozen=True)
class RasterSource:
    """Picklable description of the raster; datasets are opened per process on first use."""

    path: str
    crs: str
    bands: tuple[int, int, int]
    scale: tuple[float, float] | None  # (low, high) stretched to 0-255 for non-8-bit rasters
    res: float  # metres per pixel of the patches
    fill: tuple[int, int, int]

    def patch(self, frame: LocalFrame, east: float, north: float, radius: float) -> GroundPatch:
        """Ground within ``radius`` of a point: RGB where the raster has data, the mean colour elsewhere."""
        n = math.ceil(2 * radius / self.res)
        west, top = east - radius, north + radius
        dst_transform = Affine(self.res, 0, west, 0, -self.res, top)
        dst = np.zeros((4, n, n), np.float32)
        ds = _open(self.path)
        bounds = transform_bounds(
            frame.proj4, self.crs, west, top - n * self.res, west + n * self.res, top, 21
        )
        window = _clip_window(from_bounds(*bounds, transform=ds.transform), ds)
        if window is not None:
            src, src_transform = self._read(ds, window)
            reproject(
                src,
                dst,
                src_transform=src_transform,
                src_crs=ds.crs,
                dst_transform=dst_transform,
                dst_crs=CRS.from_user_input(frame.proj4),
                resampling=Resampling.bilinear,
            )
        alpha = dst[3:4] / 255
        rgb = dst[:3] * alpha + np.array(self.fill, np.float32)[:, None, None] * (1 - alpha)
        image = Image.fromarray(np.clip(rgb.transpose(1, 2, 0) + 0.5, 0, 255).astype(np.uint8))
        return GroundPatch.from_image(image, west, top, self.res, self.fill)

    def _read(self, ds: DatasetReader, window: Window) -> tuple[np.ndarray, Affine]:
        """Bands plus a 0/255 validity band, decimated when the raster is much finer than the patch."""
        step = max(1.0, self.res / _native_res_m(ds))
        shape = (max(1, round(window.height / step)), max(1, round(window.width / step)))
        rgb = ds.read(list(self.bands), window=window, out_shape=(3, *shape), resampling=Resampling.average)
        rgb = _stretch(rgb, self.scale)
        valid = ds.dataset_mask(window=window, out_shape=shape, resampling=Resampling.nearest)
        src = np.concatenate([rgb, (valid > 0)[None].astype(np.float32) * 255])
        scale = Affine.scale(window.width / shape[1], window.height / shape[0])
        return src, ds.window_transform(window) @ scale


@lru_cache(maxsize=4)
def _open(path: str) -> DatasetReader:
    return rasterio.open(path)


def _apply(t: Affine, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An affine transform applied to coordinate arrays."""
    return t.a * x + t.b * y + t.c, t.d * x + t.e * y + t.f


def _clip_window(window: Window, ds: DatasetReader) -> Window | None:
    col0, row0 = max(0, math.floor(window.col_off)), max(0, math.floor(window.row_off))
    col1 = min(ds.width, math.ceil(window.col_off + window.width))
    row1 = min(ds.height, math.ceil(window.row_off + window.height))
    if col1 <= col0 or row1 <= row0:
        return None
    return Window(col0, row0, col1 - col0, row1 - row0)


def _stretch(data: np.ndarray, scale: tuple[float, float] | None) -> np.ndarray:
    data = data.astype(np.float32)
    if scale is None:
        return data
    low, high = scale
    return np.clip((data - low) * (255 / max(high - low, 1e-9)), 0, 255)


def _native_res_m(ds: DatasetReader) -> float:
    """Ground size in metres of one raster pixel at the raster centre, whatever the CRS units."""
    x, y = _apply(ds.transform, np.array([ds.width / 2, ds.width / 2 + 1]), np.full(2, ds.height / 2))
    lon, lat = transformer(ds.crs.to_string(), WGS84).transform(x, y)
    frame = LocalFrame(float(lat[0]), float(lon[0]))
    e, n = frame.from_crs(WGS84, np.array(lon), np.array(lat))
    return float(math.hypot(e[1] - e[0], n[1] - n[0]))


def _rgb_bands(ds: DatasetReader, path: str) -> tuple[int, int, int]:
    interp = list(ds.colorinterp)
    wanted = [ColorInterp.red, ColorInterp.green, ColorInterp.blue]
    if all(c in interp for c in wanted):
        return tuple(interp.index(c) + 1 for c in wanted)
    colour_bands = [
        i + 1 for i, c in enumerate(interp) if c not in (ColorInterp.alpha, ColorInterp.undefined)
    ]
    if ds.count < 3 or len(colour_bands) < 3 or ColorInterp.palette in interp:
        raise SynthError(
            f"--world {path}: not an RGB(A) raster ({ds.count} band(s): {', '.join(c.name for c in interp)})"
        )
    return tuple(colour_bands[:3])


def raster_world(path: str, seed: int, n_train: int, n_test: int, n_distractors: int) -> World:
    """A flat world on the GeoTIFF at ``path`` with locations at least one tile apart inside its data."""
    try:
        with rasterio.open(path) as ds:
            return _raster_world(ds, path, seed, assign_ids(seed, n_train, n_test, n_distractors))
    except RasterioError as error:
        raise SynthError(
            f"--world {path}: cannot read it as a raster ({str(error).splitlines()[0]})"
        ) from None


def _raster_world(ds: DatasetReader, path: str, seed: int, ids: list[tuple[str, str]]) -> World:
    if ds.crs is None:
        raise SynthError(f"--world {path}: has no CRS (not geo-referenced)")
    bands = _rgb_bands(ds, path)
    shape = _mask_shape(ds)
    rgb = ds.read(list(bands), out_shape=(3, *shape), resampling=Resampling.average).astype(np.float32)
    valid = ds.dataset_mask(out_shape=shape, resampling=Resampling.nearest) > 0
    if not valid.any():
        raise SynthError(f"--world {path}: holds no valid pixels")
    scale = (
        None if ds.dtypes[bands[0] - 1] == "uint8" else tuple(np.percentile(rgb[:, valid], [2, 98]).tolist())
    )
    fill = tuple(int(v) for v in _stretch(rgb[:, valid], scale).mean(axis=1))
    frame = _frame(ds)
    crs = ds.crs.to_string()
    centres = _candidates(ds, frame, crs, valid)
    if len(centres) < len(ids):
        raise SynthError(
            f"--world {path}: too small for {len(ids)} locations; it holds {len(centres)} tile(s) of "
            f"{S.TILE_FOOTPRINT_M:g} m at least that far apart inside its valid area"
        )
    order = np.random.default_rng([seed, SITES]).permutation(len(centres))[: len(ids)]
    locations = [
        Location(i, split, *map(float, centres[k]), 0.0) for (i, split), k in zip(ids, order, strict=True)
    ]
    res = max(S.TEXTURE_RES_M, _native_res_m(ds))
    source = RasterSource(str(path), crs, bands, scale, res, fill)
    info = {"source": str(path), "source_crs": crs, "texture_resolution_m": round(res, 6)}
    return World(
        frame, S.empty_prisms(), S.empty_trees(), (180.0, 90.0), locations, "geotiff", None, source, info
    )


def _mask_shape(ds: DatasetReader) -> tuple[int, int]:
    f = max(1.0, max(ds.width, ds.height) / MASK_SIDE)
    return max(1, round(ds.height / f)), max(1, round(ds.width / f))


def _frame(ds: DatasetReader) -> LocalFrame:
    cx, cy = _apply(ds.transform, np.array(ds.width / 2), np.array(ds.height / 2))
    lon, lat = transformer(ds.crs.to_string(), WGS84).transform(cx, cy)
    return LocalFrame(round(float(lat), 6), round(float(lon), 6))


def _candidates(ds: DatasetReader, frame: LocalFrame, crs: str, valid: np.ndarray) -> np.ndarray:
    """Tile centres on a grid of one footprint pitch, spread over the raster, whose tiles hold data."""
    t = np.linspace(0, 1, 33)
    edge_cols = np.concatenate([t, np.ones_like(t), t[::-1], np.zeros_like(t)]) * ds.width
    edge_rows = np.concatenate([np.zeros_like(t), t, np.ones_like(t), t[::-1]]) * ds.height
    east, north = frame.from_crs(crs, *_apply(ds.transform, edge_cols, edge_rows))
    f = S.TILE_FOOTPRINT_M
    axes = [_spread(float(v.min()), float(v.max()), f) for v in (east, north)]
    grid = np.array([(e, n) for n in axes[1][::-1] for e in axes[0]]).reshape(-1, 2)
    if not len(grid):
        return grid
    return grid[[_tile_valid(ds, frame, crs, valid, c) for c in grid]]


def _spread(lo: float, hi: float, pitch: float) -> np.ndarray:
    """Evenly spread centres of tiles of ``pitch`` inside [lo, hi], as many as fit."""
    count = math.floor((hi - lo - pitch) / pitch + 1e-6) + 1
    if count < 1:
        return np.zeros(0)
    return np.linspace(lo + pitch / 2, hi - pitch / 2, count) if count > 1 else np.array([(lo + hi) / 2])


def _tile_valid(
    ds: DatasetReader, frame: LocalFrame, crs: str, valid: np.ndarray, centre: np.ndarray
) -> bool:
    """Centre and at least MIN_VALID of a 9 x 9 grid of points over the tile fall on data."""
    off = ((np.arange(9) + 0.5) / 9 - 0.5) * S.TILE_FOOTPRINT_M
    e, n = np.meshgrid(centre[0] + off, centre[1] + off)
    e, n = np.append(e.ravel(), centre[0]), np.append(n.ravel(), centre[1])
    x, y = frame.to_crs(crs, e, n)
    col, row = _apply(~ds.transform, x, y)
    h, w = valid.shape
    c = np.floor(np.asarray(col) * w / ds.width).astype(int)
    r = np.floor(np.asarray(row) * h / ds.height).astype(int)
    inside = (c >= 0) & (c < w) & (r >= 0) & (r < h)
    ok = np.zeros(len(c), bool)
    ok[inside] = valid[r[inside], c[inside]]
    return bool(ok[-1]) and ok[:-1].mean() >= MIN_VALID
