"""locate.verify: SIFT + RANSAC homography of a query against an orthophoto window (OpenCV)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import rasterio

from locate.verify import MIN_INLIERS, verify
from tests.support.shared_data import shared_path

cv2 = pytest.importorskip("cv2", reason="OpenCV (the [refine] extra) is not installed")


def read_rgb(name: str) -> np.ndarray:
    with rasterio.open(shared_path(f"geotiff/{name}")) as raster:
        return np.ascontiguousarray(raster.read([1, 2, 3]).transpose(1, 2, 0))


def similarity(angle_deg: float, scale: float, tx: float, ty: float) -> np.ndarray:
    """Query pixels -> reference pixels: rotate and scale about the origin, then shift."""
    c, s = scale * math.cos(math.radians(angle_deg)), scale * math.sin(math.radians(angle_deg))
    return np.array([[c, -s, tx], [s, c, ty], [0, 0, 1.0]])


@pytest.fixture(scope="module")
def orthophoto() -> np.ndarray:
    return read_rgb("lausanne_1091-322_00.tif")  # 875 x 600 px at 0.5 m, Lausanne city


def test_a_rotated_rescaled_crop_is_found_where_it_was_cut(orthophoto):
    truth = similarity(25.0, 1.25, 330.0, 120.0)
    query = cv2.warpPerspective(orthophoto, truth, (256, 256), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
    query = np.clip(query.astype(np.float32) * 0.85 + 12, 0, 255).astype(np.uint8)  # another exposure
    result = verify(query, orthophoto)
    assert result.succeeded and result.inliers >= 3 * MIN_INLIERS, result.inliers
    centre = (255 / 2, 255 / 2)
    expected = truth @ np.array([*centre, 1.0])
    found = np.array(result.map(*centre))
    assert np.linalg.norm(found - expected[:2] / expected[2]) < 1.5  # pixels of 0.5 m


def test_an_unrelated_orthophoto_does_not_verify(orthophoto):
    query = cv2.warpPerspective(
        orthophoto, similarity(0, 1.0, 300, 100), (256, 256), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR
    )
    elsewhere = read_rgb("pix4d_alpha_nodata.tif")  # a rice-field mosaic on another continent
    right, wrong = verify(query, orthophoto), verify(query, elsewhere)
    assert right.succeeded
    assert not wrong.succeeded and wrong.inliers < right.inliers / 5, (wrong.inliers, right.inliers)


def test_a_featureless_query_reports_no_homography():
    flat = np.full((128, 128, 3), 120, np.uint8)
    result = verify(flat, flat)
    assert result.homography is None and not result.succeeded
    with pytest.raises(ValueError, match="no homography"):
        result.map(1, 1)
