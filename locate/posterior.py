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

from locate.plane import local_plane

R95 = math.sqrt(-2 * math.log(0.05) / 2)  # radius of 95% mass of a 2-D Gaussian, per sqrt(E[d^2])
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
