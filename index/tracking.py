"""A recorded flight localized frame by frame, refined and fused (`asa-track`), and measured in metres.

Three estimates per frame of the image-centre ground point:
- `per_frame`: the centre of the top-1 gallery item (what retrieval alone gives);
- `refined`: the posterior-weighted centre of the top-k items (`index.locate`);
- `fused`: the forward-backward smoothed grid filter over every positioned gallery item (`index.track`).
Frame times come from the folder's `poses.csv` (`time_s`, as `asa-synth --flights` writes it) or from the
file order at `frame_interval_s`.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pyproj import Geod

from index.embed import Embedder
from index.errors import IndexConfigError
from index.gallery import GalleryIndex
from index.locate import local_plane, posterior, weighted_position
from index.query import describe_files
from index.track import MotionModel, smooth

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
MAX_STATES = 50_000  # the filter holds every positioned gallery vector in memory (50k x 1536-d: 300 MB)
BATCH = 32
THRESHOLDS_M = (25, 50)


@dataclass(frozen=True)
class FlightFrames:
    paths: list[Path]
    times_s: np.ndarray
    truth: np.ndarray | None  # [n, 2] (lat, lon) of the image-centre ground points, when known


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
    return FlightFrames(paths, times, truth)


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


def frame_scores(
    embedder: Embedder, index: GalleryIndex, flight: FlightFrames
) -> tuple[np.ndarray, np.ndarray]:
    """([N, 2] lat/lon of the positioned gallery items, [frames, N] cosine scores of every frame)."""
    _, latlon, vectors = gallery_states(index)
    paths = [str(p) for p in flight.paths]
    descriptors = np.concatenate(
        [describe_files(embedder, paths[i : i + BATCH]) for i in range(0, len(paths), BATCH)]
    )
    return latlon, descriptors @ vectors.T  # both unit-norm


def track_flight(
    latlon: np.ndarray,
    scores: np.ndarray,
    times_s: np.ndarray,
    temperature: float,
    motion: MotionModel,
    top_k: int = 10,
) -> dict[str, np.ndarray]:
    """Per-frame, refined and fused (lat, lon) estimates [frames, 2], and `<name>_radius_m` [frames] for
    the refined and fused ones."""
    order = np.argsort(-scores, axis=1, kind="stable")[:, :top_k]
    refined = [
        weighted_position(latlon[top, 0], latlon[top, 1], posterior(row[top], temperature))
        for row, top in zip(scores, order, strict=True)
    ]
    forward, inverse = local_plane(float(latlon[:, 0].mean()), float(latlon[:, 1].mean()))
    plane = np.stack(forward.transform(latlon[:, 1], latlon[:, 0]), axis=1)
    dts = np.diff(times_s, prepend=times_s[0])
    fixes = smooth(plane, list(scores), list(dts), motion, temperature)
    lon, lat = inverse.transform([f.east for f in fixes], [f.north for f in fixes])
    return {
        "per_frame": latlon[order[:, 0]],
        "refined": np.array([(e.lat, e.lon) for e in refined]),
        "refined_radius_m": np.array([e.radius_m for e in refined]),
        "fused": np.stack([np.asarray(lat), np.asarray(lon)], axis=1),
        "fused_radius_m": np.array([f.radius_m for f in fixes]),
    }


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
