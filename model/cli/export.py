"""`asa-export onnx CHECKPOINT --out model.onnx`: the descriptor as one ONNX graph (`model.export`), checked
against torch with onnxruntime before the command succeeds (fp32: max |difference| <= 1e-4).

Example: asa-export onnx weights/demo-synth.safetensors --out runs/demo-synth.onnx --dynamic-batch
Bad arguments end with one `asa-export: error: ...` line and exit 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from model.checkpoint import DEMO_CHECKPOINT
from model.errors import exit_code_of
from model.export import DEFAULT_OPSET, FIXED_BATCH, OPSETS, PARITY_TOLERANCE, ExportError, export_onnx

PROG = "asa-export"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description="Export a trained model for other runtimes.")
    formats = parser.add_subparsers(dest="format", required=True, metavar="FORMAT")
    onnx = formats.add_parser(
        "onnx",
        help="one ONNX graph: images in, unit-norm descriptors out",
        description="One ONNX graph: images in, unit-norm descriptors out.",
    )
    onnx.add_argument("checkpoint", type=Path, nargs="?", default=DEMO_CHECKPOINT,
                      help="an asa-geoloc checkpoint (default: the demo model)")  # fmt: skip
    onnx.add_argument("--out", type=Path, required=True, help="the .onnx file to write")
    onnx.add_argument("--opset", type=int, default=DEFAULT_OPSET, help=f"default {DEFAULT_OPSET}")
    onnx.add_argument("--dynamic-batch", action="store_true",
                      help=f"any batch size (default: a fixed batch of {FIXED_BATCH})")  # fmt: skip
    onnx.add_argument("--int8", action="store_true",
                      help="dynamic int8 quantization (loaders refuse it without --allow-int8)")  # fmt: skip
    standard = "only standard ONNX operators (default: onnxruntime's fused attention)"
    onnx.add_argument("--standard-ops", action="store_true", help=standard)
    onnx.add_argument("--kmeans-rounds", type=int,
                      help="ASA k-means rounds in the graph (default: the model's kmeans_iters)")  # fmt: skip
    return parser


def run(args: argparse.Namespace) -> int:
    if args.kmeans_rounds is not None and args.kmeans_rounds < 1:
        raise ExportError("--kmeans-rounds must be >= 1")
    if args.opset not in OPSETS:
        raise ExportError(f"--opset {args.opset}: choose one in {OPSETS.start}..{OPSETS.stop - 1}")
    result = export_onnx(
        args.checkpoint,
        args.out,
        args.opset,
        args.dynamic_batch,
        args.int8,
        args.kmeans_rounds,
        standard_ops=args.standard_ops,
    )
    info = result.info
    batch = "any batch" if info.batch_size is None else f"batch {info.batch_size}"
    parity = f"max |onnxruntime - torch| {result.max_abs_diff:.1e}"
    if info.precision == "fp32":
        parity += f" (<= {PARITY_TOLERANCE:g})"
    print(
        f"{result.path}: {result.path.stat().st_size / 1e6:.1f} MB, {info.precision}, {batch}, "
        f"{info.img_size} px -> {info.descriptor_dim}-d, {info.kmeans_rounds} k-means rounds; {parity}",
        file=sys.stderr,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return exit_code_of(PROG, lambda: run(args), also=(ExportError, OSError))  # OSError: e.g. --out


if __name__ == "__main__":
    raise SystemExit(main())
