"""Metres on synthetic flights (issue 14): each estimate's errors and the cost of a frame.

Three conditions over world seed `--seed` (one that training never saw), the committed demo model, and a
gallery of the exported world cut into 140 m tiles every 35 m:
- `oblique`: `--flights` flights of 1 km, a frame every 30 m at 120 m altitude, 45 deg below the horizon;
- `nadir`: the same flights looking straight down (a world of its own: a nadir frame sees less ground);
- `outliers`: the first oblique flight with every third frame replaced by a frame of another flight taken
  at least 300 m away (the truth stays where the drone was: the filter must not follow the stranger).
The softmax temperature is fitted (`locate.flight.fit_temperature`) on two oblique flights over the
world of `--calibrate-seed` (default 1, the demo model's first training world), not on the test world.
Frames are `--frame-size` px (a real camera's frames are larger than the model's input; the model
resizes, verification uses them whole). Every estimate is reported with `asa-track`'s metrics, and the
flight replayed frame by frame through a live track (`locate.live`, what `/tracks` runs: online, no
smoothing) too; the cost per frame is split into describing a frame (the model + scoring every gallery
item), verification, the filters, and a live track's step.

Verification uses the matcher `ASA_MATCHER` names (else the default); with `--stored-features` each gallery
first gets that matcher's features stored (`asa-features`, kept in DIR), so verification reads them as a
server or `asa-track` on such an index does.

Usage: python bench/tracking.py --work DIR [--flights 4] [--seed 11] [--frame-size 480] [--json OUT]
       [--only oblique|nadir|outliers ...] [--limit N] [--stored-features]
(DIR keeps the generated sets and indexes: a second run reuses them. `--only` / `--limit N` (the first N
flights of each condition) make a short run, e.g. the quiet timing run of docs/benchmarks.md.)
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from index.cli.index import main as index_main  # noqa: E402
from index.gallery import GalleryIndex  # noqa: E402
from index.store import haversine_m  # noqa: E402
from index.torch_describer import TorchDescriber  # noqa: E402
from locate.flight import (  # noqa: E402
    FrameVerifier,
    fit_temperature,
    frame_scores,
    read_frames,
    recall_at_1,
    track_flight,
)
from locate.grid import MotionModel  # noqa: E402
from locate.live import LiveTrack  # noqa: E402
from locate.matchers import matcher_named  # noqa: E402
from model.checkpoint import DEMO_CHECKPOINT  # noqa: E402
from model.images import open_rgb  # noqa: E402
from model.metres import metre_errors  # noqa: E402
from model.poses import POSES_FILE, Pose, read_poses  # noqa: E402
from synth.cli.synth import main as synth_main  # noqa: E402

ESTIMATES = ("top_tile", "posterior", "verified", "fused")  # as locate.flight names them
CONDITIONS = ("oblique", "nadir", "outliers")
STRANGER_M = 300.0


def make_set(root: Path, seed: int, flights: int, frame_size: int, pitch: float, checkpoint: Path) -> Path:
    """An asa-synth set with flights and its world GeoTIFF, then its 140 m / 35 m gallery index built with
    `checkpoint`."""
    made = root / "flights"
    if not (root / "synth.json").is_file() or len(list(made.iterdir()) if made.is_dir() else []) < flights:
        args = ["--out", str(root), "--seed", str(seed), "--train-locations", "0", "--test-locations", "4"]
        args += ["--distractors", "0", "--views", "1", "--size", "160", "--flights", str(flights)]
        args += ["--flight-size", str(frame_size), "--pitch-deg", f"{pitch:g}", "--quiet", "--overwrite"]
        if synth_main([*args, "--export-world", str(root / "world.tif")]) != 0:
            raise SystemExit(f"asa-synth failed for {root}")
    index = root / "index"
    if not (index / "manifest.json").is_file():
        build = ["build", "--view", "satellite", "--out", str(index), "--geotiff", str(root / "world.tif")]
        build += ["--checkpoint", str(checkpoint)]
        if index_main([*build, "--tile-size-m", "140", "--stride-m", "35", "--no-progress"]) != 0:
            raise SystemExit(f"asa-index build failed for {root}")
    return index


def strangers_flight(root: Path) -> Path:
    """flight-01 with every third frame replaced by a frame of another flight >= STRANGER_M away."""
    out = root / "flights-outliers" / "flight-01"
    if (out / POSES_FILE).is_file():
        return out
    out.mkdir(parents=True, exist_ok=True)
    own = read_poses(root / "flights" / "flight-01" / POSES_FILE).values()
    others = [
        (folder, pose) for folder in sorted((root / "flights").iterdir()) if folder.name != "flight-01"
        for pose in read_poses(folder / POSES_FILE).values()
    ]  # fmt: skip
    for k, pose in enumerate(own):
        source = root / "flights" / "flight-01" / pose.file
        if k % 3 == 2:
            folder, stranger = max(others, key=lambda o: _metres(pose, o[1]))
            if _metres(pose, stranger) < STRANGER_M:
                raise SystemExit("no frame of another flight is far enough: use more --flights")
            source = folder / stranger.file
        shutil.copyfile(source, out / pose.file)
    shutil.copyfile(root / "flights" / "flight-01" / POSES_FILE, out / POSES_FILE)
    return out


def _metres(a: Pose, b: Pose) -> float:
    return float(haversine_m(a.centre_lat, a.centre_lon, b.centre_lat, b.centre_lon))


def calibrate(describer: TorchDescriber, checkpoint: Path, root: Path, seed: int, frame_size: int) -> float:
    """The temperature that best explains which top-10 tile is nearest the truth, over two oblique flights
    of another world."""
    index_dir = make_set(root, seed, 2, frame_size, 45.0, checkpoint)
    index = GalleryIndex.open(index_dir, describer.checkpoint_sha256)
    try:
        scores, truths = [], []
        for folder in sorted((root / "flights").iterdir()):
            flight = read_frames(folder, folder / POSES_FILE)
            scored = frame_scores(describer, index, flight)
            scores.append(scored.scores)
            truths.append(flight.truth)
    finally:
        index.close()
    return fit_temperature(np.concatenate(scores), scored.latlon, np.concatenate(truths))


def run_flight(describer: TorchDescriber, index_dir: Path, folder: Path, temperature: float) -> dict:
    flight = read_frames(folder, folder / POSES_FILE)
    index = GalleryIndex.open(index_dir, describer.checkpoint_sha256)
    try:
        started = time.perf_counter()
        scored = frame_scores(describer, index, flight)
        describe_s = time.perf_counter() - started
        motion = MotionModel()
        started = time.perf_counter()
        plain = track_flight(scored.latlon, scored.scores, flight.times_s, temperature, motion)
        filter_s = time.perf_counter() - started
        verifier = FrameVerifier(flight, scored.states)
        started = time.perf_counter()
        verified = track_flight(
            scored.latlon, scored.scores, flight.times_s, temperature, motion, 10, verifier
        )
        refine_total_s = time.perf_counter() - started
        started = time.perf_counter()
        live = live_replay(flight, scored, temperature, motion, verifier)
        live_s = time.perf_counter() - started
    finally:
        index.close()
    n = len(flight.paths)
    row = {
        "frames": n,
        "retrieval_only": {k: metre_errors(plain[k], flight.truth) for k in ("posterior", "fused")},
        "metrics": {k: metre_errors(verified[k], flight.truth) for k in ESTIMATES},
        "live": metre_errors(live, flight.truth),
        "verified_percent": {
            "candidates": float(100 * verified["verified_placed"].mean()),
            "fused": float(100 * verified["fused_verified"].mean()),
        },
        "recall_at_1": recall_at_1(verified["top1"], scored.latlon, flight.truth),
        "recall_at_1_reranked": recall_at_1(verified["reranked_top1"], scored.latlon, flight.truth),
        "ms_per_frame": {
            "describe": 1000 * describe_s / n,
            "grid_filter": 1000 * filter_s / n,
            "verification": 1000 * verifier.seconds / n,
            "refined_filters": 1000 * (refine_total_s - verifier.seconds) / n,
            "live_step": 1000 * live_s / n,
        },
    }
    return row


def live_replay(flight, scored, temperature: float, motion: MotionModel, verifier) -> np.ndarray:
    """The flight replayed frame by frame through a live track (`locate.live`, what `/tracks` runs):
    [frames, 2] its online estimates (each frame's time includes reading it from disk)."""
    states, frames = scored.states, len(flight.paths)  # the flight's states; the recorded pass's matcher
    track = LiveTrack(states, motion, temperature, max_frames=frames, matcher=verifier.matcher)
    out = []
    for t, descriptor in enumerate(scored.descriptors):
        image = np.asarray(open_rgb(flight.paths[t]))  # read and extracted again, as /tracks would
        heading = flight.headings[t] if flight.headings is not None else None
        fix = track.step(descriptor, image, float(flight.times_s[t]), heading_deg=heading)
        out.append((fix.lat, fix.lon))
    return np.array(out)


def pooled(rows: list[dict]) -> dict:
    """Frame-weighted means of the per-flight metrics (medians and p95 are per flight: see the rows)."""
    total = sum(r["frames"] for r in rows)
    out = {}
    for k in ESTIMATES:
        out[k] = {
            m: sum(r["metrics"][k][m] * r["frames"] for r in rows) / total
            for m in ("median_m", "mean_m", "p95_m", "MA@25m", "MA@50m")
        }
    return out


def markdown(results: dict) -> str:
    lines = [
        "| condition | flight | estimate | median (m) | mean (m) | p95 (m) | within 25 m | within 50 m |"
    ]
    lines.append("|---|---|---|---|---|---|---|---|")
    for condition, flights in results["conditions"].items():
        for name, row in flights.items():
            for k in ESTIMATES:
                m = row["metrics"][k]
                lines.append(
                    f"| {condition} | {name} | {k} | {m['median_m']:.1f} | {m['mean_m']:.1f} | "
                    f"{m['p95_m']:.1f} | {m['MA@25m']:.1f} % | {m['MA@50m']:.1f} % |"
                )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, required=True, help="folder for the generated sets and indexes")
    parser.add_argument("--flights", type=int, default=4)
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--frame-size", type=int, default=480)
    parser.add_argument(
        "--calibrate-seed", type=int, default=1, help="world whose flights fit the temperature"
    )
    parser.add_argument("--checkpoint", type=Path, default=DEMO_CHECKPOINT)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--only", action="append", choices=CONDITIONS)
    parser.add_argument("--limit", type=int, default=0, help="the first N flights per condition (0: all)")
    parser.add_argument(
        "--stored-features", action="store_true", help="store the matcher's gallery features first"
    )
    return parser


def store_features(index_dir: Path) -> None:
    """The matcher's features of the gallery, stored once (a later run finds them)."""
    from locate.features import extract_gallery_features

    matcher = matcher_named()
    if matcher.name not in GalleryIndex.open(index_dir).local_features:
        report = extract_gallery_features(index_dir, matcher, progress=False)
        print(f"{index_dir}: {report.name} features of {report.items} items in {report.seconds:.0f} s")


def run_conditions(args: argparse.Namespace, describer: TorchDescriber, temperature: float) -> dict:
    """{condition: {flight: row}} for the conditions asked for (`--only`), building the sets as needed."""
    wanted = set(args.only or CONDITIONS)
    roots = {"oblique": args.work / "oblique", "nadir": args.work / "nadir"}
    indexes = {
        name: make_set(roots[name], args.seed, args.flights, args.frame_size, pitch, args.checkpoint)
        for name, pitch in (("oblique", 45.0), ("nadir", 90.0))
    }
    if args.stored_features:
        for index in indexes.values():
            store_features(index)
    conditions: dict[str, dict] = {c: {} for c in CONDITIONS if c in wanted}
    for condition in ("oblique", "nadir"):
        if condition not in wanted:
            continue
        for folder in sorted((roots[condition] / "flights").iterdir())[: args.limit or None]:
            row = run_flight(describer, indexes[condition], folder, temperature)
            conditions[condition][folder.name] = row
            fused, live = json.dumps(row["metrics"]["fused"]), json.dumps(row["live"])
            print(condition, folder.name, fused, "live", live)
    if "outliers" in wanted:
        outliers = strangers_flight(roots["oblique"])
        conditions["outliers"]["flight-01"] = run_flight(describer, indexes["oblique"], outliers, temperature)
    return conditions


def main() -> int:
    parser = build_parser()
    args = parser.parse_args()
    if args.flights < 2:
        parser.error("--flights must be >= 2 (the outlier flight borrows frames of another flight)")
    describer = TorchDescriber.from_checkpoint(args.checkpoint, "cpu")
    temperature = calibrate(
        describer, args.checkpoint, args.work / "calibration", args.calibrate_seed, args.frame_size
    )
    print(f"temperature {temperature:g} (fitted on world seed {args.calibrate_seed})")
    conditions = run_conditions(args, describer, temperature)
    results = {
        "setup": vars(args) | {"work": str(args.work), "checkpoint": str(args.checkpoint)},
        "matcher": matcher_named().name,
        "temperature": temperature,
        "conditions": conditions,
        "pooled": {c: pooled(list(rows.values())) for c, rows in conditions.items()},
    }
    if args.json:  # first: the tables are views of this record
        args.json.write_text(json.dumps(results, indent=2, default=str) + "\n")
    print(markdown(results))
    for condition, rows in conditions.items():
        costs = {
            k: np.mean([r["ms_per_frame"][k] for r in rows.values()])
            for k in rows["flight-01"]["ms_per_frame"]
        }
        print(condition, "ms per frame:", {k: round(v, 1) for k, v in costs.items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
