"""A position in metres from the ranked tiles of one query: a posterior over the candidates and its centre.

The posterior is the softmax of the candidates' cosine scores at a temperature fitted on queries with known
answers (`calibrate_temperature`). Its weighted centre is computed in a local azimuthal equidistant plane
around the best candidate, so metres are ground metres. The uncertainty radius holds ~95% of the mass of an
isotropic Gaussian with the posterior's mean squared spread, where each candidate adds its own spread (a
position anywhere in a square tile of side s: s^2 / 6) to its distance from the centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pyproj import Geod, Transformer

R95 = math.sqrt(-2 * math.log(0.05) / 2)  # radius of 95% mass of a 2-D Gaussian, per sqrt(E[d^2])
GEOD = Geod(ellps="WGS84")
TEMPERATURES = np.geomspace(1e-3, 1.0, 61)  # the calibration grid of softmax temperatures (cosine units)
# The demo model's, in cosine units: fitted by bench/tracking.py on flights over its first training world
# (0.0447); fit one for another model or gallery on a flight with ground truth (asa-track --fit-temperature).
DEFAULT_TEMPERATURE = 0.045


@dataclass(frozen=True)
class PositionEstimate:
    lat: float
    lon: float
    radius_m: float  # ~95% of the posterior mass lies within this distance of (lat, lon)
    weights: tuple[float, ...]  # the posterior of each candidate, in the order given


def posterior(scores: np.ndarray, temperature: float) -> np.ndarray:
    """Softmax of `scores / temperature` along the last axis (numerically stable)."""
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    z = np.asarray(scores, dtype=np.float64) / temperature
    z = np.exp(z - z.max(axis=-1, keepdims=True))
    return z / z.sum(axis=-1, keepdims=True)


def local_plane(lat: float, lon: float) -> tuple[Transformer, Transformer]:
    """Forward (lon, lat -> x, y metres) and inverse transformers of the plane centred on (lat, lon)."""
    aeqd = f"+proj=aeqd +lat_0={lat!r} +lon_0={lon!r} +datum=WGS84 +units=m +no_defs"
    return (
        Transformer.from_crs("EPSG:4326", aeqd, always_xy=True),
        Transformer.from_crs(aeqd, "EPSG:4326", always_xy=True),
    )


def weighted_position(
    lats: np.ndarray, lons: np.ndarray, weights: np.ndarray, tile_sides_m: np.ndarray | None = None
) -> PositionEstimate:
    """The weighted centre of candidate positions (the first one anchors the plane) and its radius."""
    lats, lons, weights = (np.asarray(v, dtype=np.float64) for v in (lats, lons, weights))
    if not (len(lats) == len(lons) == len(weights) > 0):
        raise ValueError("need as many latitudes, longitudes and weights, at least one")
    weights = weights / weights.sum()
    forward, inverse = local_plane(float(lats[0]), float(lons[0]))
    x, y = forward.transform(lons, lats)
    cx, cy = float(weights @ x), float(weights @ y)
    spread = (np.asarray(x) - cx) ** 2 + (np.asarray(y) - cy) ** 2
    if tile_sides_m is not None:
        spread = spread + np.asarray(tile_sides_m, dtype=np.float64) ** 2 / 6
    lon, lat = inverse.transform(cx, cy)
    radius = R95 * math.sqrt(float(weights @ spread))
    return PositionEstimate(float(lat), float(lon), radius, tuple(float(w) for w in weights))


def calibrate_temperature(scores: np.ndarray, truth: np.ndarray) -> float:
    """The grid temperature that maximises the mean log posterior of the true candidate.

    `scores` [queries, k]: each query's top-k cosine scores; `truth` [queries]: the index of a true
    candidate in that row, -1 when none of the k is right (such queries cannot inform the fit and are
    left out)."""
    scores, truth = np.asarray(scores, dtype=np.float64), np.asarray(truth)
    known = truth >= 0
    if not known.any():
        raise ValueError("no query has its true candidate among its top-k: nothing to calibrate on")
    scores, truth = scores[known], truth[known]
    rows = np.arange(len(truth))
    likelihood = [np.log(posterior(scores, t)[rows, truth] + 1e-300).mean() for t in TEMPERATURES]
    return float(TEMPERATURES[int(np.argmax(likelihood))])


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


class Plane:
    """A local azimuthal-equidistant plane (metres) around a set of positions [N, 2] (lat, lon), and
    those positions in it (`states`, [N, 2] east, north)."""

    def __init__(self, latlon: np.ndarray) -> None:
        self._forward, self._inverse = local_plane(float(latlon[:, 0].mean()), float(latlon[:, 1].mean()))
        self.states = self.from_latlon(latlon)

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

    def to_latlon(self, points: np.ndarray) -> np.ndarray:
        """[n, 2] (east, north) metres -> [n, 2] (lat, lon)."""
        lon, lat = self._inverse.transform(points[:, 0], points[:, 1])
        return np.stack([np.asarray(lat), np.asarray(lon)], axis=1)
