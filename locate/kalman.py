"""A continuous track through position fixes of mixed quality: a constant-velocity Kalman filter in a local
plane (metres), online (`KalmanFilter`, a live track) or with Rauch-Tung-Striebel smoothing for a recorded
flight (`kalman_track`).

The grid filter (`locate.grid`) is robust but coarse: its states are the gallery's tile centres. Verified
fixes (`locate.verify`) are metre-accurate but come for only some frames. This filter takes both, each with
its own standard deviation, and interpolates between them along the motion; its covariance gives each
frame's radius. A fix farther than `GATE_SIGMA` standard deviations from the prediction is left out, so one
bad fix cannot drag the track; when `REINIT_AFTER` of the last `REINIT_WINDOW` fixes were left out, the
filter starts again from the latest (the track itself was wrong, e.g. from a wrong first fix). A majority
rather than a run: a track that latched onto a minority of stray fixes (every third frame from elsewhere)
sees the right ones rejected two at a time, each run broken by a stray fix it accepts.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from locate.posterior import R95

GATE_SIGMA = 4.0  # a fix farther than this many predicted standard deviations is an outlier
# Gated fixes among the last REINIT_WINDOW after which the filter restarts from the latest; a young track
# restarts sooner: once its gated fixes are as many as those it was built on (a lone first fix yields to
# the next that disagrees with it: one false first verification costs one frame, not three).
REINIT_AFTER = 3
REINIT_WINDOW = 5
START_SPEED_SIGMA = 15.0  # m/s: the unknown velocity of a (re)started track
H = np.eye(2, 4)  # a fix observes the position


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


def radius_of(covariance: np.ndarray) -> float:
    """~95% of the position's probability within this distance."""
    return float(R95 * math.sqrt(max(float(np.trace(covariance[:2, :2])), 0.0)))


@dataclass(frozen=True)
class Step:
    used: bool  # whether the fix was folded in (not gated out)
    prior_x: np.ndarray  # [4] the prediction before the fix (what RTS smoothing needs)
    prior_p: np.ndarray  # [4, 4]
    transition: np.ndarray  # [4, 4] F of the step


class KalmanFilter:
    """The online filter: `step` one fix (or none) at a time; `predict` looks ahead without changing it."""

    def __init__(self, accel_sigma: float = 1.0) -> None:
        self.accel_sigma = accel_sigma
        self.x: np.ndarray | None = None  # (east, north, v_east, v_north)
        self.p: np.ndarray | None = None
        self.time_s: float | None = None
        self.recent: deque[bool] = deque(maxlen=REINIT_WINDOW)  # whether each of the last fixes was gated
        self.support = 0  # fixes folded in since the (re)start, the start's included

    def predict(self, dt_s: float) -> tuple[np.ndarray, float]:
        """Where the track is expected `dt_s` after its last fix, and the 95% radius there."""
        if self.x is None:
            raise ValueError("no fix yet")
        f, q = _matrices(dt_s, self.accel_sigma)
        return (f @ self.x)[:2], radius_of(f @ self.p @ f.T + q)

    def step(self, time_s: float, fix: np.ndarray | None, sigma_m: float) -> Step:
        """Advance to `time_s` and fold in the fix (east, north) of per-axis deviation `sigma_m` (None or a
        non-finite deviation: no fix)."""
        has_fix = fix is not None and np.isfinite(sigma_m) and np.all(np.isfinite(fix))
        if self.x is None:
            if not has_fix:
                raise ValueError("the first frame needs a fix")
            self._start(time_s, np.asarray(fix, np.float64), sigma_m)
            return Step(True, self.x.copy(), self.p.copy(), np.eye(4))
        f, q = _matrices(time_s - self.time_s, self.accel_sigma)
        self.x, self.p, self.time_s = f @ self.x, f @ self.p @ f.T + q, time_s
        prior = Step(False, self.x.copy(), self.p.copy(), f)
        if not has_fix:
            return prior
        fix = np.asarray(fix, np.float64)
        s = H @ self.p @ H.T + sigma_m**2 * np.eye(2)
        innovation = fix - H @ self.x
        gated = bool(innovation @ np.linalg.solve(s, innovation) > GATE_SIGMA**2)
        self.recent.append(gated)
        if gated:
            if sum(self.recent) >= min(REINIT_AFTER, self.support):
                self._start(time_s, fix, sigma_m)
                return replace(prior, used=True)
            return prior
        self.support += 1
        gain = self.p @ H.T @ np.linalg.inv(s)
        self.x, self.p = self.x + gain @ innovation, (np.eye(4) - gain @ H) @ self.p
        return replace(prior, used=True)

    def _start(self, time_s: float, fix: np.ndarray, sigma_m: float) -> None:
        self.x = np.array([fix[0], fix[1], 0.0, 0.0])
        self.p = np.diag([sigma_m**2, sigma_m**2, START_SPEED_SIGMA**2, START_SPEED_SIGMA**2])
        self.time_s = time_s
        self.recent.clear()
        self.support = 1

    @property
    def position(self) -> np.ndarray:
        return self.x[:2]

    @property
    def radius_m(self) -> float:
        return radius_of(self.p)


@dataclass(frozen=True)
class KalmanTrack:
    positions: np.ndarray  # [n, 2] east, north (m)
    radii_m: np.ndarray  # [n] ~95% of the position's probability within this distance
    used: np.ndarray  # [n] bool: whether each frame's fix was folded in (not gated out)


def kalman_track(
    times_s: np.ndarray,
    fixes: np.ndarray,
    sigmas_m: np.ndarray,
    accel_sigma: float = 1.0,
    smooth: bool = True,
) -> KalmanTrack:
    """Filter (and, with `smooth`, RTS-smooth) fixes [n, 2] (east, north in metres) with per-frame standard
    deviations [n] (per axis; NaN or inf: no fix for that frame) taken at `times_s` [n]. Frames before the
    first fix take its position."""
    fixes, sigmas = np.asarray(fixes, np.float64), np.asarray(sigmas_m, np.float64)
    n = len(fixes)
    if not (len(times_s) == len(sigmas) == n > 0):
        raise ValueError("need as many times, fixes and sigmas, at least one")
    has = np.isfinite(sigmas) & np.all(np.isfinite(fixes), axis=1)
    if not has.any():
        raise ValueError("no frame has a fix")
    first = int(np.argmax(has))
    kf = KalmanFilter(accel_sigma)
    means, covs = [], []
    used = np.zeros(n, bool)
    steps = []
    for t in range(first, n):
        steps.append(kf.step(float(times_s[t]), fixes[t] if has[t] else None, sigmas[t]))
        used[t] = steps[-1].used
        means.append(kf.x.copy())
        covs.append(kf.p.copy())
    if smooth:
        for k in range(len(means) - 2, -1, -1):
            ahead = steps[k + 1]
            gain = covs[k] @ ahead.transition.T @ np.linalg.pinv(ahead.prior_p)
            means[k] = means[k] + gain @ (means[k + 1] - ahead.prior_x)
            covs[k] = covs[k] + gain @ (covs[k + 1] - ahead.prior_p) @ gain.T
    means = [means[0]] * first + means
    covs = [covs[0]] * first + covs
    positions = np.array([m[:2] for m in means])
    return KalmanTrack(positions, np.array([radius_of(c) for c in covs]), used)
