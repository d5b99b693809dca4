"""A recorded flight localized frame by frame, refined and fused (`asa-track`), and measured in metres.

Three estimates per frame of the image-centre ground point:
- `per_frame`: the centre of the top-1 gallery item (what retrieval alone gives);
- `refined`: the posterior-weighted centre of the top-k items (`index.locate`); with verification
  (`refine=True`, `index.refine`), where the homography to the best verified of the top candidates puts the
  frame's centre, else the top-1 item's centre;
- `fused`: the forward-backward smoothed grid filter over every positioned gallery item (`index.track`).
  With verification, the frames their own candidates placed, and then each other frame verified against
  the orthophoto around its fused estimate, are fixes; they enter the grid filter as sharp evidence
  (`VERIFY_ROUNDS` times, so a corrected track lets more frames verify), and a constant-velocity Kalman
  smoother (`index.kalman`) through the fixes and the grid filter's positions of the other frames gives
  the final track in metres.
Frame times come from the folder's `poses.csv` (`time_s`, as `asa-synth --flights` writes it), else from
the frames' EXIF capture times (all of them, never going back), else from the file order at
`frame_interval_s`.
"""

from __future__ import annotations

import csv
import warnings
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np
from PIL import Image
from pyproj import Geod

from index.embed import Embedder
from index.errors import IndexConfigError
from index.flights import FlightRecordWarning
from index.flights import read_flight as flight_records
from index.gallery import GalleryIndex
from index.kalman import grid_fix_sigma, kalman_track
from index.locate import Plane, posterior, weighted_position
from index.query import describe_files
from index.refine import VERIFIED_SIGMA_M, GalleryVerifier, VerifiedFix
from index.track import Fix, MotionModel, point_evidence, smooth

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
MAX_STATES = 50_000  # the filter holds every positioned gallery vector in memory (50k x 1536-d: 300 MB)
BATCH = 32
THRESHOLDS_M = (25, 50)
VERIFY_ROUNDS = 2
STATE_SIGMA_M = 20.0  # a verified fix's spread over the grid filter's states (about half the tile stride)


@dataclass(frozen=True)
class FlightFrames:
    paths: list[Path]
    times_s: np.ndarray
    truth: np.ndarray | None  # [n, 2] (lat, lon) of the image-centre ground points, when known
    displacements: list[tuple[float, float] | None] | None = None  # autopilot (east, north) m since the last


def read_flight(folder: Path, truth_csv: Path | None = None, frame_interval_s: float = 1.0) -> FlightFrames:
    """The frames of a flight folder in name order, their times and (optionally) their true centres."""
    if not folder.is_dir():
        raise IndexConfigError(f"{folder}: not a folder of flight frames")
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise IndexConfigError(f"{folder}: no .jpg/.jpeg/.png frames")
    table = truth_csv or (folder / "poses.csv" if (folder / "poses.csv").is_file() else None)
    rows = {}
    if table is not None:
        with Path(table).open(newline="") as f:
            rows = {row["file"]: row for row in csv.DictReader(f)}
        missing = [p.name for p in paths if p.name not in rows]
        if missing:
            raise IndexConfigError(f"{table}: no pose for {', '.join(missing[:3])}")
    if rows and all("time_s" in rows[p.name] for p in paths):
        times = np.array([float(rows[p.name]["time_s"]) for p in paths])
    else:
        times = exif_times(folder, paths)
        if times is None:
            times = np.arange(len(paths)) * frame_interval_s
    truth = None
    if truth_csv is not None:
        if not all({"centre_lat", "centre_lon"} <= set(rows[p.name]) for p in paths):
            raise IndexConfigError(
                f"{truth_csv}: needs centre_lat and centre_lon columns (asa-synth poses.csv)"
            )
        truth = np.array(
            [[float(rows[p.name]["centre_lat"]), float(rows[p.name]["centre_lon"])] for p in paths]
        )
    moves = None
    if rows and all({"east_m", "north_m"} <= set(rows[p.name]) for p in paths):
        moves = [(float(rows[p.name]["east_m"]), float(rows[p.name]["north_m"])) for p in paths]
    return FlightFrames(paths, times, truth, moves)


def exif_times(folder: Path, paths: list[Path]) -> np.ndarray | None:
    """Seconds since the first frame from the frames' EXIF capture times (`index.flights`' rules:
    DateTimeOriginal with sub-seconds), or None unless every frame has one and they never go back."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FlightRecordWarning)  # unreadable files are simply not timed
        records = {Path(r.path).name: r for r in flight_records(folder)}
    stamps = [records[p.name].timestamp if p.name in records else None for p in paths]
    if not all(stamps):
        return None
    moments = [datetime.fromisoformat(s) for s in stamps]
    if len({m.tzinfo is None for m in moments}) > 1:
        return None  # some with an offset, some camera-local: not comparable
    seconds = np.array([(m - moments[0]).total_seconds() for m in moments])
    return seconds if np.all(np.diff(seconds) >= 0) else None


def gallery_states(index: GalleryIndex) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ids, [N, 2] lat/lon, [N, dim] unit vectors) of every positioned gallery item."""
    if len(index) > MAX_STATES:
        raise IndexConfigError(
            f"the gallery has {len(index)} items; the flight filter holds at most {MAX_STATES}"
        )
    records = index.table.records(list(range(len(index))))
    ids = np.array([i for i, r in records.items() if r.has_position], dtype=np.int64)
    if not len(ids):
        raise IndexConfigError("no gallery item has a position: nothing to track over")
    latlon = np.array([[records[i].lat, records[i].lon] for i in ids])
    return ids, latlon, index.index.reconstruct_batch(ids)


@dataclass(frozen=True)
class FlightScores:
    ids: np.ndarray  # [N] gallery ids of the positioned items (the filter's states)
    latlon: np.ndarray  # [N, 2]
    scores: np.ndarray  # [frames, N] cosine scores of every frame against every state
    descriptors: np.ndarray  # [frames, dim] the frames' unit descriptors


def frame_scores(embedder: Embedder, index: GalleryIndex, flight: FlightFrames) -> FlightScores:
    """Every frame's scores against every positioned gallery item."""
    ids, latlon, vectors = gallery_states(index)
    paths = [str(p) for p in flight.paths]
    descriptors = np.concatenate(
        [describe_files(embedder, paths[i : i + BATCH]) for i in range(0, len(paths), BATCH)]
    )
    return FlightScores(ids, latlon, descriptors @ vectors.T, descriptors)  # both unit-norm


class FrameVerifier(GalleryVerifier):
    """`GalleryVerifier` over a flight's frames by index, read from disk at full resolution."""

    def __init__(self, index: GalleryIndex, flight: FlightFrames, states: FlightScores) -> None:
        super().__init__(index.table.records([int(i) for i in states.ids]), states.ids, states.latlon)
        self.paths = flight.paths

    def image(self, t: int) -> np.ndarray:
        with Image.open(self.paths[t]) as image:
            return np.asarray(image.convert("RGB"))

    def frame_candidates(self, t: int, order: np.ndarray, scores: np.ndarray, temperature: float):
        return self.candidates(self.image(t), order, scores, temperature)

    def frame_around(self, t: int, lat: float, lon: float) -> VerifiedFix | None:
        return self.around(self.image(t), lat, lon)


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
    """Per-frame, refined and fused (lat, lon) estimates [frames, 2], `<name>_radius_m` [frames] for the
    refined and fused ones, `top1` [frames] (the state ranked first) and, with a `verifier`,
    `refined_verified` / `fused_verified` [frames] bool and `reranked_top1` (first after verification).
    `displacements`: the autopilot's (east, north) metres from each frame's predecessor, when known."""
    order = np.argsort(-scores, axis=1, kind="stable")[:, :top_k]
    out = {"per_frame": latlon[order[:, 0]], "top1": order[:, 0]}
    if verifier is None:
        refined = [
            weighted_position(latlon[top, 0], latlon[top, 1], posterior(row[top], temperature))
            for row, top in zip(scores, order, strict=True)
        ]
    else:
        refined = [verifier.frame_candidates(t, top, scores[t], temperature) for t, top in enumerate(order)]
        out["refined_verified"] = np.array([r.verified for r in refined])
        out["reranked_top1"] = np.array([top[r.order[0]] for r, top in zip(refined, order, strict=True)])
    out["refined"] = np.array([(e.lat, e.lon) for e in refined])
    out["refined_radius_m"] = np.array([e.radius_m for e in refined])
    plane = Plane(latlon)
    dts = np.diff(times_s, prepend=times_s[0])
    fixes = smooth(plane.states, list(scores), list(dts), motion, temperature, displacements)
    if verifier is None:
        out["fused"] = plane.to_latlon(np.array([(f.east, f.north) for f in fixes]))
        out["fused_radius_m"] = np.array([f.radius_m for f in fixes])
        return out
    verified = {  # frames their own candidates placed, then frames verified around their estimates
        t: plane.from_latlon(np.array([[r.lat, r.lon]]))[0] for t, r in enumerate(refined) if r.verified
    }
    for _ in range(VERIFY_ROUNDS):
        estimates = plane.to_latlon(np.array([(f.east, f.north) for f in fixes]))
        for t in range(len(fixes)):
            if t not in verified and (found := verifier.frame_around(t, *estimates[t])) is not None:
                verified[t] = plane.from_latlon(np.array([[found.lat, found.lon]]))[0]
        evidence = [
            point_evidence(plane.states, verified[t], STATE_SIGMA_M, motion.outlier_p)
            if t in verified
            else None
            for t in range(len(fixes))
        ]
        fixes = smooth(plane.states, list(scores), list(dts), motion, temperature, displacements, evidence)
    track = _continuous(fixes, verified, times_s, plane.spacing_m)
    out["fused"] = plane.to_latlon(track.positions)
    out["fused_radius_m"] = track.radii_m
    out["fused_verified"] = np.array([t in verified and bool(track.used[t]) for t in range(len(fixes))])
    return out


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


def error_metrics(estimates: np.ndarray, truth: np.ndarray) -> dict[str, float | int]:
    """Metres between estimated and true (lat, lon): median, mean, p95, shares within 25 / 50 m, frames."""
    _, _, metres = Geod(ellps="WGS84").inv(estimates[:, 1], estimates[:, 0], truth[:, 1], truth[:, 0])
    metres = np.asarray(metres)
    return {
        "median_m": float(np.median(metres)),
        "mean_m": float(metres.mean()),
        "p95_m": float(np.percentile(metres, 95)),
        **{f"within_{k}m": float(100 * (metres <= k).mean()) for k in THRESHOLDS_M},
        "frames": len(metres),
    }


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
    (a frame whose nearest item is not in its top-k is left out): `index.locate.calibrate_temperature`."""
    from index.locate import calibrate_temperature

    order = np.argsort(-scores, axis=1, kind="stable")[:, :top_k]
    geod = Geod(ellps="WGS84")
    nearest = []
    for (lat, lon), top in zip(truth, order, strict=True):
        _, _, metres = geod.inv(
            latlon[:, 1], latlon[:, 0], np.full(len(latlon), lon), np.full(len(latlon), lat)
        )
        hit = np.flatnonzero(top == int(np.argmin(metres)))
        nearest.append(int(hit[0]) if len(hit) else -1)
    return calibrate_temperature(np.take_along_axis(scores, order, axis=1), np.array(nearest))
