"""`asa-edge localize --model model.onnx --index INDEX_DIR IMAGE [IMAGE ...]`: localize images on board
with an exported model (`asa-export onnx`), without torch: the ranking and GeoJSON of `asa-index query`.

Example: asa-edge localize --model runs/demo.onnx --index data/demo/index-satellite photo.jpeg --json
Bad arguments end with one `asa-edge: error: ...` line and exit 2.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from index.arguments import NEAR_HELP, near_argument, positive_int
from index.errors import SourceError
from index.gallery import Near
from index.geojson import print_results
from model.errors import exit_code_of

PROG = "asa-edge"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG, description="Localize images with an exported model, no torch."
    )
    commands = parser.add_subparsers(dest="command", required=True)
    localize = commands.add_parser(
        "localize",
        help="rank an index's gallery for each image",
        description="Rank an index's gallery for each image.",
    )
    localize.add_argument("images", type=Path, nargs="+", help="drone images (JPEG, PNG, ...)")
    localize.add_argument("--model", type=Path, required=True, help="an ONNX model from asa-export onnx")
    localize.add_argument("--index", type=Path, required=True, help="an index directory (asa-index build)")
    localize.add_argument("--top-k", type=positive_int, default=5)
    localize.add_argument("--near", type=near_argument, help=NEAR_HELP)
    localize.add_argument("--json", action="store_true", help="print GeoJSON FeatureCollections")
    localize.add_argument("--threads", type=positive_int, help="onnxruntime threads (default: one per core)")
    localize.add_argument("--allow-int8", action="store_true", help="accept an int8-quantised model")
    return parser


def run_localize(args: argparse.Namespace) -> int:
    from edge.localizer import EdgeLocalizer

    missing = [str(p) for p in args.images if not p.is_file()]
    if missing:
        raise SourceError(f"image(s) not found: {', '.join(missing)}")
    near = Near(*args.near) if args.near else None  # checked before the model loads
    localizer = EdgeLocalizer(args.model, args.index, args.allow_int8, args.threads or 0)
    try:
        print_results(args.images, localizer.localize(args.images, args.top_k, near), args.json)
    finally:
        localizer.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return exit_code_of(PROG, lambda: run_localize(args))


if __name__ == "__main__":
    raise SystemExit(main())
