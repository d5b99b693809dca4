"""Fusing the frames of a flight: a grid filter (an HMM whose states are the gallery's positions).

- Emissions: each frame's descriptor scores over the gallery, as their softmax at `temperature`, mixed
  with a uniform share (`outlier_p`) so that one wrong frame cannot pull the track away.
- Transitions: from state i to j with weight 1 within the reach of the time step (maximum speed x dt, or
  the autopilot's displacement when given, plus `sigma_m`), falling off as a Gaussian of `sigma_m` beyond
  it; a small uniform share (`restart_p`) lets the track recover after a gap or a run of wrong states.
- Online forward filtering (`TrackFilter.step`) and forward-backward smoothing of a recorded flight
  (`smooth`). Transitions are sparse (each state's neighbourhood, found through a cell hash), never an
  N x N matrix: time and memory grow with N x the neighbours a step reaches.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from locate.posterior import R95, posterior

CUTOFF_SIGMAS = 6.0  # a step reaches states within its reach plus this many sigma_m
RADIUS_STEP_M = 25.0  # cached neighbourhoods are kept for radii rounded up to this
MAX_CACHED = 8  # neighbourhoods (step lengths) kept per gallery
MODE_M = 100.0  # a fix is the belief's mean within this distance of its most likely state


@dataclass(frozen=True)
class MotionModel:
    max_speed_m_s: float = 20.0
    sigma_m: float = 25.0  # position noise on top of the reach of a step
    outlier_p: float = 0.1  # share of a frame's evidence that is assumed uninformative
    restart_p: float = 0.01  # share of the belief spread uniformly at each step

    def __post_init__(self) -> None:
        if not (self.max_speed_m_s > 0 and self.sigma_m > 0):
            raise ValueError("max_speed_m_s and sigma_m must be > 0")
        if not (0 <= self.outlier_p < 1 and 0 <= self.restart_p < 1):
            raise ValueError("outlier_p and restart_p must lie in [0, 1)")


@dataclass(frozen=True)
class Fix:
    east: float
    north: float
    radius_m: float  # ~95% of the belief within this distance
    confidence: float  # belief mass within 50 m of the fix


def emission(scores: np.ndarray, temperature: float, outlier_p: float) -> np.ndarray:
    """Per-state likelihood of one frame from its scores against every state."""
    return (1 - outlier_p) * posterior(scores, temperature) + outlier_p / len(scores)


def point_evidence(positions: np.ndarray, point: np.ndarray, sigma_m: float, outlier_p: float) -> np.ndarray:
    """Per-state likelihood of a position fix (a verified frame): a Gaussian of `sigma_m` around `point`,
    mixed with the same uninformative share as the scores, so a false fix cannot pull the track alone."""
    d2 = np.sum((np.asarray(positions) - np.asarray(point)) ** 2, axis=1)
    gauss = np.exp(-0.5 * (d2 - d2.min()) / sigma_m**2)
    return (1 - outlier_p) * gauss / gauss.sum() + outlier_p / len(positions)


def cell_keys(cells: np.ndarray) -> np.ndarray:
    """One int64 key per integer cell [..., 2] (x, y), for cells within 2^30 of the origin."""
    return (cells[..., 0] + 2**30) * 2**31 + (cells[..., 1] + 2**30)


def concatenated_ranges(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """The indices start, start + 1, ... of each run (`counts[i]` from `starts[i]`), run after run, in the
    runs' integer type (the cells of a sorted hash, gathered without a Python loop)."""
    offsets = np.cumsum(counts, dtype=counts.dtype) - counts  # where each run begins in the output
    total = int(counts.sum())
    return np.repeat(starts - offsets, counts) + np.arange(total, dtype=counts.dtype)


class NeighbourGrid:
    """Pairs of points within a radius, found through a hash of square cells (no N x N distances): the
    positions sorted by cell, and each query's (2 SPAN + 1)^2 cells looked up by binary search, all queries
    at once. Cells of a SPAN-th of the radius: the cells looked up cover 6.25 r^2 around a query at
    SPAN 2, against 9 r^2 with cells of the radius, so fewer candidates are measured and dropped."""

    SPAN = 2

    def __init__(self, positions: np.ndarray, radius_m: float) -> None:
        if not radius_m > 0:
            raise ValueError(f"the radius must be > 0, got {radius_m}")
        self.positions, self.radius = positions, radius_m
        self.cell = radius_m / self.SPAN
        keys = cell_keys(np.floor(positions / self.cell).astype(np.int64))
        self.order = np.argsort(keys, kind="stable").astype(np.int32)  # 32-bit indices: half the traffic
        self.sorted_keys = keys[self.order]
        self.east, self.north = np.ascontiguousarray(positions[:, 0]), np.ascontiguousarray(positions[:, 1])

    def pairs(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(query index, position index, distance) of every pair within the radius."""
        span = np.arange(-self.SPAN, self.SPAN + 1)
        offsets = np.stack(np.meshgrid(span, span, indexing="ij"), axis=-1).reshape(-1, 2)
        cells = np.floor(queries / self.cell).astype(np.int64)
        keys = cell_keys(cells[:, None, :] + offsets[None]).reshape(-1)  # [queries x cells], query-major
        lo = np.searchsorted(self.sorted_keys, keys, "left").astype(np.int32)
        counts = np.searchsorted(self.sorted_keys, keys, "right").astype(np.int32) - lo
        per_query = counts.reshape(len(queries), -1).sum(axis=1)
        rows = np.repeat(np.arange(len(queries), dtype=np.int32), per_query)
        cols = self.order[concatenated_ranges(lo, counts)]
        east = np.ascontiguousarray(queries[:, 0])[rows] - self.east[cols]
        north = np.ascontiguousarray(queries[:, 1])[rows] - self.north[cols]
        d2 = east * east + north * north
        keep = np.flatnonzero(d2 <= self.radius**2)  # 64-bit out: numpy gathers and bincounts cast to them
        return rows[keep].astype(np.int64), cols[keep].astype(np.int64), np.sqrt(d2[keep])


@dataclass(frozen=True)
class _Pairs:
    """The pairs of one step length (from, to, distance), and their weights and each state's total
    outgoing weight at the last reach they were weighed for (a flight's frames mostly come at one rate,
    so its steps share them: the Gaussian of every pair is not evaluated again at each step)."""

    rows: np.ndarray
    cols: np.ndarray
    d: np.ndarray
    reach: float | None = None
    weights: np.ndarray | None = None
    totals: np.ndarray | None = None


class Transition:
    """The motion model over fixed positions [N, 2] (metres in a local plane), as sparse pairs: a state
    reaches those within the step's reach plus `CUTOFF_SIGMAS` of the position noise (the Gaussian tail
    beyond weighs < 2e-8 of a reachable state). Pairs of a step length and their weights are cached
    (shared by every track over the same gallery); a known displacement's are computed per step."""

    def __init__(self, positions: np.ndarray, motion: MotionModel) -> None:
        self.positions = np.asarray(positions, dtype=np.float64)
        self.motion = motion
        self._cache: dict[float, _Pairs] = {}  # by radius; replaced whole, never changed in place
        self._lock = threading.Lock()  # live tracks share a transition across threads

    def carried(self, positions: np.ndarray, rows: np.ndarray) -> Transition:
        """The transition over new `positions` whose i-th is this one's `rows[i]` (-1: a new state), with
        its cached pairs carried over: the pairs between states both held are kept (their distances and
        weights do not change), only those that touch a new state are looked up and weighed (a live
        track's states move a little each frame over a large gallery)."""
        out = Transition(positions, self.motion)
        with self._lock:
            cached = dict(self._cache)
        held, fresh = np.flatnonzero(rows >= 0), np.flatnonzero(rows < 0)
        renumber = np.full(len(self.positions), -1)
        renumber[rows[held]] = held
        is_held = rows >= 0
        for radius, old in cached.items():
            old_rows, old_cols = renumber[old.rows], renumber[old.cols]
            keep = np.flatnonzero((old_rows >= 0) & (old_cols >= 0))
            starts, ends, d = NeighbourGrid(out.positions, radius).pairs(out.positions[fresh])
            starts = fresh[starts]
            # distance is symmetric: a held state reaches a fresh one as it is reached
            back = np.flatnonzero(is_held[ends])
            pairs = _Pairs(
                np.concatenate([old_rows[keep], starts, ends[back]]),
                np.concatenate([old_cols[keep], ends, starts[back]]),
                np.concatenate([old.d[keep], d, d[back]]),
            )
            if old.weights is not None:
                new = self._gaussian(d, old.reach)
                weights = np.concatenate([old.weights[keep], new, new[back]])
                pairs = out._weighed(pairs, old.reach, weights)
            out._cache[radius] = pairs
        return out

    def _gaussian(self, d: np.ndarray, reach: float) -> np.ndarray:
        return np.exp(-0.5 * (np.maximum(d - reach, 0.0) / self.motion.sigma_m) ** 2)

    def _weighed(self, pairs: _Pairs, reach: float, weights: np.ndarray | None = None) -> _Pairs:
        weights = self._gaussian(pairs.d, reach) if weights is None else weights
        totals = np.bincount(pairs.rows, weights, minlength=len(self.positions))
        return _Pairs(pairs.rows, pairs.cols, pairs.d, reach, weights, totals)

    def _weights(self, dt_s: float, displacement) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(from, to, weight) of the step's pairs and each state's total outgoing weight."""
        if displacement is not None:
            radius = CUTOFF_SIGMAS * self.motion.sigma_m
            start = self.positions + np.asarray(displacement, dtype=np.float64)
            pairs = self._weighed(_Pairs(*NeighbourGrid(self.positions, radius).pairs(start)), 0.0)
            return pairs.rows, pairs.cols, pairs.weights, pairs.totals
        reach = self.motion.max_speed_m_s * max(dt_s, 0.0)
        radius = math.ceil((reach + CUTOFF_SIGMAS * self.motion.sigma_m) / RADIUS_STEP_M) * RADIUS_STEP_M
        with self._lock:
            pairs = self._cache.get(radius)
        if pairs is None:
            pairs = _Pairs(*NeighbourGrid(self.positions, radius).pairs(self.positions))
        if pairs.reach != reach:
            pairs = self._weighed(pairs, reach)
            with self._lock:  # a race only weighs the same pairs twice
                if radius not in self._cache and len(self._cache) >= MAX_CACHED:
                    self._cache.pop(next(iter(self._cache)))
                self._cache[radius] = pairs
        return pairs.rows, pairs.cols, pairs.weights, pairs.totals

    def predict(self, belief: np.ndarray, dt_s: float, displacement=None) -> np.ndarray:
        """Sum_i belief_i T_ij: where the belief moves in one step."""
        rows, cols, weights, totals = self._weights(dt_s, displacement)
        reaching = totals > 0  # with a displacement, a state may move off the map: its mass restarts
        share = np.divide(belief, totals, out=np.zeros_like(belief), where=reaching)
        out = np.bincount(cols, share.take(rows) * weights, minlength=len(belief))
        restart = self.motion.restart_p
        lost = belief[~reaching].sum()
        return (1 - restart) * out + (restart * belief.sum() + (1 - restart) * lost) / len(out)

    def pull(self, message: np.ndarray, dt_s: float, displacement=None) -> np.ndarray:
        """Sum_j T_ij message_j: the backward message through one step."""
        rows, cols, weights, totals = self._weights(dt_s, displacement)
        sums = np.bincount(rows, weights * message.take(cols), minlength=len(message))
        out = np.divide(sums, totals, out=np.full_like(message, message.mean()), where=totals > 0)
        restart = self.motion.restart_p
        return (1 - restart) * out + restart * message.mean()


def fix(positions: np.ndarray, belief: np.ndarray) -> Fix:
    """The belief's position: its mean over the states within `MODE_M` of its most likely state (the mean
    of all of it would be pulled towards the middle of the map by the uninformative shares); the 95%
    radius of all of it around that position, and the mass within 50 m of it."""
    belief = belief / belief.sum()
    mode = positions[int(np.argmax(belief))]
    near = np.linalg.norm(positions - mode, axis=1) <= MODE_M
    centre = belief[near] @ positions[near] / belief[near].sum()
    d = np.linalg.norm(positions - centre, axis=1)
    radius = R95 * math.sqrt(float(belief @ d**2))
    return Fix(float(centre[0]), float(centre[1]), radius, float(belief[d <= 50.0].sum()))


class TrackFilter:
    """Online forward filter: `step` one frame at a time, memory O(N)."""

    def __init__(
        self,
        positions: np.ndarray,
        motion: MotionModel,
        temperature: float,
        transition: Transition | None = None,
    ) -> None:
        """`transition`: one over the same positions and motion, shared with other tracks (its cache)."""
        self.transition = transition or Transition(positions, motion)
        self.temperature = temperature
        self.belief = np.full(len(positions), 1 / len(positions))
        self.frames = 0

    def predict(self, dt_s: float | None, displacement=None) -> Fix:
        """Where the next frame is expected, `dt_s` after the last one (its verification looks there)."""
        belief = self._prior(dt_s, displacement)
        return fix(self.transition.positions, belief)

    def step(
        self,
        scores: np.ndarray,
        dt_s: float | None = None,
        displacement=None,
        evidence: np.ndarray | None = None,
    ) -> Fix:
        """Fold in one frame's scores, `dt_s` after the previous frame (ignored for the first one), and
        optional extra per-state evidence (`point_evidence` of a verified fix)."""
        prior = self._prior(dt_s, displacement)
        posterior = prior * emission(scores, self.temperature, self.transition.motion.outlier_p)
        if evidence is not None:
            posterior = posterior * evidence
        self.belief = posterior / posterior.sum()
        self.frames += 1
        return fix(self.transition.positions, self.belief)

    def _prior(self, dt_s: float | None, displacement) -> np.ndarray:
        if self.frames and dt_s is not None:
            return self.transition.predict(self.belief, dt_s, displacement)
        return self.belief


def smooth(
    positions: np.ndarray,
    scores: Sequence[np.ndarray],
    dts: Sequence[float],
    motion: MotionModel,
    temperature: float,
    displacements: Sequence[tuple[float, float] | None] | None = None,
    evidence: Sequence[np.ndarray | None] | None = None,
) -> list[Fix]:
    """Forward-backward smoothing of a recorded flight: `dts[t]` is the time from frame t-1 to t
    (`dts[0]` is unused), `displacements[t]` the autopilot's (east, north) move over it when known,
    `evidence[t]` extra per-state likelihood of frame t (`point_evidence`) when known."""
    transition = Transition(positions, motion)
    moves = list(displacements) if displacements is not None else [None] * len(scores)
    likelihoods = [emission(s, temperature, motion.outlier_p) for s in scores]
    for t, extra in enumerate(evidence or []):
        if extra is not None:
            likelihoods[t] = likelihoods[t] * extra
    alphas = []
    alpha = np.full(len(positions), 1 / len(positions))
    for t, likelihood in enumerate(likelihoods):
        prior = alpha if t == 0 else transition.predict(alpha, dts[t], moves[t])
        alpha = prior * likelihood
        alpha /= alpha.sum()
        alphas.append(alpha)
    beta = np.ones(len(positions))
    fixes = [fix(positions, alphas[-1])]
    for t in range(len(likelihoods) - 2, -1, -1):
        beta = transition.pull(likelihoods[t + 1] * beta, dts[t + 1], moves[t + 1])
        beta /= beta.sum()
        fixes.append(fix(positions, alphas[t] * beta))
    return fixes[::-1]
