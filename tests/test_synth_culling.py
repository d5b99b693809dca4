"""View culling in asa-synth: a view looks only at the cells its frustum may reach, and must draw exactly what
testing every building part and tree crown of the world draws (buildings cut by the image edge included)."""

import math
from pathlib import Path

import numpy as np
import pytest

from synth import SynthConfig, View, load_world, look_at, render_view, satellite_view
from synth import extrude as X
from synth.camera import Look, drone_views
from synth.render import SUPERSAMPLE
from synth.scene import TILE_FOOTPRINT_M

SEED, PLACES, SIZE = 11, 12, 64


@pytest.fixture(scope="module")
def world():
    return load_world(
        SynthConfig(out=Path("."), seed=SEED, train_locations=PLACES, test_locations=0, distractors=0)
    )


def exact_visible(world, camera) -> tuple[np.ndarray, np.ndarray]:
    """Parts and crowns the exact tests keep when they test the whole world (no culling)."""
    shading = X._Shading(world, camera, Look())
    parts = X._SeenPrisms.project(world.prisms, X.geometry(world), camera, shading).parts
    return parts, X._visible_trees(world.trees, camera)[0]


def straddles(world, camera, parts: np.ndarray) -> bool:
    """Whether some kept part reaches beyond the image edge (the risky case for culling)."""
    prisms = world.prisms
    for p in parts:
        foot = prisms.footprint(p)
        pts = np.vstack(
            [np.column_stack([foot, np.full(len(foot), z)]) for z in (prisms.z0[p], prisms.z1[p])]
        )
        uv, _ = camera.project(pts)
        if uv.min() < 0 or uv.max() > camera.size:
            return True
    return False


def random_camera(world, rng: np.random.Generator):
    """A drone-like camera anywhere over the world (edges included) looking somewhere, or a satellite tile."""
    west, south, east, north = world.info["extent_m"]
    x, y = rng.uniform(west, east), rng.uniform(south, north)
    if rng.random() < 0.3:
        loc = world.locations[0].__class__("0000", "train", x, y, 0.0)
        return satellite_view(SEED, loc, SIZE, TILE_FOOTPRINT_M / SIZE).camera.scaled(SUPERSAMPLE)
    heading, reach = rng.uniform(0, 2 * math.pi), rng.uniform(20, 400)
    position = np.array([x, y, rng.uniform(20, 200)])
    target = np.array([x + reach * math.sin(heading), y + reach * math.cos(heading), rng.uniform(0, 30)])
    camera = look_at(position, target, rng.uniform(40, 80), SIZE, rng.normal(0, 10))
    return camera.scaled(SUPERSAMPLE)


def test_culling_keeps_every_part_and_crown_a_view_can_see(world):
    grid, rng = X.cells(world), np.random.default_rng(0)
    culled = straddling = 0
    for _ in range(80):
        camera = random_camera(world, rng)
        planes = X.view_planes(camera)
        parts, crowns = exact_visible(world, camera)
        kept_parts, kept_trees = grid.parts.select(planes), grid.trees.select(planes)
        assert np.isin(parts, kept_parts).all() and np.isin(crowns, kept_trees).all()
        assert np.all(np.diff(kept_parts) > 0) and np.all(np.diff(kept_trees) > 0)
        culled += len(kept_parts) < len(world.prisms) and len(kept_trees) < len(world.trees)
        straddling += straddles(world, camera, parts)
    assert culled > 60 and straddling > 40  # the test exercises both


def edge_views(world) -> list[View]:
    """Views whose edges cut buildings: a satellite tile shifted half a tile off its place (the edge runs
    through the target block), drone views aimed beside the target, one from the world's corner outward."""
    loc = world.locations[0]
    shifted = loc.__class__(loc.id, loc.split, loc.east + TILE_FOOTPRINT_M / 2, loc.north, loc.target_top)
    views = [satellite_view(SEED, shifted, SIZE, TILE_FOOTPRINT_M / SIZE)]
    for view in drone_views(SEED, loc, 3, SIZE):
        aim = np.array([loc.east + 40.0, loc.north - 25.0, 5.0])
        views.append(View(look_at(view.camera.position, aim, 50.0, SIZE, 3.0), view.look))
    west, south, _, _ = world.info["extent_m"]
    corner = look_at(np.array([west + 60, south + 60, 90.0]), np.array([west - 200, south, 0.0]), 60.0, SIZE)
    return [*views, View(corner, views[1].look)]


def test_culled_views_are_the_same_pixels_as_testing_everything(world, monkeypatch):
    loc = world.locations[0]
    patch = world.patch(loc)
    views = edge_views(world)
    culled = [render_view(world, patch, v, mask=True) for v in views]
    monkeypatch.setattr(X, "view_planes", lambda camera: np.zeros((0, 4)))  # every cell: the full path
    full = [render_view(world, patch, v, mask=True) for v in views]
    for (image, cover), (image_full, cover_full) in zip(culled, full, strict=True):
        assert np.array_equal(np.asarray(image), np.asarray(image_full))
        assert np.array_equal(cover, cover_full)
    monkeypatch.undo()
    for view in views[:4]:
        camera = view.camera.scaled(SUPERSAMPLE)
        parts, _ = exact_visible(world, camera)
        assert straddles(world, camera, parts)
        assert len(X.cells(world).parts.select(X.view_planes(camera))) < len(world.prisms)
    assert any(c.any() for _, c in culled)
