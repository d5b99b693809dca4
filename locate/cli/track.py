"""`asa-track INDEX_DIR FLIGHT_DIR`: localize a recorded flight frame by frame, refine and fuse the estimates.

Example (a synthetic flight, with its ground truth):
    asa-track indexes/region data/region/flights/flight-01 --truth data/region/flights/flight-01/poses.csv \\
              --json track.json
Bad arguments end with one `asa-track: error: ...` line and exit 2.
"""

from __future__ import annotations

import argparse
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
    parser.add_argument("--top-k", type=int, default=10, help="candidates of the refined estimate")
    parser.add_argument(
        "--refine",
        action="store_true",
        help="verify frames against the gallery's pixels (SIFT + RANSAC; needs the [refine] extra)",
    )
    parser.add_argument("--frame-interval-s", type=float, default=1.0, help="when no poses.csv gives times")
    parser.add_argument("--device", default="auto", help="cpu, cuda, ... (default: cuda if available)")
    parser.add_argument("--json", type=Path, help="write the estimates (and metrics) here")
    return parser


ESTIMATES = ("per_frame", "refined", "fused")


def run(args: argparse.Namespace) -> int:
    from index.errors import IndexConfigError
    from locate.verify import require_opencv

    if args.fit_temperature and args.truth is None:
        raise IndexConfigError("--fit-temperature needs --truth")
    if not (args.temperature > 0 and args.top_k >= 1 and args.frame_interval_s > 0):
        raise IndexConfigError("need --temperature > 0, --top-k >= 1 and --frame-interval-s > 0")
    if args.refine:
        require_opencv()
    flight, temperature, estimates, verifier, latlon = _track(args)
    report = {"temperature": temperature, "refine": args.refine, "frames": _frames(flight, estimates)}
    if verifier is not None:
        report["verification"] = _verification(estimates, verifier, latlon, flight.truth)
        print(_verification_line(report["verification"]))
    if flight.truth is not None:
        report["metrics"] = {name: metre_errors(estimates[name], flight.truth) for name in ESTIMATES}
        for name, row in report["metrics"].items():
            print(
                f"{name:<10} median {row['median_m']:7.1f} m  mean {row['mean_m']:7.1f} m  "
                f"p95 {row['p95_m']:7.1f} m  within 25 m {row['MA@25m']:5.1f}%  "
                f"50 m {row['MA@50m']:5.1f}%"
            )
    print(f"{len(flight.paths)} frames, temperature {temperature:g}", file=sys.stderr)
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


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
    verifier = FrameVerifier(flight, scored.states) if args.refine else None
    estimates = track_flight(
        scored.latlon, scored.scores, flight.times_s, temperature, motion, args.top_k, verifier,
        flight.displacements,
    )  # fmt: skip
    return flight, temperature, estimates, verifier, scored.latlon


def _frames(flight, estimates: dict[str, np.ndarray]) -> list[dict]:
    rows = []
    for k, path in enumerate(flight.paths):
        row = {"file": path.name, "time_s": float(flight.times_s[k])}
        row["per_frame"] = [float(v) for v in estimates["per_frame"][k]]
        for name in ("refined", "fused"):
            lat, lon = estimates[name][k]
            row[name] = {
                "lat": float(lat),
                "lon": float(lon),
                "radius_m": float(estimates[f"{name}_radius_m"][k]),
            }
            if f"{name}_verified" in estimates:
                row[name]["verified"] = bool(estimates[f"{name}_verified"][k])
        rows.append(row)
    return rows


def _verification(estimates: dict[str, np.ndarray], verifier, latlon: np.ndarray, truth) -> dict:
    """How often verification succeeded (the top candidates; the flight's frames around their estimates,
    every attempt counted) and, with the truth, R@1 before and after the re-ranking."""
    out = {
        "refined_verified_percent": float(100 * estimates["refined_verified"].mean()),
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
        f"verified: {v['refined_verified_percent']:.1f}% of frames by their top candidates, "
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
