"""A live flight, one frame at a time (the service's `/tracks`): the online grid filter (`locate.grid`),
each frame verified where the filter expects it (`locate.refine`), and a forward Kalman filter
(`locate.kalman`) through the recent fixes for a position in metres.

Per frame:
1. scores of the frame's descriptor against every positioned gallery item (`locate.states.GalleryStates`,
   loaded once per gallery and shared by its tracks);
2. verification: around the filter's prediction when it is sure enough (`locate.refine.SURE_RADIUS_M`),
   else the frame's own top candidates, then the best-scoring items inside that prediction
   (`locate.refine.PRIOR_CANDIDATES`, off); a verified fix becomes sharp evidence for the grid filter;
3. the grid filter's step, then the online Kalman filter's (the verified fix with its small spread, else
   the grid filter's position with its own; a fix far from the prediction is gated out).
Memory per track: one belief over the gallery's items and a bounded history. Over a gallery too large to
hold (`locate.states.LargeGallery`), a track's states are looked up anew each frame around the frame's
candidates and where its belief holds mass, and the belief is carried over by gallery id: memory and cost
per frame follow the windows, not the gallery.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from index.errors import FlightRecordError
from locate.grid import MotionModel, TrackFilter, Transition, emission, point_evidence
from locate.kalman import KalmanFilter, grid_fix_sigma
from locate.refine import SURE_RADIUS_M, VERIFIED_SIGMA_M, GalleryVerifier
from locate.states import STATE_SIGMA_M, GalleryStates, LargeGallery
from locate.verify import Matcher

CANDIDATES = 3  # top candidates verified when the prediction is not sure enough
ENTRY_FRAMES = 8  # over a large gallery, the recent frames whose evidence states that enter start from
SUPPORT_SHARE = 1e-3  # over a large gallery, states kept around those with this share of the top belief
SUPPORT_SIGMAS = 3.0  # ... as far as a step moves and this many sigma_m beyond
MAX_SUPPORT_M = 1000.0  # ... and never farther


@dataclass(frozen=True)
class LiveFix:
    frame: int  # 1-based, in arrival order
    time_s: float
    lat: float
    lon: float
    radius_m: float  # ~95% within this distance
    confidence: float  # the grid filter's belief mass within 50 m
    verified: bool  # whether a homography placed this frame
    candidates: tuple[int, ...]  # gallery ids of the frame's own top items, best first
    scores: tuple[float, ...]


class LiveTrack:
    """One flight's online estimate. Not thread-safe: the caller steps one frame at a time."""

    def __init__(
        self,
        gallery: GalleryStates | LargeGallery,
        motion: MotionModel,
        temperature: float,
        max_frames: int,
        top_k: int = 5,
        transition: Transition | None = None,
        matcher: Matcher | None = None,
    ) -> None:
        """`transition`: the gallery's, shared by the tracks of one server (`Transition` caches pairs);
        `matcher`: what verifies the frames (default `locate.matchers.matcher_named()`). A `LargeGallery`
        gives the states frame by frame (`_follow`)."""
        self.large = gallery if isinstance(gallery, LargeGallery) else None
        self.motion, self.top_k, self.temperature = motion, top_k, temperature
        self.gallery: GalleryStates | None = None
        self.verifier = GalleryVerifier(None, matcher)
        if self.large is None:
            self._use(gallery, TrackFilter(gallery.plane.states, motion, temperature, transition))
        self.history: deque[LiveFix] = deque(maxlen=max_frames)
        self.kalman = KalmanFilter()
        self.frames = 0
        self.recent: deque[np.ndarray] = deque(maxlen=ENTRY_FRAMES)  # descriptors, for entering states

    @property
    def last_time_s(self) -> float | None:
        return self.history[-1].time_s if self.history else None

    def step(
        self,
        descriptor: np.ndarray,
        image: np.ndarray | None,
        time_s: float,
        displacement: tuple[float, float] | None = None,
        heading_deg: float | None = None,
    ) -> LiveFix:
        """Fold in one frame: its unit descriptor [dim], its pixels (None: no verification), its time and,
        when the autopilot reports them, its (east, north) displacement in metres since the previous frame
        and the camera's heading (clockwise from north: spares a learned matcher its rotation search)."""
        last = self.last_time_s
        if last is not None and time_s < last:
            raise FlightRecordError(f"frame time {time_s:g} s is before the previous frame's ({last:g} s)")
        dt = None if last is None else time_s - last
        scores = self._follow(descriptor, dt, displacement) if self.large is not None else None
        if scores is None:
            scores = self.gallery.scores(descriptor)
        order = np.argsort(-scores, kind="stable")[: self.top_k]
        move = displacement if self.frames else None
        point = self._verify(image, heading_deg, scores, order, dt, move) if image is not None else None
        evidence = None
        if point is not None:
            evidence = point_evidence(self.gallery.plane.states, point, STATE_SIGMA_M, self.motion.outlier_p)
        fix = self.filter.step(scores, dt, move, evidence=evidence)
        if point is not None:
            used = self.kalman.step(time_s, point, VERIFIED_SIGMA_M).used
        else:
            sigma = grid_fix_sigma(fix.radius_m, self.gallery.spacing_m, VERIFIED_SIGMA_M)
            self.kalman.step(time_s, np.array([fix.east, fix.north]), sigma)
            used = False
        lat, lon = self.gallery.plane.to_latlon(self.kalman.position[None])[0]
        self.frames += 1
        if self.large is not None:
            self.recent.append(np.asarray(descriptor, dtype=np.float32))
        live = LiveFix(
            frame=self.frames,
            time_s=time_s,
            lat=float(lat),
            lon=float(lon),
            radius_m=self.kalman.radius_m,
            confidence=fix.confidence,
            verified=bool(used),
            candidates=tuple(int(self.gallery.ids[i]) for i in order),
            scores=tuple(float(scores[i]) for i in order),
        )
        self.history.append(live)
        return live

    def _verify(self, image: np.ndarray, heading_deg: float | None, scores, order, dt: float | None, move):
        """The frame's verified position in the plane, or None: looked for around the Kalman filter's
        prediction, else the grid filter's, when either is sure enough; else among the top candidates; else
        inside that prediction."""
        plane = self.gallery.plane
        image = self.verifier.features(image, heading_deg)  # once, for every attempt
        prior = None  # a sure prediction (point, 95% radius) the frame did not verify around
        if self.kalman.x is not None and dt is not None:
            ahead, radius = self.kalman.predict(dt)
            if radius > SURE_RADIUS_M:
                grid = self.filter.predict(dt, move)
                ahead, radius = np.array([grid.east, grid.north]), grid.radius_m
            if radius <= SURE_RADIUS_M:
                lat, lon = plane.to_latlon(ahead[None])[0]
                found = self.verifier.around(image, float(lat), float(lon))
                if found is not None:
                    return plane.point(found.lat, found.lon)
                prior = (ahead, radius)
        refined = self.verifier.candidates(image, order[:CANDIDATES], scores, self.temperature)
        if refined.verified:
            return plane.point(refined.lat, refined.lon)
        if prior is not None:  # after the own candidates: a drifted prediction holds look-alikes
            inside = self.verifier.inside(image, *prior, scores, self.temperature)
            if inside is not None and inside.verified:
                return plane.point(inside.lat, inside.lon)
        return None

    def _use(self, states: GalleryStates, track_filter: TrackFilter) -> None:
        self.gallery, self.filter = states, track_filter
        self.verifier.use(states)

    def _follow(self, descriptor: np.ndarray, dt: float | None, displacement) -> np.ndarray | None:
        """Over a large gallery: the states around this frame's candidates and the belief's support (as far
        as the step can move it: `support_margin_m`), the belief carried over to them by gallery id
        (uniform when nothing carries). Returns the frame's scores against the new states when they were
        computed with the recent frames' (one pass over the states' descriptors), else None."""
        support = np.zeros((0, 2))
        if self.gallery is not None:
            held = self.filter.belief >= SUPPORT_SHARE * self.filter.belief.max()
            support = self.gallery.plane.states[held]
        ids = self.large.ids_around(descriptor, support, self.support_margin_m(dt, displacement))
        if self.gallery is not None and (np.array_equal(ids, self.gallery.ids) or not len(ids)):
            return None  # the same states (or none found: those held): nothing read again
        states = self.large.states(ids, self.gallery)
        scores = None
        if self.gallery is None:
            track_filter = TrackFilter(states.plane.states, self.motion, self.temperature)
        else:
            rows = self.gallery.rows_of(states.ids)
            transition = self.filter.transition.carried(states.plane.states, rows)
            track_filter = TrackFilter(states.plane.states, self.motion, self.temperature, transition)
            carried = np.where(rows >= 0, self.filter.belief[np.maximum(rows, 0)], 0.0)
            recent, scores = None, None
            if self.recent:
                both = states.scores(np.stack([*self.recent, np.asarray(descriptor, dtype=np.float32)]))
                recent, scores = both[:-1].T, both[-1]
            carried = self._entering(states, rows < 0, carried, recent)
            if carried.sum() > 0:
                track_filter.belief = carried / carried.sum()
            track_filter.frames = self.filter.frames
        self._use(states, track_filter)
        return scores

    def support_margin_m(self, dt: float | None, displacement) -> float:
        """How far around the belief's support a step's states reach: its move (the autopilot's, else the
        maximum speed's over dt) and SUPPORT_SIGMAS of the position noise (the transition's weight beyond is
        < 1%), at most MAX_SUPPORT_M (after a long gap the restart share and the hits find the track)."""
        move = self.motion.max_speed_m_s * (dt or 0.0)
        if displacement is not None:
            move = float(np.hypot(*displacement))
        return min(move + SUPPORT_SIGMAS * self.motion.sigma_m, MAX_SUPPORT_M)

    def _entering(
        self, states: GalleryStates, new: np.ndarray, carried: np.ndarray, recent: np.ndarray | None = None
    ) -> np.ndarray:
        """The belief of states the track did not hold, from the recent frames' evidence: as much as the
        held states' mean, times how much better (or worse) the recent frames fit them than the held
        states on average. Entering at zero, the true place, found among a frame's candidates only after
        the track had settled on a look-alike, could not overtake it within a flight. `recent`: the
        states' scores [states, frames] against the recent frames, when already computed."""
        if not new.any() or new.all() or not self.recent:
            return carried
        scores = states.scores(np.stack(self.recent)).T if recent is None else recent  # [states, frames]
        outlier = self.motion.outlier_p
        fit = sum(np.log(emission(column, self.temperature, outlier)) for column in scores.T)
        held_fit = np.logaddexp.reduce(fit[~new]) - np.log((~new).sum())  # log of the held states' mean
        out = carried.copy()
        out[new] = carried[~new].mean() * np.exp(np.minimum(fit[new] - held_fit, 50.0))
        return out
