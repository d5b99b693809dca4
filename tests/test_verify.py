"""locate.verify: a query against an orthophoto window, by each matcher (SIFT, and the learned ones where
installed): RANSAC homography, plausibility, the query's centre in the reference."""

from __future__ import annotations

import numpy as np
import pytest
import rasterio

from locate.matchers import matcher_named
from locate.verify import MIN_INLIERS, SiftMatcher, verify
from tests.support.ground import centre_error, cut, similarity
from tests.support.matchers import learned
from tests.support.shared_data import shared_path

cv2 = pytest.importorskip("cv2", reason="OpenCV (the [refine] extra) is not installed")
MATCHERS = ["sift", pytest.param("aliked", marks=learned)]


def read_rgb(name: str) -> np.ndarray:
    with rasterio.open(shared_path(f"geotiff/{name}")) as raster:
        return np.ascontiguousarray(raster.read([1, 2, 3]).transpose(1, 2, 0))


@pytest.fixture(scope="module")
def orthophoto() -> np.ndarray:
    return read_rgb("lausanne_1091-322_00.tif")  # 875 x 600 px at 0.5 m, Lausanne city


@pytest.mark.parametrize("name", MATCHERS)
def test_a_rotated_rescaled_crop_is_found_where_it_was_cut(orthophoto, name):
    matcher = matcher_named(name)
    truth = similarity(25.0, 1.25, 330.0, 120.0)
    query = np.clip(cut(orthophoto, truth).astype(np.float32) * 0.85 + 12, 0, 255).astype(
        np.uint8
    )  # exposure
    result = verify(query, orthophoto, matcher, heading_deg=25.0)
    assert result.succeeded and result.inliers >= 3 * matcher.min_inliers, result.inliers
    assert result.matcher == name and result.confidence > 0.9
    assert centre_error(result, truth) < 1.5  # pixels of 0.5 m


@pytest.mark.parametrize("name", MATCHERS)
def test_an_unrelated_orthophoto_does_not_verify(orthophoto, name):
    matcher = matcher_named(name)
    query = cut(orthophoto, similarity(0, 1.0, 300, 100))
    elsewhere = read_rgb("pix4d_alpha_nodata.tif")  # a rice-field mosaic on another continent
    right, wrong = verify(query, orthophoto, matcher, 0.0), verify(query, elsewhere, matcher, 0.0)
    assert right.succeeded
    assert not wrong.succeeded and wrong.inliers < right.inliers / 5, (wrong.inliers, right.inliers)
    assert wrong.confidence < 0.5 < right.confidence


def test_a_featureless_query_reports_no_homography():
    flat = np.full((128, 128, 3), 120, np.uint8)
    result = verify(flat, flat, SiftMatcher())
    assert result.homography is None and not result.succeeded and result.confidence == 0.0
    assert result.min_inliers == MIN_INLIERS
    with pytest.raises(ValueError, match="no homography"):
        result.map(1, 1)


def test_the_outline_is_the_query_corners_through_the_homography(orthophoto):
    truth = similarity(0, 1.0, 300, 100)
    result = verify(cut(orthophoto, truth), orthophoto, SiftMatcher())
    corners = np.array(result.outline())
    expected = np.array([[300, 100], [555, 100], [555, 355], [300, 355]], np.float64)
    assert np.abs(corners - expected).max() < 2.0
