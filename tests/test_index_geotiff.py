"""GeoTIFF tiling: the tile grid, WGS-84 footprints against an independent pyproj computation, nodata
skipping from the dataset mask, and windowed tile reads."""

import functools
import itertools
import math
import multiprocessing
import os
import threading
import warnings
from pathlib import Path

import numpy as np
import pyproj
import pytest
import rasterio
from rasterio.enums import ColorInterp
from rasterio.errors import NotGeoreferencedWarning
from rasterio.transform import Affine

from index import geotiff
from index.geotiff import GeoTiffError, plan_tiles, read_tile
from index.records import Window
from tests.support.shared_data import shared_path

GEOD = pyproj.Geod(ellps="WGS84")
UTM32 = "EPSG:32632"  # central meridian 9°E: no grid convergence at easting 500 km


def shared_raster(name: str) -> Path:
    return shared_path(f"geotiff/{name}")


def write_raster(path, data, transform=None, crs=UTM32, **profile):
    """Write (bands, rows, cols) `data` as a GeoTIFF; transform None writes an ungeoreferenced file."""
    count, height, width = data.shape
    profile |= {"transform": transform} if transform is not None else {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        shape = {"width": width, "height": height, "count": count, "dtype": data.dtype}
        with rasterio.open(path, "w", driver="GTiff", crs=crs, **shape, **profile) as dst:
            dst.write(data)
    return path


def utm_raster(path, width=200, height=160, transform=None, **profile):
    rng = np.random.default_rng(0)
    data = rng.integers(1, 255, (3, height, width), dtype=np.uint8)
    return write_raster(path, data, transform or Affine(1.0, 0, 500_000, 0, -1.0, 5_000_000), **profile)


def distance_m(p, q) -> float:
    return GEOD.inv(p[0], p[1], q[0], q[1])[2]


@functools.cache
def to_wgs84_from_epsg(epsg: int) -> pyproj.Transformer:
    return pyproj.Transformer.from_crs(pyproj.CRS.from_epsg(epsg), pyproj.CRS.from_epsg(4326))


def independent_corners(src, window: Window, epsg: int):
    """Window corners and centre in WGS-84 straight from the raster's transform and a transformer built
    from the EPSG code (not from the file's WKT), as [lon, lat]."""
    to_wgs84 = to_wgs84_from_epsg(epsg)
    c0, r0, c1, r1 = (
        window.col_off,
        window.row_off,
        window.col_off + window.width,
        window.row_off + window.height,
    )
    pixels = [(c0, r0), (c1, r0), (c1, r1), (c0, r1), ((c0 + c1) / 2, (r0 + r1) / 2)]
    out = []
    for col, row in pixels:
        x, y = src.transform @ (col, row)
        lat, lon = to_wgs84.transform(x, y)  # EPSG:4326 axis order: latitude first
        out.append([lon, lat])
    return out[:4], out[4]


def signed_area(ring) -> float:
    return sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in itertools.pairwise(ring))


def check_footprint(record, src, epsg: int, tolerance_m: float = 0.5) -> None:
    corners, centre = independent_corners(src, record.window, epsg)
    ring = record.footprint["coordinates"][0]
    assert record.footprint["type"] == "Polygon" and len(ring) == 5 and ring[0] == ring[-1]
    assert signed_area(ring) > 0, "ring must be counter-clockwise"
    for corner in corners:  # each true corner is one of the ring's, and the ring has no other
        assert min(distance_m(corner, p) for p in ring[:4]) < tolerance_m
    for p in ring[:4]:
        assert min(distance_m(corner, p) for corner in corners) < tolerance_m
    assert distance_m(centre, (record.lon, record.lat)) < tolerance_m


@pytest.mark.parametrize(
    ("name", "epsg"),
    [
        ("lausanne_1091-322_00.tif", 2056),
        ("denver_hro_2014_0.15m.tif", 26913),
        ("pix4d_alpha_nodata.tif", 32750),
    ],
)
def test_real_footprints_match_independent_pyproj(name, epsg):
    path = shared_raster(name)
    records = plan_tiles(path, 20.0, 10.0, scales=(1.0, 1.5), max_nodata=1.0)
    assert records and {r.extra["scale"] for r in records} == {1.0, 1.5}
    sample = [*records[:: max(1, len(records) // 40)], records[-1]]  # both scales, first and last tile
    with rasterio.open(path) as src:
        for record in sample:
            check_footprint(record, src, epsg)
            ring = record.footprint["coordinates"][0]
            sides = [distance_m(p, q) for p, q in itertools.pairwise(ring)]
            side = record.extra["tile_size_m"]
            assert sides == pytest.approx([side] * 4, rel=0.01)  # whole-pixel rounding and projection scale
    first = records[0]
    assert first.source == "geotiff" and first.path == str(path.resolve()) and Path(first.path).is_absolute()
    assert first.name == f"{path.stem}@s1/r{first.window.row_off}c{first.window.col_off}"
    assert first.extra["crs"] == f"EPSG:{epsg}" and first.extra["tile_size_m"] == 20.0
    assert first.footprint is not None and first.has_position


def test_grid_edge_rule_and_names(tmp_path):
    path = utm_raster(tmp_path / "t.tif", width=100, height=70)  # 1 m pixels
    records = plan_tiles(path, 30.0, 20.0, scales=(1.0, 2.0))
    s1 = [r for r in records if r.extra["scale"] == 1.0]
    s2 = [r for r in records if r.extra["scale"] == 2.0]
    # A tile is kept only if it fits entirely: 60 + 30 <= 100 but 80 + 30 > 100; rows 40 + 30 <= 70.
    assert sorted({r.window.col_off for r in s1}) == [0, 20, 40, 60]
    assert sorted({r.window.row_off for r in s1}) == [0, 20, 40]
    assert len(s1) == 12 and all((r.window.width, r.window.height) == (30, 30) for r in s1)
    assert [(r.window.col_off, r.window.row_off) for r in s2] == [(0, 0), (40, 0)]  # 60 px tiles, stride 40
    assert s2[1].name == "t@s2/r0c40" and s1[5].name == "t@s1/r20c20"
    assert s2[0].extra["tile_size_m"] == 60.0 and s2[0].extra["gsd_m"] == 1.0
    # Fractional strides: each offset is rounded half up on its own (0, 7.5, 15, 22.5, ...).
    cols = sorted({r.window.col_off for r in plan_tiles(path, 10.0, 7.5)})
    assert cols[:5] == [0, 8, 15, 23, 30] and cols[-1] + 10 <= 100 < cols[-1] + 8 + 10


def test_non_square_pixels_give_square_ground_tiles(tmp_path):
    path = utm_raster(tmp_path / "t.tif", transform=Affine(0.5, 0, 500_000, 0, -1.0, 5_000_000))
    records = plan_tiles(path, 25.0, 25.0)
    assert {(r.window.width, r.window.height) for r in records} == {(50, 25)}
    with rasterio.open(path) as src:
        for record in records:
            check_footprint(record, src, 32632, tolerance_m=0.05)


@pytest.mark.parametrize(("row_m", "window", "count"), [(0.5, (50, 50), 7 * 5), (1.0, (50, 25), 7 * 11)])
def test_rotated_transform_rotates_the_footprint(tmp_path, row_m, window, count):
    # Columns run 60° east of north, rows 150°: a 30° counter-clockwise rotation of a north-up grid, with
    # square pixels or 0.5 m x 1 m ones (then `hypot(a, b)` would be the wrong pixel width).
    transform = Affine.translation(500_000, 5_000_000) @ Affine.rotation(30) @ Affine.scale(0.5, -row_m)
    path = utm_raster(tmp_path / "rot.tif", transform=transform)
    records = plan_tiles(path, 25.0, 12.5)
    assert len(records) == count and {(r.window.width, r.window.height) for r in records} == {window}
    with rasterio.open(path) as src:
        for record in records:
            check_footprint(record, src, 32632, tolerance_m=0.05)
            ring = record.footprint["coordinates"][0]
            for p, q in itertools.pairwise(ring):
                azimuth, _, length = GEOD.inv(p[0], p[1], q[0], q[1])
                assert azimuth % 90 == pytest.approx(60, abs=0.1)  # no edge runs north-south or east-west
                assert length == pytest.approx(25.0, rel=1e-3)


def test_south_up_raster_still_gives_counter_clockwise_rings(tmp_path):
    path = utm_raster(tmp_path / "flip.tif", transform=Affine(1.0, 0, 500_000, 0, 1.0, 5_000_000))
    records = plan_tiles(path, 50.0, 50.0)
    with rasterio.open(path) as src:
        for record in records:
            check_footprint(record, src, 32632, tolerance_m=0.05)


def test_feet_crs_uses_the_unit_factor(tmp_path):
    # EPSG:2229 (California zone 5) is in US survey feet: 30 m is 98.4 one-foot pixels.
    data = np.full((3, 300, 300), 7, np.uint8)
    path = write_raster(
        tmp_path / "ft.tif", data, Affine(1.0, 0, 6_500_000, 0, -1.0, 1_900_000), crs="EPSG:2229"
    )
    record = plan_tiles(path, 30.0, 30.0)[0]
    assert (record.window.width, record.window.height) == (98, 98)
    assert record.extra["gsd_m"] == pytest.approx(0.3048006)


def true_nodata(mask: np.ndarray, w: Window) -> float:
    return 1.0 - (mask[w.row_off : w.row_off + w.height, w.col_off : w.col_off + w.width] > 0).mean()


def test_alpha_band_tiles_are_skipped_from_the_mask():
    path = shared_raster("pix4d_alpha_nodata.tif")
    with rasterio.open(path) as src:
        assert src.colorinterp[3] == ColorInterp.alpha
        mask = src.dataset_mask()
    every = plan_tiles(path, 20.0, 10.0, max_nodata=1.0)
    kept = plan_tiles(path, 20.0, 10.0, max_nodata=0.2)
    assert 0 < len(kept) < len(every) - 10
    kept_names = {r.name for r in kept}
    for record in every:  # the full-resolution mask agrees with every keep/skip decision
        share = true_nodata(mask, record.window)
        assert record.extra["nodata"] == pytest.approx(share, abs=1e-6)
        assert (record.name in kept_names) == (share <= 0.2)
    assert np.mean([true_nodata(mask, r.window) for r in kept]) < 0.05


def test_decimated_mask_mostly_agrees(monkeypatch):
    path = shared_raster("pix4d_alpha_nodata.tif")
    with rasterio.open(path) as src:
        mask = src.dataset_mask()
    monkeypatch.setattr(geotiff, "_MASK_MAX_SIDE", 96)  # an 8x decimated mask, as for a huge raster
    every = plan_tiles(path, 20.0, 10.0, max_nodata=1.0)
    errors = [abs(r.extra["nodata"] - true_nodata(mask, r.window)) for r in every]
    assert max(errors) < 0.15 and np.mean(errors) < 0.02
    for record in plan_tiles(path, 20.0, 10.0, max_nodata=0.3):
        assert true_nodata(mask, record.window) < 0.3 + 0.15


def test_nodata_value_tiles_are_skipped(tmp_path):
    data = np.full((3, 100, 100), 50, np.uint8)
    data[:, :, :60] = 0  # columns 0-59 are nodata
    path = write_raster(tmp_path / "nd.tif", data, Affine(1.0, 0, 500_000, 0, -1.0, 5_000_000), nodata=0)
    records = plan_tiles(path, 20.0, 10.0, max_nodata=0.5)
    # Tiles start every 10 columns; a tile at c keeps 20 - max(0, 60 - c) valid columns: kept for c >= 50.
    assert sorted({r.window.col_off for r in records}) == [50, 60, 70, 80]
    assert len(records) == 4 * 9
    assert {r.extra["nodata"] for r in records if r.window.col_off >= 60} == {0.0}


def test_read_tile_returns_the_window_pixels(tmp_path):
    rng = np.random.default_rng(1)
    data = rng.integers(0, 256, (4, 48, 64), dtype=np.uint8)  # a fourth band that must be ignored
    path = write_raster(
        tmp_path / "r.tif", data, Affine(1.0, 0, 500_000, 0, -1.0, 5_000_000), alpha="UNSPECIFIED"
    )
    image = read_tile(path, Window(5, 7, 20, 10))
    assert image.mode == "RGB" and image.size == (20, 10)
    np.testing.assert_array_equal(np.asarray(image), data[:3, 7:17, 5:25].transpose(1, 2, 0))
    assert read_tile(path, Window(0, 0, 64, 48), size=16).size == (16, 16)


def test_read_tile_resizes_at_read_time(tmp_path):
    data = np.empty((3, 80, 80), np.uint8)
    data[0], data[1], data[2] = 10, 120, 240
    path = write_raster(tmp_path / "c.tif", data, Affine(1.0, 0, 500_000, 0, -1.0, 5_000_000))
    for size in (8, 32, 200):  # shrink and enlarge
        image = read_tile(path, Window(10, 10, 60, 40), size=size)
        assert image.size == (size, size)
        assert {tuple(p) for p in np.asarray(image).reshape(-1, 3)} == {(10, 120, 240)}


def test_read_tile_blacks_out_masked_pixels(tmp_path):
    data = np.full((4, 40, 40), 200, np.uint8)
    data[3, :, :10] = 0  # transparent left quarter: GDAL writes a 4-band uint8 GeoTIFF as RGBA
    path = write_raster(tmp_path / "a.tif", data, Affine(1.0, 0, 500_000, 0, -1.0, 5_000_000))
    with rasterio.open(path) as src:
        assert src.colorinterp[3] == ColorInterp.alpha
    pixels = np.asarray(read_tile(path, Window(0, 0, 20, 20)))
    assert (pixels[:, :10] == 0).all() and (pixels[:, 10:] == 200).all()
    kept = plan_tiles(path, 20.0, 10.0, max_nodata=0.0)  # alpha 200 is valid: only column 0 is skipped
    assert sorted({r.window.col_off for r in kept}) == [10, 20] and len(kept) == 6


def test_read_tile_palette_and_uint16(tmp_path):
    index = np.tile(np.arange(4, dtype=np.uint8), (3, 1))[None]  # a 1x3x4 band of indices 0-3
    path = write_raster(tmp_path / "p.tif", index, Affine(1.0, 0, 500_000, 0, -1.0, 5_000_000))
    palette = {0: (255, 0, 0, 255), 1: (0, 255, 0, 255), 2: (0, 0, 255, 255), 3: (9, 9, 9, 255)}
    with rasterio.open(path, "r+") as dst:
        dst.write_colormap(1, palette)
    pixels = np.asarray(read_tile(path, Window(0, 0, 4, 3)))
    np.testing.assert_array_equal(pixels[1], [palette[i][:3] for i in range(4)])

    ramp = np.tile(np.linspace(1000, 5000, 101).astype(np.uint16), (3, 10, 1))  # values up the columns
    path = write_raster(tmp_path / "u16.tif", ramp, Affine(1.0, 0, 500_000, 0, -1.0, 5_000_000))
    row = np.asarray(read_tile(path, Window(0, 0, 101, 10)))[5, :, 0].astype(int)
    assert (row[:3] == 0).all() and (row[-3:] == 255).all()  # beyond the 2nd / 98th percentile: clipped
    assert (np.diff(row) >= 0).all() and abs(row[50] - 127) <= 1


def test_read_tile_sees_a_rewritten_raster(tmp_path):
    path = utm_raster(tmp_path / "w.tif")
    before = np.asarray(read_tile(path, Window(0, 0, 8, 8))).copy()
    data = np.zeros((3, 160, 200), np.uint8)
    write_raster(path, data, Affine(1.0, 0, 500_000, 0, -1.0, 5_000_000))
    stat = path.stat()
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))  # clocks may not have ticked
    assert before.any() and not np.asarray(read_tile(path, Window(0, 0, 8, 8))).any()
    geotiff.close_rasters()


def read_in_child(path: Path) -> tuple[int, int, list]:
    before = len(geotiff._cache())  # the parent's open handles must not be visible here
    return os.getpid(), before, np.asarray(read_tile(path, Window(0, 0, 8, 8))).tolist()


def test_handles_are_per_process_and_thread(tmp_path):
    path = utm_raster(tmp_path / "h.tif")
    expected = np.asarray(read_tile(path, Window(0, 0, 8, 8))).tolist()
    assert len(geotiff._cache()) == 1
    with multiprocessing.get_context("fork").Pool(1) as pool:
        pid, before, pixels = pool.apply(read_in_child, (path,))
    assert pid != os.getpid() and before == 0 and pixels == expected
    readers = [geotiff._reader(path.resolve())]
    thread = threading.Thread(target=lambda: readers.append(geotiff._reader(path.resolve())))
    thread.start()
    thread.join()
    assert readers[0] is geotiff._reader(path.resolve()) and readers[1] is not readers[0]
    readers[1].close()
    geotiff.close_rasters()
    assert len(geotiff._cache()) == 0


def test_bad_parameters_are_refused(tmp_path):
    path = utm_raster(tmp_path / "t.tif", width=100, height=80)
    for kwargs, message in [
        ({"tile_size_m": 0.0}, "tile_size_m"),
        ({"tile_size_m": math.nan}, "tile_size_m"),
        ({"stride_m": -5.0}, "stride_m"),
        ({"scales": ()}, "scales"),
        ({"scales": (1.0, -1.0)}, "scales"),
        ({"scales": (1.0, 1.0)}, "repeat"),
        ({"scales": (1.0, 1.0000001)}, "repeat"),  # both would be named "@s1"
        ({"max_nodata": 1.5}, "max_nodata"),
        ({"tile_size_m": 90.0}, "larger than the raster"),  # 90 px tall, 80 px raster
        ({"tile_size_m": 30.0, "scales": (1.0, 3.0)}, r"scale 3.*larger than the raster"),
        ({"tile_size_m": 0.2}, "smaller than a pixel"),
        ({"stride_m": 0.4}, "smaller than a pixel"),
    ]:
        args = {"tile_size_m": 20.0, "stride_m": 10.0} | kwargs
        with pytest.raises(GeoTiffError, match=message):
            plan_tiles(path, **args)
    with pytest.raises(GeoTiffError, match="outside"):
        read_tile(path, Window(90, 0, 20, 20))
    with pytest.raises(GeoTiffError, match="positive"):
        read_tile(path, Window(0, 0, 20, 20), size=0)


def test_unusable_rasters_are_refused(tmp_path):
    rgb = np.full((3, 40, 40), 9, np.uint8)
    north_up = Affine(1.0, 0, 500_000, 0, -1.0, 5_000_000)
    (tmp_path / "text.tif").write_text("not a raster")
    cases = [
        (tmp_path / "absent.tif", "no such file"),
        (tmp_path / "text.tif", "not a readable raster"),
        (write_raster(tmp_path / "plain.tif", rgb, None, crs=None), "not georeferenced"),
        (write_raster(tmp_path / "nocrs.tif", rgb, north_up, crs=None), "no CRS"),
        (
            write_raster(tmp_path / "deg.tif", rgb, Affine(1e-4, 0, 8.0, 0, -1e-4, 47.0), crs="EPSG:4326"),
            "geographic",
        ),
        (write_raster(tmp_path / "two.tif", rgb[:2], north_up), "2 band"),
    ]
    for path, message in cases:
        with pytest.raises(GeoTiffError, match=message) as error:
            plan_tiles(path, 10.0, 10.0)
        assert path.name in str(error.value)
    with pytest.raises(GeoTiffError, match="2 band"):
        read_tile(tmp_path / "two.tif", Window(0, 0, 4, 4))
