"""`asa-synth --export-world`: the world as a GeoTIFF orthomosaic whose footprints match the tiles."""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import rasterio
import rasterio.warp
from PIL import Image
from rasterio.windows import Window

from synth.cli.synth import main as synth_main

SIZE = 160  # 0.875 m per pixel, 140 m tiles


def synth(out: Path, *extra: str) -> int:
    args = ["--out", str(out), "--seed", "99", "--train-locations", "0", "--test-locations", "5"]
    args += ["--distractors", "2", "--views", "1", "--size", str(SIZE), "--workers", "1", "--quiet"]
    return synth_main(args + list(extra))


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("export")
    assert synth(root / "set", "--export-world", str(root / "world.tif")) == 0
    return root


def correlation(a: np.ndarray, b: np.ndarray) -> float:
    a, b = (a - a.mean()).ravel(), (b - b.mean()).ravel()
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


def test_the_raster_is_the_worlds_extent_in_its_own_frame_at_the_tiles_resolution(exported):
    world = json.loads((exported / "set" / "synth.json").read_text())["world"]
    west, south, east, north = world["extent_m"]
    with rasterio.open(exported / "world.tif") as raster:
        assert raster.count == 3 and raster.dtypes == ("uint8",) * 3
        assert raster.res == pytest.approx((140 / SIZE, 140 / SIZE))
        assert (raster.transform.c, raster.transform.f) == pytest.approx((west, north))
        assert raster.width == pytest.approx((east - west) * SIZE / 140, abs=1)
        assert raster.height == pytest.approx((north - south) * SIZE / 140, abs=1)
        origin_x, origin_y = rasterio.warp.transform(
            "EPSG:4326", raster.crs, [world["origin_lon"]], [world["origin_lat"]]
        )
        assert (origin_x[0], origin_y[0]) == pytest.approx((0.0, 0.0), abs=1e-6)  # metres from the origin


def test_each_tile_footprint_cut_from_the_raster_is_that_tile(exported):
    with (exported / "set" / "geotags.csv").open() as f:
        rows = list(csv.DictReader(f))
    with rasterio.open(exported / "world.tif") as raster:
        for row in rows:
            x, y = rasterio.warp.transform("EPSG:4326", raster.crs, [float(row["lon"])], [float(row["lat"])])
            t = raster.transform  # the tile's north-west corner, in pixels
            col, top = round((x[0] - 70 - t.c) / t.a), round((y[0] + 70 - t.f) / t.e)
            tile_path = exported / "set" / "test" / "gallery_satellite" / row["id"] / f"{row['id']}.jpg"
            tile = np.asarray(Image.open(tile_path), dtype=np.float64)

            def window(dx: int, col: int = col, top: int = top) -> np.ndarray:
                data = raster.read(window=Window(col + dx, top, SIZE, SIZE))
                return data.transpose(1, 2, 0).astype(np.float64)

            # The tiles carry a per-tile photometric look (exposure, white balance, noise), the
            # orthomosaic none: compare structure, not values. 8 px (7 m) off is clearly worse.
            aligned, shifted = correlation(window(0), tile), correlation(window(8), tile)
            assert aligned > 0.93, (row["id"], aligned)
            assert shifted < aligned - 0.1, (row["id"], aligned, shifted)


def test_export_is_deterministic(exported, tmp_path):
    assert synth(tmp_path / "set", "--export-world", str(tmp_path / "again.tif")) == 0
    digest = [
        hashlib.sha256(p.read_bytes()).hexdigest() for p in (exported / "world.tif", tmp_path / "again.tif")
    ]
    assert digest[0] == digest[1]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--export-world", "world.png"], "must end in .tif"),
        (["--export-world", "world.tif", "--world", "some.tif"], "already a GeoTIFF"),
    ],
)
def test_bad_export_requests_fail_before_anything_is_written(tmp_path, capsys, extra, message):
    extra = [str(tmp_path / e) if e.endswith((".png", ".tif")) else e for e in extra]
    assert synth(tmp_path / "set", *extra) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "set").exists() and not list(tmp_path.glob("world.*"))
