"""A continuous track through position fixes of mixed quality: a constant-velocity Kalman filter in a local
plane (metres), with Rauch-Tung-Striebel smoothing for a recorded flight.

The grid filter (`index.track`) is robust but coarse: its states are the gallery's tile centres. Verified
fixes (`index.verify`) are metre-accurate but come for only some frames. This filter takes both, each with
its own standard deviation, and interpolates between them along the motion; its covariance gives each
frame's radius. Fixes too far from the prediction (`GATE_SIGMA` standard deviations) are left out, so one
bad fix cannot drag the track.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from index.locate import R95

GATE_SIGMA = 4.0  # a fix farther than this many predicted standard deviations is an outlier
START_SPEED_SIGMA = 15.0  # m/s: the first frame's unknown velocity


@dataclass(frozen=True)
class KalmanTrack:
    positions: np.ndarray  # [n, 2] east, north (m)
    radii_m: np.ndarray  # [n] ~95% of the position's probability within this distance
    used: np.ndarray  # [n] bool: whether each frame's fix was folded in (not gated out)
    state: np.ndarray  # [4] the last frame's (east, north, v_east, v_north)
    covariance: np.ndarray  # [4, 4] its covariance
    accel_sigma: float

    def predict(self, dt_s: float) -> tuple[np.ndarray, float]:
        """Where the track is expected `dt_s` after its last frame, and the 95% radius there."""
        f, q = _matrices(dt_s, self.accel_sigma)
        p = f @ self.covariance @ f.T + q
        return (f @ self.state)[:2], float(R95 * np.sqrt(max(float(np.trace(p[:2, :2])), 0.0)))


def grid_fix_sigma(radius_m: float, spacing_m: float, floor_m: float) -> float:
    """Per-axis standard deviation of a grid filter's fix as a Kalman measurement: its 95% radius as a
    Gaussian's, plus the quantisation of states `spacing_m` apart (uniform within a cell: s^2 / 12)."""
    return max(math.sqrt((radius_m / (R95 * math.sqrt(2))) ** 2 + spacing_m**2 / 12), floor_m)


def _matrices(dt: float, accel_sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Transition F and process noise Q of the state (east, north, v_east, v_north) over `dt` seconds,
    for white acceleration of standard deviation `accel_sigma` (m/s^2)."""
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    q1 = accel_sigma**2 * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
    q = np.zeros((4, 4))
    q[np.ix_([0, 2], [0, 2])] = q1
    q[np.ix_([1, 3], [1, 3])] = q1
    return f, q


def kalman_track(
    times_s: np.ndarray,
    fixes: np.ndarray,
    sigmas_m: np.ndarray,
    accel_sigma: float = 1.0,
    smooth: bool = True,
) -> KalmanTrack:
    """Filter (and, with `smooth`, RTS-smooth) fixes [n, 2] (east, north in metres) with per-frame standard
    deviations [n] (per axis; NaN or inf: no fix for that frame) taken at `times_s` [n]."""
    fixes, sigmas = np.asarray(fixes, np.float64), np.asarray(sigmas_m, np.float64)
    n = len(fixes)
    if not (len(times_s) == len(sigmas) == n > 0):
        raise ValueError("need as many times, fixes and sigmas, at least one")
    h = np.eye(2, 4)
    first = int(np.argmax(np.isfinite(sigmas))) if np.isfinite(sigmas).any() else 0
    x = np.array([*np.nan_to_num(fixes[first]), 0.0, 0.0])
    p = np.diag([1e8, 1e8, START_SPEED_SIGMA**2, START_SPEED_SIGMA**2])
    means, covs, predicted, transitions = [], [], [], []
    used = np.zeros(n, bool)
    for t in range(n):
        f, q = _matrices(float(times_s[t] - times_s[t - 1]) if t else 0.0, accel_sigma)
        x, p = f @ x, f @ p @ f.T + q
        predicted.append((x, p))
        transitions.append(f)
        if np.isfinite(sigmas[t]) and np.isfinite(fixes[t]).all():
            s = h @ p @ h.T + sigmas[t] ** 2 * np.eye(2)
            innovation = fixes[t] - h @ x
            if innovation @ np.linalg.solve(s, innovation) <= GATE_SIGMA**2 or not used.any():
                gain = p @ h.T @ np.linalg.inv(s)
                x, p = x + gain @ innovation, (np.eye(4) - gain @ h) @ p
                used[t] = True
        means.append(x)
        covs.append(p)
    if smooth:
        for t in range(n - 2, -1, -1):
            x_pred, p_pred = predicted[t + 1]
            gain = covs[t] @ transitions[t + 1].T @ np.linalg.pinv(p_pred)
            means[t] = means[t] + gain @ (means[t + 1] - x_pred)
            covs[t] = covs[t] + gain @ (covs[t + 1] - p_pred) @ gain.T
    positions = np.array([m[:2] for m in means])
    radii = np.array([R95 * np.sqrt(max(float(np.trace(c[:2, :2])), 0.0)) for c in covs])
    return KalmanTrack(positions, radii, used, means[-1], covs[-1], accel_sigma)
