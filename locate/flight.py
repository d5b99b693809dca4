"""A recorded flight localized frame by frame, refined and fused (`asa-track`), and measured in metres.

Estimates per frame of the image-centre ground point, each named for what it is:
- `top_tile`: the centre of the top-1 gallery item (what retrieval alone gives);
- `posterior`: the posterior-weighted centre of the top-k items (`locate.posterior`);
- `verified` (with a verifier, `locate.refine`): where the homography to the best verified of the top
  candidates puts the frame's centre, else the top-1 item's centre;
- `fused`: the forward-backward smoothed grid filter over every positioned gallery item (`locate.grid`).
  With verification, the frames their own candidates placed, and then each other frame verified against
  the orthophoto around its fused estimate (else, when that estimate is sure, against the best-scoring
  items inside it; off by default, `locate.refine.PRIOR_CANDIDATES`), are fixes; they enter the grid
  filter as sharp evidence (`VERIFY_ROUNDS` times, so a corrected track lets more frames verify), and a
  constant-velocity Kalman smoother (`locate.kalman`) through the fixes the grid filter agrees with and
  its positions of the other frames gives the final track in metres.
Frame times come from the folder's `poses.csv` (`time_s`, as `asa-synth --flights` writes it), else from
the frames' EXIF capture times (all of them, never going back), else from the file order at
`frame_interval_s`.
"""

from __future__ import annotations

import sys
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime
from functools import partial
from pathlib import Path

import numpy as np

from index.describer import Describer, describe_files
from index.errors import FlightRecordError
from index.flights import FlightRecordWarning, read_flight
from index.gallery import GalleryIndex
from index.records import GalleryRecord
from locate.grid import Fix, MotionModel, point_evidence, smooth
from locate.kalman import grid_fix_sigma, kalman_track
from locate.plane import Plane
from locate.posterior import PositionEstimate, calibrate_temperature, posterior, weighted_position
from locate.refine import SURE_RADIUS_M, VERIFIED_SIGMA_M, GalleryVerifier, Refinement, VerifiedFix
from locate.states import STATE_SIGMA_M, GalleryStates
from locate.verify import Matcher, QueryFeatures
from model.errors import PosesError
from model.images import IMAGE_FORMATS, is_image_name, open_rgb
from model.metres import geodesic_m
from model.poses import POSES_FILE, Pose, read_poses

BATCH = 32
FEATURE_CACHE_BYTES = 512 * 2**20  # frames' local features kept between verification passes
VERIFY_ROUNDS = 2


@dataclass(frozen=True)
class FlightFrames:
    paths: list[Path]
    times_s: np.ndarray
    truth: np.ndarray | None  # [n, 2] (lat, lon) of the image-centre ground points, when known
    displacements: list[tuple[float, float] | None] | None = None  # autopilot (east, north) m since the last
    headings: list[float | None] | None = None  # the camera's heading (clockwise from north) where known


def read_frames(folder: Path, truth_csv: Path | None = None, frame_interval_s: float = 1.0) -> FlightFrames:
    """The frames of a flight folder in name order (`model.images` suffixes), their times and (with
    `truth_csv`, a `model.poses` table) their true centres."""
    if not folder.is_dir():
        raise FlightRecordError(f"{folder}: not a folder of flight frames")
    paths = sorted(p for p in folder.iterdir() if p.is_file() and is_image_name(p.name))
    if not paths:
        raise FlightRecordError(f"{folder}: no {'/'.join(IMAGE_FORMATS)} frames")
    poses = _frame_poses(folder, truth_csv, paths)
    headers_needed = not poses or any(p.time_s is None or p.heading_deg is None for p in poses)
    records = _photo_records(folder) if headers_needed else {}  # the poses say all the headers would
    times = _frame_times(paths, poses, records, frame_interval_s)
    truth = None
    if truth_csv is not None:
        if any(pose.centre is None for pose in poses):
            raise PosesError(f"{truth_csv}: needs centre_lat and centre_lon for every frame (poses.csv)")
        truth = np.array([pose.centre for pose in poses])
    moves = None
    if poses and all(pose.move is not None for pose in poses):
        moves = [pose.move for pose in poses]
    return FlightFrames(paths, times, truth, moves, _frame_headings(paths, poses, records))


def _photo_records(folder: Path) -> dict[str, GalleryRecord]:
    """The frames' EXIF / XMP headers by file name (`index.flights`' rules); unreadable files have none."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FlightRecordWarning)
        return {Path(r.path).name: r for r in read_flight(folder)}


def _frame_headings(paths: list[Path], poses: list[Pose], records: dict[str, GalleryRecord]) -> list | None:
    """Each frame's heading: its pose's, else its EXIF / XMP one; None when no frame has one."""
    headings = []
    for k, path in enumerate(paths):
        heading = poses[k].heading_deg if poses else None
        if heading is None and path.name in records:
            heading = records[path.name].heading
        headings.append(heading)
    return headings if any(h is not None for h in headings) else None


def _frame_poses(folder: Path, truth_csv: Path | None, paths: list[Path]) -> list[Pose]:
    """Each frame's row of `truth_csv`, else of the folder's own poses.csv; [] when neither exists."""
    table = truth_csv or (folder / POSES_FILE if (folder / POSES_FILE).is_file() else None)
    if table is None:
        return []
    rows = read_poses(table)
    missing = [p.name for p in paths if p.name not in rows]
    if missing:
        raise PosesError(f"{table}: no pose for {', '.join(missing[:3])}")
    return [rows[p.name] for p in paths]


def _frame_times(
    paths: list[Path], poses: list[Pose], records: dict[str, GalleryRecord], interval_s: float
) -> np.ndarray:
    """The poses' `time_s`, else the frames' EXIF capture times, else the file order at `interval_s`."""
    if poses and all(pose.time_s is not None for pose in poses):
        return np.array([pose.time_s for pose in poses])
    times = exif_times(paths, records)
    return times if times is not None else np.arange(len(paths)) * interval_s


def exif_times(paths: list[Path], records: dict[str, GalleryRecord]) -> np.ndarray | None:
    """Seconds since the first frame from the frames' EXIF capture times (`index.flights`' rules:
    DateTimeOriginal with sub-seconds), or None unless every frame has one and they never go back."""
    stamps = [records[p.name].timestamp if p.name in records else None for p in paths]
    if not all(stamps):
        return None
    moments = [datetime.fromisoformat(s) for s in stamps]
    if len({m.tzinfo is None for m in moments}) > 1:
        return None  # some with an offset, some camera-local: not comparable
    seconds = np.array([(m - moments[0]).total_seconds() for m in moments])
    return seconds if np.all(np.diff(seconds) >= 0) else None


@dataclass(frozen=True)
class FlightScores:
    states: GalleryStates  # the filter's states: the gallery's positioned items (or those around candidates)
    scores: np.ndarray  # [frames, N] cosine scores of every frame against every state
    descriptors: np.ndarray  # [frames, dim] the frames' unit descriptors

    @property
    def latlon(self) -> np.ndarray:
        return self.states.latlon


def frame_scores(describer: Describer, index: GalleryIndex, flight: FlightFrames) -> FlightScores:
    """Every frame's scores against the states it is tracked over (`GalleryStates.for_frames`: every
    positioned gallery item, or for a large gallery those around the frames' candidates)."""
    paths = [str(p) for p in flight.paths]
    descriptors = np.concatenate(
        [describe_files(describer, paths[i : i + BATCH]) for i in range(0, len(paths), BATCH)]
    )
    states = GalleryStates.for_frames(index, descriptors)
    return FlightScores(states, states.scores(descriptors), descriptors)  # both unit-norm


class FrameVerifier(GalleryVerifier):
    """`GalleryVerifier` over a flight's frames by index, read from disk at full resolution; with
    `progress`, each pass over the frames shows a bar on stderr (none when it is not a terminal)."""

    def __init__(
        self,
        flight: FlightFrames,
        states: GalleryStates,
        progress: bool = False,
        matcher: Matcher | None = None,
    ) -> None:
        super().__init__(states, matcher)
        self.paths, self.headings, self.progress = flight.paths, flight.headings, progress
        self.cached: dict[int, QueryFeatures] = {}  # a frame's features, for its later passes
        self.cached_bytes = 0

    def frame_features(self, t: int) -> QueryFeatures:
        """Frame t's features (with its heading where known), extracted once while `FEATURE_CACHE_BYTES`
        holds them."""
        if (features := self.cached.get(t)) is not None:
            return features
        heading = self.headings[t] if self.headings is not None else None
        features = self.features(np.asarray(open_rgb(self.paths[t])), heading)
        size = features.nbytes
        if self.cached_bytes + size <= FEATURE_CACHE_BYTES:
            self.cached[t], self.cached_bytes = features, self.cached_bytes + size
        return features

    def frame_candidates(self, t: int, order: np.ndarray, scores: np.ndarray, temperature: float):
        return self.candidates(self.frame_features(t), order, scores, temperature)

    def frame_around(self, t: int, lat: float, lon: float) -> VerifiedFix | None:
        return self.around(self.frame_features(t), lat, lon)

    def frame_inside(self, t: int, fix: Fix, scores: np.ndarray, temperature: float) -> Refinement | None:
        """Frame t searched inside its fused estimate `fix`; `scores`: every frame's [frames, states]."""
        point = np.array([fix.east, fix.north])
        return self.inside(self.frame_features(t), point, fix.radius_m, scores[t], temperature)

    def each(self, frames: Sequence[int], desc: str) -> Iterable[int]:
        """The frames of one verification pass, with its progress bar when asked for."""
        from tqdm import tqdm

        disable = None if self.progress else True  # None: tqdm shows it only on a terminal
        return tqdm(frames, desc=desc, unit="frame", disable=disable, file=sys.stderr, leave=False)


def track_flight(
    latlon: np.ndarray,
    scores: np.ndarray,
    times_s: np.ndarray,
    temperature: float,
    motion: MotionModel,
    top_k: int = 10,
    verifier: FrameVerifier | None = None,
    displacements: list[tuple[float, float] | None] | None = None,
) -> dict[str, np.ndarray]:
    """The estimates of the module doc, (lat, lon) [frames, 2] each, with `<name>_radius_m` [frames] for
    `posterior`, `verified` and `fused`; `top1` [frames] (the state ranked first) and, with a `verifier`,
    `verified_placed` (a homography placed the frame) / `fused_verified` [frames] bool and `reranked_top1`
    (the state first after verification). `displacements`: the autopilot's (east, north) metres from each
    frame's predecessor, when known."""
    order = np.argsort(-scores, axis=1, kind="stable")[:, :top_k]
    out = {"top_tile": latlon[order[:, 0]], "top1": order[:, 0]}
    out |= _estimates("posterior", _posteriors(latlon, scores, order, temperature))
    plane = Plane(latlon)
    dts = np.diff(times_s, prepend=times_s[0])
    smoothed = partial(smooth, plane.states, list(scores), list(dts), motion, temperature, displacements)
    fixes = smoothed()
    if verifier is None:
        out["fused"] = plane.to_latlon(np.array([(f.east, f.north) for f in fixes]))
        out["fused_radius_m"] = np.array([f.radius_m for f in fixes])
        return out
    refined = [
        verifier.frame_candidates(t, order[t], scores[t], temperature)
        for t in verifier.each(range(len(order)), "verify candidates")
    ]
    out |= _estimates("verified", refined)
    out["verified_placed"] = np.array([r.verified for r in refined])
    out["reranked_top1"] = np.array([top[r.order[0]] for r, top in zip(refined, order, strict=True)])
    search = partial(verifier.frame_inside, scores=scores, temperature=temperature)
    return out | _verified_track(plane, refined, fixes, verifier, smoothed, motion.outlier_p, times_s, search)


def _posteriors(latlon, scores, order, temperature: float) -> list[PositionEstimate]:
    """Each frame's posterior-weighted centre of its top candidates."""
    return [
        weighted_position(latlon[top, 0], latlon[top, 1], posterior(row[top], temperature))
        for row, top in zip(scores, order, strict=True)
    ]


def _estimates(name: str, estimates: Sequence) -> dict[str, np.ndarray]:
    """`name` ([frames, 2] lat, lon) and `name_radius_m` of per-frame estimates with lat, lon, radius_m."""
    return {
        name: np.array([(e.lat, e.lon) for e in estimates]),
        f"{name}_radius_m": np.array([e.radius_m for e in estimates]),
    }


def _verified_track(
    plane: Plane, refined, fixes, verifier, smoothed, outlier_p: float, times_s, search
) -> dict:
    """The fused track with verification in the loop: the frames their own candidates placed, then each
    other frame verified around its fused estimate, else inside it when the estimate is sure enough
    (`search`: a prior's search), as sharp evidence for the grid filter (`VERIFY_ROUNDS` times), and the
    Kalman smoother through them (`fused`, `fused_radius_m`, `fused_verified`)."""
    verified = {t: plane.point(r.lat, r.lon) for t, r in enumerate(refined) if r.verified}
    outvoted: set[int] = set()  # verified frames the grid filter disagrees with: tried again around the track
    for round_ in range(VERIFY_ROUNDS):
        estimates = plane.to_latlon(np.array([(f.east, f.north) for f in fixes]))
        unplaced = [t for t in range(len(fixes)) if t not in verified or t in outvoted]
        for t in verifier.each(unplaced, f"verify around the track {round_ + 1}/{VERIFY_ROUNDS}"):
            if (found := verifier.frame_around(t, *estimates[t])) is not None:
                verified[t] = plane.point(found.lat, found.lon)
            elif fixes[t].radius_m <= SURE_RADIUS_M and (inside := search(t, fixes[t])) and inside.verified:
                verified[t] = plane.point(inside.lat, inside.lon)
        evidence = [
            point_evidence(plane.states, verified[t], STATE_SIGMA_M, outlier_p) if t in verified else None
            for t in range(len(fixes))
        ]
        fixes = smoothed(evidence)
        outvoted = set(verified) - set(_agreeing(fixes, verified, plane.spacing_m))
    verified = _agreeing(fixes, verified, plane.spacing_m)
    track = _continuous(fixes, verified, times_s, plane.spacing_m)
    return {
        "fused": plane.to_latlon(track.positions),
        "fused_radius_m": track.radii_m,
        "fused_verified": np.array([t in verified and bool(track.used[t]) for t in range(len(fixes))]),
    }


def _agreeing(fixes: list[Fix], verified: dict[int, np.ndarray], spacing_m: float) -> dict[int, np.ndarray]:
    """The verified fixes the grid smoother agrees with: within its 95% radius (at least one gallery
    stride) of its fix. The grid weighs every frame's evidence, before and after, with an outlier share; a
    false verification it outvoted would otherwise start the Kalman track (a flight's first frame, placed on
    a look-alike 675 m away, pulled its next frames with it: docs/real-imagery.md)."""
    return {
        t: point
        for t, point in verified.items()
        if np.hypot(*(point - (fixes[t].east, fixes[t].north))) <= max(fixes[t].radius_m, spacing_m)
    }


def _continuous(fixes: list[Fix], verified: dict[int, np.ndarray], times_s: np.ndarray, spacing_m: float):
    """The Kalman smoother through the verified fixes and the grid filter's other positions."""
    points = np.array([verified.get(t, (f.east, f.north)) for t, f in enumerate(fixes)], dtype=np.float64)
    sigmas = np.array(
        [
            VERIFIED_SIGMA_M if t in verified else grid_fix_sigma(f.radius_m, spacing_m, VERIFIED_SIGMA_M)
            for t, f in enumerate(fixes)
        ]
    )
    return kalman_track(times_s, points, sigmas)


def recall_at_1(
    top1: np.ndarray, latlon: np.ndarray, truth: np.ndarray, within_m: float | None = None
) -> float:
    """Percent of frames whose first-ranked state lies within `within_m` of their true centre (default: the
    gallery's stride, so one of the few tiles centred nearest the truth counts, as in a sparse gallery the
    one tile of the place does)."""
    plane = Plane(latlon)
    radius = plane.spacing_m if within_m is None else within_m
    d = np.linalg.norm(plane.states[np.asarray(top1)] - plane.from_latlon(truth), axis=1)
    return float(100 * (d <= radius).mean())


def fit_temperature(scores: np.ndarray, latlon: np.ndarray, truth: np.ndarray, top_k: int = 10) -> float:
    """The softmax temperature that best explains which of each frame's top-k items is nearest the truth
    (a frame whose nearest item is not in its top-k is left out): `locate.posterior.calibrate_temperature`."""
    order = np.argsort(-scores, axis=1, kind="stable")[:, :top_k]
    nearest = []
    for point, top in zip(truth, order, strict=True):
        metres = geodesic_m(latlon, np.broadcast_to(point, latlon.shape))
        hit = np.flatnonzero(top == int(np.argmin(metres)))
        nearest.append(int(hit[0]) if len(hit) else -1)
    return calibrate_temperature(np.take_along_axis(scores, order, axis=1), np.array(nearest))
