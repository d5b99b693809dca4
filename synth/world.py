"""A world: its geo frame, 3-D content, ground raster and the locations of the benchmark.

``build_world`` makes a procedural city from a seed; ``synth.raster.raster_world`` wraps a real
GeoTIFF (flat ground, no buildings). Both give a :class:`World` that the renderer and the writer use alike.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from synth import scene as S
from synth.city import plan_city
from synth.geo import LocalFrame
from synth.paint import paint_ground
from synth.scene import GroundPatch, Location, Prisms, SynthError, Trees

if TYPE_CHECKING:
    from synth.raster import RasterSource

MAX_ID = 10_000  # ids are 4-digit strings for up to this many locations...
MAX_LOCATIONS = 100_000  # ...and 5-digit ones beyond, up to this many
IDS, ORIGIN = 401, 402
# Rough boxes (lat_min, lat_max, lon_min, lon_max) over inhabited land, so origins look plausible.
LAND = (
    (43.0, 54.0, -1.0, 24.0),
    (52.0, 57.0, 30.0, 48.0),
    (33.0, 42.0, -90.0, -77.0),
    (34.0, 46.0, -121.0, -106.0),
    (43.0, 48.0, -80.0, -72.0),
    (18.0, 23.0, -103.0, -97.0),
    (-24.0, -12.0, -51.0, -41.0),
    (-37.0, -31.0, -65.0, -58.0),
    (6.0, 12.0, 3.0, 12.0),
    (-33.0, -26.0, 18.0, 30.0),
    (37.0, 40.0, 28.0, 40.0),
    (12.0, 28.0, 74.0, 86.0),
    (24.0, 39.0, 104.0, 119.0),
    (33.0, 36.5, 133.0, 140.0),
    (-37.0, -28.0, 141.0, 152.0),
)


@dataclass
class World:
    """Everything a view needs. ``ground`` is the whole painted raster (procedural worlds); raster
    worlds leave it ``None`` and cut a patch per location from ``source`` instead."""

    frame: LocalFrame
    prisms: Prisms
    trees: Trees
    sun: tuple[float, float]
    locations: list[Location]
    kind: str
    ground: GroundPatch | None = None
    source: RasterSource | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def patch(self, location: Location) -> GroundPatch:
        """The ground around ``location`` (at least ``VIEW_RADIUS_M`` on every side)."""
        if self.ground is not None:
            return self.ground
        return self.source.patch(self.frame, location.east, location.north, S.VIEW_RADIUS_M)

    def with_height_scale(self, scale: float) -> World:
        """For experiments: the same world with building heights scaled (its ground, shadows included,
        is kept; ``build_world(height_scale=...)`` repaints them)."""
        return dataclasses.replace(self, prisms=self.prisms.with_height_scale(scale))

    def metadata(self) -> dict[str, Any]:
        """The ``world`` entry of synth.json: kind, origin, CRS, sun and the builder's own facts."""
        return {
            "kind": self.kind,
            "origin_lat": self.frame.lat0,
            "origin_lon": self.frame.lon0,
            "crs": self.frame.proj4,
            "sun_azimuth_deg": round(self.sun[0], 6),
            "sun_elevation_deg": round(self.sun[1], 6),
            **self.info,
        }


def assign_ids(seed: int, n_train: int, n_test: int, n_distractors: int) -> list[tuple[str, str]]:
    """(id, split) per location: train ids 0000.. in order, then test and distractor ids interleaved and
    scattered over a range twice their number (non-contiguous, like University-1652's). Ids have 4 digits,
    5 in sets of more than ``MAX_ID`` locations (one width per set, so names sort like numbers)."""
    total = n_train + n_test + n_distractors
    if min(n_train, n_test, n_distractors) < 0:
        raise SynthError("location counts must be >= 0")
    if total > MAX_LOCATIONS:
        raise SynthError(f"at most {MAX_LOCATIONS} locations fit 5-digit ids, asked for {total}")
    top, digits = (MAX_ID, 4) if total <= MAX_ID else (MAX_LOCATIONS, 5)
    rng = np.random.default_rng([seed, IDS])
    others = n_test + n_distractors
    pool = np.arange(n_train, min(top, n_train + 2 * others))
    picked = np.sort(rng.choice(pool, others, replace=False)) if others else np.zeros(0, np.int64)
    is_test = np.zeros(others, bool)
    is_test[rng.permutation(others)[:n_test]] = True
    ids = [(f"{i:0{digits}d}", "train") for i in range(n_train)]
    split = ["test" if t else "distractor" for t in is_test]
    return ids + [(f"{k:0{digits}d}", s) for k, s in zip(picked, split, strict=True)]


def random_origin(seed: int) -> tuple[float, float]:
    """A seed-dependent (lat, lon) somewhere plausible on land, rounded to 1e-6 degrees."""
    rng = np.random.default_rng([seed, ORIGIN])
    lat0, lat1, lon0, lon1 = LAND[int(rng.integers(len(LAND)))]
    return round(float(rng.uniform(lat0, lat1)), 6), round(float(rng.uniform(lon0, lon1)), 6)


def build_world(
    seed: int,
    n_train: int,
    n_test: int,
    n_distractors: int,
    *,
    height_scale: float = 1.0,
    min_half_m: float = 0.0,
) -> World:
    """The procedural world of ``seed`` with its locations (``height_scale`` 0 gives a flat city), at least
    ``min_half_m`` metres from its origin to each edge (room for flights; the locations spread over it)."""
    ids = assign_ids(seed, n_train, n_test, n_distractors)
    plan = plan_city(seed, len(ids), height_scale, min_half_m)
    west, _, _, north = plan.extent
    ground = GroundPatch.from_image(paint_ground(plan, seed), west, north, S.TEXTURE_RES_M)
    locations = [
        Location(i, split, e, n, top) for (i, split), (e, n, top) in zip(ids, plan.sites, strict=True)
    ]
    info = {"extent_m": [round(v, 3) for v in plan.extent], "texture_resolution_m": S.TEXTURE_RES_M}
    frame = LocalFrame(*random_origin(seed))
    return World(frame, plan.prisms, plan.trees, plan.sun, locations, "procedural", ground, None, info)
