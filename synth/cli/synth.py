"""``asa-synth``: generate a synthetic University-1652-style cross-view benchmark.

Example: ``asa-synth --out /tmp/s --seed 0`` writes the demo-sized set (160 train, 60 test, 20 distractor
locations, 12 drone views each, 256 px). Bad arguments end with one ``asa-synth: error: ...`` line, exit 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import NoReturn

from synth.flight import FlightSpec
from synth.scene import SynthError
from synth.writer import SynthConfig, default_workers, generate


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, no usage block: scripts grep for it
        self.exit(2, f"{self.prog}: error: {message}\n")


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Defaults shown where there is one to show: not for required options, flags or unset values."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.required or action.default in (None, False) or "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    d = SynthConfig(out=Path("."), seed=0)
    p = _Parser(
        prog="asa-synth",
        description="Generate a synthetic University-1652-style cross-view benchmark (drone vs satellite).",
        formatter_class=_Help,
    )
    p.add_argument("--out", required=True, type=Path, metavar="ROOT", help="dataset root to create")
    p.add_argument("--seed", required=True, type=int, metavar="S", help="world and rendering seed")
    p.add_argument("--train-locations", type=int, default=d.train_locations, metavar="N", help="train places")
    p.add_argument("--test-locations", type=int, default=d.test_locations, metavar="M", help="query places")
    p.add_argument("--distractors", type=int, default=d.distractors, metavar="D", help="gallery-only places")
    p.add_argument("--views", type=int, default=d.views, metavar="V", help="drone views per location")
    p.add_argument("--size", type=int, default=d.size, metavar="PX", help="image side in pixels")
    p.add_argument("--world", metavar="GEOTIFF", help="RGB(A) GeoTIFF as flat ground instead of a city")
    p.add_argument(
        "--export-world",
        type=Path,
        metavar="PATH.tif",
        help="also write the whole world as a north-up RGB GeoTIFF at the tiles' ground resolution",
    )
    f = FlightSpec()
    p.add_argument("--flights", type=int, default=f.count, metavar="N", help="UAV flights to render")
    p.add_argument("--flight-length-m", type=float, default=f.length_m, metavar="M", help="path length")
    p.add_argument("--frame-spacing-m", type=float, default=f.spacing_m, metavar="M", help="between frames")
    p.add_argument("--altitude-m", type=float, default=f.altitude_m, metavar="M", help="flight altitude")
    p.add_argument(
        "--pitch-deg", type=float, default=f.pitch_deg, metavar="DEG", help="below the horizon; 90 = nadir"
    )
    p.add_argument("--speed-m-s", type=float, default=f.speed_m_s, metavar="V", help="ground speed (times)")
    p.add_argument(
        "--flight-size", type=int, default=f.size_px, metavar="PX", help="frame side; 0: the set's --size"
    )
    p.add_argument("--workers", type=int, default=default_workers(), metavar="W", help="render processes")
    p.add_argument("--overwrite", action="store_true", help="replace an existing asa-synth set in ROOT")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    config = SynthConfig(
        out=args.out,
        seed=args.seed,
        train_locations=args.train_locations,
        test_locations=args.test_locations,
        distractors=args.distractors,
        views=args.views,
        size=args.size,
        world=args.world,
        workers=args.workers,
        overwrite=args.overwrite,
        export_world=args.export_world,
        flights=FlightSpec(
            count=args.flights,
            length_m=args.flight_length_m,
            spacing_m=args.frame_spacing_m,
            altitude_m=args.altitude_m,
            pitch_deg=args.pitch_deg,
            speed_m_s=args.speed_m_s,
            size_px=args.flight_size,
        ),
    )
    try:
        generate(config, progress=not args.quiet)
    except SynthError as error:
        print(f"{parser.prog}: error: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"{parser.prog}: error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
