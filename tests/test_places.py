"""A large gallery's positions in memory (`locate.places`): the items near points against brute force in
the plane, and the gallery's stride."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from index.errors import IndexConfigError
from index.records import GalleryRecord
from index.store import GalleryTable, write_gallery
from locate.places import GalleryPlaces
from locate.plane import Plane

CENTRE = (46.5, 7.5)


def places_of(metres: np.ndarray, unplaced: int = 0, cell_m: float = 50.0) -> GalleryPlaces:
    """Places of items at `metres` [n, 2] in the plane around CENTRE, ids 0..n-1, and `unplaced` items
    without a position after them."""
    latlon = Plane(np.zeros((0, 2)), CENTRE).to_latlon(metres)
    return GalleryPlaces(np.arange(len(metres)), latlon, len(metres) + unplaced, CENTRE, cell_m)


def test_the_items_near_points_are_those_within_the_margin_and_no_farther_than_its_cells():
    rng = np.random.default_rng(3)
    metres = rng.uniform(-3000, 3000, (4000, 2))
    places = places_of(metres, unplaced=5)
    np.testing.assert_allclose(places.metres[:4000], metres, atol=1e-6)  # projected back where they were
    assert np.isnan(places.metres[4000:]).all() and np.isnan(places.latlon[4000:]).all()
    cases = ((rng.uniform(-3000, 3000, (7, 2)), 150.0), (metres[:40], 120.0), (metres[:1], 40.0))
    for points, margin in cases:
        found = places.ids_near(points, margin)
        assert np.all(np.diff(found) > 0) and found.max() < 4000  # sorted, unique, only the placed
        d = np.linalg.norm(metres[:, None, :] - points[None], axis=2).min(axis=1)
        assert set(np.flatnonzero(d <= margin)) <= set(found.tolist())  # every item within the margin
        reach = (math.ceil(margin / 50.0) + 1) * 50.0 * math.sqrt(2)  # the corner of the farthest cell
        assert d[found].max() <= reach and len(found) < len(metres)
    assert len(places.ids_near(np.array([[9000.0, 9000.0]]), 150.0)) == 0  # nothing there
    assert len(places.ids_near(np.zeros((0, 2)), 150.0)) == 0


def test_the_stride_is_the_nearest_neighbours_median_distance():
    east, north = np.meshgrid(np.arange(60) * 35.0, np.arange(50) * 35.0)
    grid = np.stack([east.ravel(), north.ravel()], axis=1) - 1000.0
    assert places_of(grid).spacing_m() == pytest.approx(35.0, abs=0.01)
    apart = np.array([[0.0, 0.0], [5000.0, 0.0]])  # nothing within MAX_SPACING_M of either
    assert places_of(apart).spacing_m() == 400.0


def test_a_gallery_without_positions_has_no_places(tmp_path):
    write_gallery(tmp_path / "g.sqlite", [GalleryRecord(f"p{i}", "images", f"/{i}.jpg") for i in range(2)])
    index = SimpleNamespace(table=GalleryTable(tmp_path / "g.sqlite"), __len__=lambda: 2)
    with pytest.raises(IndexConfigError, match="no gallery item has a position"):
        GalleryPlaces.of(index)
