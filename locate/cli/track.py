"""`asa-track INDEX_DIR FLIGHT_DIR`: localize a recorded flight frame by frame, refine and fuse the estimates.

Example (a synthetic flight, with its ground truth):
    asa-track indexes/region data/region/flights/flight-01 --truth data/region/flights/flight-01/poses.csv \\
              --json track.json
Bad arguments end with one `asa-track: error: ...` line and exit 2.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np

from locate.posterior import DEFAULT_TEMPERATURE
from model.checkpoint import DEMO_CHECKPOINT
from model.errors import exit_code_of
from model.metres import metre_errors

PROG = "asa-track"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0].split(": ", 1)[1])
    parser.add_argument("index", type=Path, help="a satellite index directory (asa-index build)")
    parser.add_argument("flight", type=Path, help="a folder of frames (name order; poses.csv gives times)")
    parser.add_argument("--checkpoint", type=Path, default=DEMO_CHECKPOINT, help="default: the demo model")
    parser.add_argument(
        "--truth", type=Path, help="poses.csv with centre_lat / centre_lon: adds metre errors"
    )
    parser.add_argument(
        "--temperature", type=float, default=DEFAULT_TEMPERATURE, help="softmax temperature of the scores"
    )
    parser.add_argument(
        "--fit-temperature", action="store_true", help="fit the temperature on --truth and report it"
    )
    parser.add_argument("--max-speed-m-s", type=float, default=20.0, help="motion model bound")
    parser.add_argument("--top-k", type=int, default=10, help="candidates of the posterior and verification")
    parser.add_argument(
        "--refine",
        action=argparse.BooleanOptionalAction,
        help="verify frames against the gallery's pixels (local features + RANSAC; the [refine] extra); by "
        "default on where OpenCV is installed",
    )
    parser.add_argument(
        "--matcher",
        help="sift, aliked or disk (default: $ASA_MATCHER, else aliked where installed, else sift); frames "
        "are turned north-up by the heading of poses.csv or their EXIF / XMP where known",
    )
    parser.add_argument("--frame-interval-s", type=float, default=1.0, help="when no poses.csv gives times")
    parser.add_argument("--device", default="auto", help="cpu, cuda, ... (default: cuda if available)")
    parser.add_argument("--json", type=Path, help="write the estimates (and metrics) here")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    return parser


def run(args: argparse.Namespace) -> int:
    from index.errors import IndexConfigError
    from locate.matchers import matcher_named
    from locate.verify import require_opencv

    if args.fit_temperature and args.truth is None:
        raise IndexConfigError("--fit-temperature needs --truth")
    if not (args.temperature > 0 and args.top_k >= 1 and args.frame_interval_s > 0):
        raise IndexConfigError("need --temperature > 0, --top-k >= 1 and --frame-interval-s > 0")
    if args.refine:
        require_opencv()
    elif args.refine is None:
        args.refine = opencv_installed()
    args.matcher = matcher_named(args.matcher) if args.refine else None  # loaded (or refused) up front
    flight, temperature, estimates, verifier, latlon = _track(args)
    names = estimate_names(estimates)
    report = {"temperature": temperature, "refine": args.refine, "frames": _frames(flight, estimates, names)}
    if args.matcher is not None:
        report["matcher"] = args.matcher.name
    if verifier is not None:
        report["verification"] = _verification(estimates, verifier, latlon, flight.truth)
        print(_verification_line(report["verification"]))
    if flight.truth is not None:
        report["metrics"] = {name: metre_errors(estimates[name], flight.truth) for name in names}
        print(metrics_table(report["metrics"]))
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        print(f"{len(flight.paths)} frames' positions written to {args.json}", file=sys.stderr)
    else:
        print(positions_table(report["frames"]))
    print(f"{len(flight.paths)} frames, temperature {temperature:g}", file=sys.stderr)
    return 0


def opencv_installed() -> bool:
    return importlib.util.find_spec("cv2") is not None


def estimate_names(estimates: dict[str, np.ndarray]) -> list[str]:
    """The estimates a track has, in the order of the module doc of `locate.flight`."""
    return [name for name in ("top_tile", "posterior", "verified", "fused") if name in estimates]


def metrics_table(metrics: dict[str, dict]) -> str:
    return "\n".join(
        f"{name:<10} median {row['median_m']:7.1f} m  mean {row['mean_m']:7.1f} m  "
        f"p95 {row['p95_m']:7.1f} m  within 25 m {row['MA@25m']:5.1f}%  50 m {row['MA@50m']:5.1f}%"
        for name, row in metrics.items()
    )


def positions_table(frames: list[dict]) -> str:
    """The final (fused) position of each frame: file, time, lat, lon, 95 % radius, verified."""
    lines = [f"{'file':<20} {'time_s':>8} {'lat':>12} {'lon':>12} {'radius_m':>9}  verified"]
    for row in frames:
        fused = row["fused"]
        verified = {True: "yes", False: "no"}.get(fused.get("verified"), "-")
        lines.append(
            f"{row['file']:<20} {row['time_s']:8.2f} {fused['lat']:12.7f} {fused['lon']:12.7f} "
            f"{fused['radius_m']:9.1f}  {verified}"
        )
    return "\n".join(lines)


def _track(args: argparse.Namespace):
    """The flight read, described and tracked: (flight, temperature, estimates, verifier, states' lat/lon)."""
    from index.gallery import GalleryIndex
    from index.torch_describer import TorchDescriber
    from locate.flight import FrameVerifier, fit_temperature, frame_scores, read_frames, track_flight
    from locate.grid import MotionModel

    flight = read_frames(args.flight, args.truth, args.frame_interval_s)
    describer = TorchDescriber.from_checkpoint(args.checkpoint, args.device)
    index = GalleryIndex.open(args.index, describer.checkpoint_sha256)
    try:
        scored = frame_scores(describer, index, flight)
    finally:
        index.close()
    temperature = args.temperature
    if args.fit_temperature:
        temperature = fit_temperature(scored.scores, scored.latlon, flight.truth, args.top_k)
    motion = MotionModel(max_speed_m_s=args.max_speed_m_s)
    verifier = None
    if args.refine:
        verifier = FrameVerifier(flight, scored.states, not args.no_progress, args.matcher)
    estimates = track_flight(
        scored.latlon, scored.scores, flight.times_s, temperature, motion, args.top_k, verifier,
        flight.displacements,
    )  # fmt: skip
    return flight, temperature, estimates, verifier, scored.latlon


def _frames(flight, estimates: dict[str, np.ndarray], names: list[str]) -> list[dict]:
    rows = []
    for k, path in enumerate(flight.paths):
        row = {"file": path.name, "time_s": float(flight.times_s[k])}
        row["top_tile"] = [float(v) for v in estimates["top_tile"][k]]
        for name in names[1:]:
            lat, lon = estimates[name][k]
            row[name] = {
                "lat": float(lat),
                "lon": float(lon),
                "radius_m": float(estimates[f"{name}_radius_m"][k]),
            }
        if "verified" in row:
            row["verified"]["placed"] = bool(estimates["verified_placed"][k])
            row["fused"]["verified"] = bool(estimates["fused_verified"][k])
        rows.append(row)
    return rows


def _verification(estimates: dict[str, np.ndarray], verifier, latlon: np.ndarray, truth) -> dict:
    """How often verification succeeded (the top candidates; the flight's frames around their estimates,
    every attempt counted) and, with the truth, R@1 before and after the re-ranking."""
    out = {
        "candidates_verified_percent": float(100 * estimates["verified_placed"].mean()),
        "fused_verified_percent": float(100 * estimates["fused_verified"].mean()),
        "attempts": verifier.attempts,
        "successes": verifier.successes,
    }
    if truth is not None:
        from locate.flight import recall_at_1

        out["recall_at_1"] = recall_at_1(estimates["top1"], latlon, truth)
        out["recall_at_1_reranked"] = recall_at_1(estimates["reranked_top1"], latlon, truth)
    return out


def _verification_line(v: dict) -> str:
    line = (
        f"verified: {v['candidates_verified_percent']:.1f}% of frames by their top candidates, "
        f"{v['fused_verified_percent']:.1f}% in the fused track"
    )
    if "recall_at_1" in v:
        line += f"; R@1 {v['recall_at_1']:.1f}% -> {v['recall_at_1_reranked']:.1f}% after re-ranking"
    return line


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return exit_code_of(PROG, lambda: run(args))


if __name__ == "__main__":
    raise SystemExit(main())
