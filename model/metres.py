"""Errors in metres between estimated and true positions: the one set of statistics and keys that
`asa-eval` (the top-1 location), `asa-track` (each estimate of a flight) and the benches report.
Torch-free; distances are WGS-84 geodesics."""

from __future__ import annotations

import numpy as np
from pyproj import Geod

METRE_THRESHOLDS = (5, 25, 50, 100)  # MA@K: percent of estimates within K metres of the truth
GEOD = Geod(ellps="WGS84")


def geodesic_m(estimates: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Metres between estimated and true positions, both [n, 2] (lat, lon)."""
    estimates, truth = np.asarray(estimates, np.float64), np.asarray(truth, np.float64)
    _, _, metres = GEOD.inv(estimates[:, 1], estimates[:, 0], truth[:, 1], truth[:, 0])
    return np.asarray(metres)


def metre_errors(estimates: np.ndarray, truth: np.ndarray) -> dict[str, float | int]:
    """`count`, and `mean_m`, `median_m`, `p95_m` of the distances and `MA@Km` (percent within K m,
    `METRE_THRESHOLDS`) between estimated and true positions, both [n, 2] (lat, lon), n >= 1."""
    metres = geodesic_m(estimates, truth)
    if not len(metres):
        raise ValueError("no positions to compare")
    errors: dict[str, float | int] = {
        "count": len(metres),
        "mean_m": float(metres.mean()),
        "median_m": float(np.median(metres)),
        "p95_m": float(np.percentile(metres, 95)),
    }
    return errors | {f"MA@{k}m": float(100.0 * (metres <= k).mean()) for k in METRE_THRESHOLDS}
