"""Local metric planes: positions in ground metres around a point (an azimuthal equidistant projection on
WGS-84), and where a camera stands that sees a given ground point at its image centre."""

from __future__ import annotations

import functools
import math

import numpy as np
from pyproj import Geod, Transformer

GEOD = Geod(ellps="WGS84")


@functools.lru_cache(maxsize=64)
def local_plane(lat: float, lon: float) -> tuple[Transformer, Transformer]:
    """Forward (lon, lat -> x, y metres) and inverse transformers of the plane centred on (lat, lon); made
    once per centre (14 ms each; a live track over a large gallery makes a plane every frame around the
    same centre). pyproj's transformers are thread-safe from 3.1 on."""
    aeqd = f"+proj=aeqd +lat_0={lat!r} +lon_0={lon!r} +datum=WGS84 +units=m +no_defs"
    return (
        Transformer.from_crs("EPSG:4326", aeqd, always_xy=True),
        Transformer.from_crs(aeqd, "EPSG:4326", always_xy=True),
    )


class Plane:
    """A local azimuthal-equidistant plane (metres) around a set of positions [N, 2] (lat, lon), and
    those positions in it (`states`, [N, 2] east, north)."""

    def __init__(
        self, latlon: np.ndarray, centre: tuple[float, float] | None = None, states: np.ndarray | None = None
    ) -> None:
        """Centred on `centre` (lat, lon), else on the positions' mean: the tracks of one large gallery
        share its centre, so that their states' coordinates do not move when the states do. `states`: the
        positions already in this plane, when known (a live track's held states, carried frame to frame)."""
        lat, lon = centre if centre is not None else (float(latlon[:, 0].mean()), float(latlon[:, 1].mean()))
        self.centre = (lat, lon)
        self._forward, self._inverse = local_plane(lat, lon)
        self.states = self.from_latlon(latlon) if states is None else states

    @property
    def spacing_m(self) -> float:
        """The median distance from a position to its nearest other one (the gallery's stride); 0 for one."""
        if len(self.states) < 2:
            return 0.0
        sample = self.states[:: max(1, len(self.states) // 500)]  # 500 positions are enough for a median
        d = np.linalg.norm(sample[:, None, :] - self.states[None, :, :], axis=2)
        d[d == 0] = np.inf
        return float(np.median(d.min(axis=1)))

    def from_latlon(self, latlon: np.ndarray) -> np.ndarray:
        """[n, 2] (lat, lon) -> [n, 2] (east, north) metres."""
        return np.stack(self._forward.transform(latlon[:, 1], latlon[:, 0]), axis=1)

    def point(self, lat: float, lon: float) -> np.ndarray:
        """One position in the plane: [2] (east, north) metres."""
        return self.from_latlon(np.array([[lat, lon]]))[0]

    def to_latlon(self, points: np.ndarray) -> np.ndarray:
        """[n, 2] (east, north) metres -> [n, 2] (lat, lon)."""
        lon, lat = self._inverse.transform(points[:, 0], points[:, 1])
        return np.stack([np.asarray(lat), np.asarray(lon)], axis=1)


def camera_position(
    lat: float, lon: float, altitude_m: float, heading_deg: float, pitch_deg: float
) -> tuple[float, float]:
    """Where a camera stands (lat, lon) that sees the ground point (lat, lon) at its image centre from
    `altitude_m` above the ground, looking along `heading_deg` (clockwise from north), `pitch_deg` below
    the horizon (90: straight down): `altitude / tan(pitch)` metres back along the heading."""
    if not (altitude_m >= 0 and 0 < pitch_deg <= 90):
        raise ValueError("need altitude_m >= 0 and 0 < pitch_deg <= 90")
    back_m = altitude_m / math.tan(math.radians(pitch_deg)) if pitch_deg < 90 else 0.0
    lon2, lat2, _ = GEOD.fwd(lon, lat, (heading_deg + 180.0) % 360.0, back_m)
    return float(lat2), float(lon2)
