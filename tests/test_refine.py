"""locate.refine and index.geotiff.read_ground: a query placed in metres by verification against the
gallery's own pixels, on a real orthophoto (../shared/data/geotiff)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import rasterio
from PIL import Image
from pyproj import Geod

from index.geotiff import GeoTiffError, plan_tiles, read_ground
from locate.references import reference_of
from locate.refine import refine_candidates
from tests.support.shared_data import shared_path

cv2 = pytest.importorskip("cv2", reason="OpenCV (the [refine] extra) is not installed")
GEOD = Geod(ellps="WGS84")
ORTHO = "geotiff/lausanne_1091-322_00.tif"  # 875 x 600 px at 0.5 m, EPSG:2056, north-up


def metres(lat0: float, lon0: float, lat1: float, lon1: float) -> float:
    return float(GEOD.inv(lon0, lat0, lon1, lat1)[2])


def lonlat_of_pixel(path, x: float, y: float) -> tuple[float, float]:
    """WGS-84 of a pixel centre (OpenCV convention), straight from the raster's transform."""
    from pyproj import Transformer

    with rasterio.open(path) as src:
        east, north = src.transform @ (x + 0.5, y + 0.5)
        to = Transformer.from_crs(src.crs.to_wkt(), "EPSG:4326", always_xy=True)
    return to.transform(east, north)


def drone_like_query(path, centre_px: tuple[float, float], angle_deg: float = 25.0, scale: float = 1.2):
    """A 256 px view of the orthophoto whose centre is `centre_px`: rotated, rescaled, re-exposed."""
    with rasterio.open(path) as src:
        ortho = np.ascontiguousarray(src.read([1, 2, 3]).transpose(1, 2, 0))
    c, s = scale * math.cos(math.radians(angle_deg)), scale * math.sin(math.radians(angle_deg))
    linear = np.array([[c, -s], [s, c]])
    shift = np.asarray(centre_px) - linear @ np.array([127.5, 127.5])
    query_to_ortho = np.vstack([np.hstack([linear, shift[:, None]]), [0, 0, 1]])
    query = cv2.warpPerspective(
        ortho, query_to_ortho, (256, 256), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR
    )
    return np.clip(query.astype(np.float32) * 0.85 + 12, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def tiles():
    return plan_tiles(shared_path(ORTHO), tile_size_m=100, stride_m=50)  # 200 px tiles every 100 px


def test_read_ground_returns_the_pixels_around_a_point_with_their_positions():
    path = shared_path(ORTHO)
    lon, lat = lonlat_of_pixel(path, 400, 300)
    patch = read_ground(path, lat, lon, half_m=50)
    assert patch.image.shape == (200, 200, 3) and patch.image.dtype == np.uint8
    plon, plat = patch.lonlat(99.5, 99.5)  # the patch's middle is the raster's pixel (400, 300)
    assert metres(lat, lon, plat, plon) < 0.36  # half a 0.5 m pixel each way: windows start on whole pixels
    with rasterio.open(path) as src:
        col, row = (round(v) for v in ~src.transform @ (patch.transform.c, patch.transform.f))
        assert abs(col - 300) <= 1 and abs(row - 200) <= 1
        window = src.read([1, 2, 3])[:, row : row + 200, col : col + 200].transpose(1, 2, 0)
    assert np.array_equal(patch.image, window)  # the raster's own pixels, where the transform says
    lon, lat = lonlat_of_pixel(path, 10, 10)
    rows, cols, _ = read_ground(path, lat, lon, half_m=50).image.shape  # clipped at the corner:
    assert 110 <= rows <= 111 and 110 <= cols <= 111  # 10.5 + 100 px, to the nearest pixel edge
    with pytest.raises(GeoTiffError, match="outside the raster"):
        read_ground(path, lat + 0.01, lon, half_m=50)


def test_verification_reranks_the_candidates_and_places_the_query_in_metres(tiles):
    path = shared_path(ORTHO)
    centre_px = (530.0, 260.0)
    query = drone_like_query(path, centre_px)
    lon, lat = lonlat_of_pixel(path, *centre_px)
    by_distance = sorted(tiles, key=lambda r: metres(lat, lon, r.lat, r.lon))
    right, wrong = by_distance[0], by_distance[-1]  # the tile around the point, the farthest one
    result = refine_candidates(query, [wrong, right], [0.9, 0.8], temperature=0.05)
    assert result.verified and result.order == (1, 0)
    assert metres(lat, lon, result.lat, result.lon) < 1.0  # two pixels of 0.5 m
    assert metres(lat, lon, right.lat, right.lon) > 5.0  # the tile centre alone is farther off
    assert 5.0 < result.radius_m < 20.0


def test_nothing_verifies_falls_back_to_the_top_candidate(tiles):
    query = np.full((256, 256, 3), 128, np.uint8)  # featureless
    result = refine_candidates(query, tiles[:3], [0.9, 0.8, 0.7], temperature=0.05)
    assert not result.verified and result.order == (0, 1, 2)
    assert (result.lat, result.lon) == (tiles[0].lat, tiles[0].lon)
    assert result.radius_m > 0


def test_a_north_up_tile_image_with_a_footprint_is_verified_too(tmp_path, tiles):
    path = shared_path(ORTHO)
    centre_px = (330.0, 330.0)
    lon, lat = lonlat_of_pixel(path, *centre_px)
    tile = min(tiles, key=lambda r: metres(lat, lon, r.lat, r.lon))
    w = tile.window
    with rasterio.open(path) as src:
        pixels = src.read(
            [1, 2, 3], window=((w.row_off, w.row_off + w.height), (w.col_off, w.col_off + w.width))
        )
    Image.fromarray(pixels.transpose(1, 2, 0)).save(tmp_path / "tile.png")
    as_image = replace(tile, source="images", path=str(tmp_path / "tile.png"), window=None, extra={})
    assert reference_of(as_image) is not None
    assert reference_of(replace(as_image, footprint=None)) is None  # nothing places its pixels
    query = drone_like_query(path, centre_px, angle_deg=-15.0, scale=0.9)
    result = refine_candidates(query, [as_image], [0.9], temperature=0.05)
    assert result.verified and metres(lat, lon, result.lat, result.lon) < 1.5
