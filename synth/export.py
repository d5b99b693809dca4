"""The whole generated world as one north-up RGB GeoTIFF orthomosaic (`asa-synth --export-world`).

It is rendered as the satellite tiles are (orthographic nadir camera, buildings and trees drawn, the same
ground resolution), block by block, without the per-tile photometric variation of the benchmark's tiles:
an orthomosaic is one consistent image. Its CRS is the world's own transverse Mercator frame (metres
east / north of the world's origin), so `asa-index build --geotiff` cuts tiles of it whose footprints and
geotags match the benchmark's (the indexer reprojects the tile centres to WGS-84).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from synth.camera import Look, View, satellite_camera
from synth.render import render_view
from synth.scene import SynthError
from synth.world import World

BLOCK = 1024  # pixels rendered at a time: bounded memory whatever the world's size


def world_grid(world: World, gsd: float) -> tuple[float, float, int, int]:
    """(west, north, width, height) of the exported raster: the painted extent at `gsd` metres per pixel."""
    west, south, east, north = world.info["extent_m"]
    return west, north, math.ceil((east - west) / gsd), math.ceil((north - south) / gsd)


def check_export(path: str | Path, from_raster: bool) -> None:
    """SynthError unless `path` names a GeoTIFF and the world is a procedural one (a --world raster is
    already an orthomosaic)."""
    if from_raster:
        raise SynthError("--export-world: the world is already a GeoTIFF (--world); index that one")
    if Path(path).suffix.lower() not in (".tif", ".tiff"):
        raise SynthError(f"--export-world {path}: the name must end in .tif or .tiff")


def export_world(world: World, path: str | Path, gsd: float, progress: bool = True) -> Path:
    """Write `world` as a tiled, deflate-compressed 3-band GeoTIFF at `gsd` m/px; returns the path."""
    import rasterio
    from rasterio.crs import CRS
    from rasterio.transform import from_origin
    from rasterio.windows import Window

    check_export(path, from_raster=world.ground is None)
    path = Path(path)
    west, north, width, height = world_grid(world, gsd)
    profile = {
        "driver": "GTiff", "width": width, "height": height, "count": 3, "dtype": "uint8",
        "crs": CRS.from_proj4(world.frame.proj4), "transform": from_origin(west, north, gsd, gsd),
        "tiled": True, "blockxsize": 256, "blockysize": 256, "compress": "deflate", "predictor": 2,
        "photometric": "RGB", "BIGTIFF": "IF_SAFER",
    }  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    blocks = [(row, col) for row in range(0, height, BLOCK) for col in range(0, width, BLOCK)]
    with rasterio.open(path, "w", **profile) as out:
        for row, col in tqdm(blocks, desc="world", unit="block", disable=not progress, leave=False):
            image = _render_block(world, west + col * gsd, north - row * gsd, gsd)
            rows, cols = min(BLOCK, height - row), min(BLOCK, width - col)
            out.write(image[:rows, :cols].transpose(2, 0, 1), window=Window(col, row, cols, rows))
    return path


def _render_block(world: World, west: float, north: float, gsd: float) -> np.ndarray:
    """The BLOCK x BLOCK pixels whose north-west corner is (west, north), as [rows, cols, 3] uint8."""
    half = BLOCK * gsd / 2
    camera = satellite_camera(west + half, north - half, BLOCK, gsd)
    return np.asarray(render_view(world, world.ground, View(camera, Look())), dtype=np.uint8)
