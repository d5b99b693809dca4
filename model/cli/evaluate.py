"""`asa-eval`: the command line of evaluation (model/evaluate.py)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from model.errors import exit_code_of
from model.evaluate import (
    GALLERY_DESCRIPTIONS,
    GALLERY_PROTOCOLS,
    METRIC_KEYS,
    evaluate_checkpoint,
)
from model.metres import METRE_THRESHOLDS


def format_table(results: dict[str, dict[str, float | int | str]]) -> str:
    """The protocol line, one row per direction (metrics, then the sizes ranked), the metre errors."""
    protocols = sorted({str(m["gallery"]) for m in results.values()})
    lines = [f"gallery {p}: {GALLERY_DESCRIPTIONS[p]}" for p in protocols]
    lines.append(f"{'direction':<18}" + "".join(f"{k:>9}" for k in (*METRIC_KEYS, "queries", "gallery")))
    for name, m in results.items():
        metrics = "".join(f"{m[k]:>9.2f}" for k in METRIC_KEYS)
        lines.append(f"{name:<18}{metrics}{m['queries']:>9}{m['gallery_size']:>9}")
    for name, m in results.items():
        if "mean_m" in m:
            shares = "  ".join(f"MA@{k}m {m[f'MA@{k}m']:.2f}%" for k in METRE_THRESHOLDS)
            lines.append(
                f"{name} top-1 error: mean {m['mean_m']:.1f} m, median {m['median_m']:.1f} m; {shares}"
            )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    from model.checkpoint import DEMO_CHECKPOINT

    parser = argparse.ArgumentParser(
        prog="asa-eval",
        description="Evaluate a checkpoint on a University-1652-layout test set (both directions).",
    )
    parser.add_argument(
        "--checkpoint",
        type=Path,
        default=DEMO_CHECKPOINT,
        help="asa-geoloc .safetensors checkpoint (default: the demo model)",
    )
    parser.add_argument(
        "--data", required=True, type=Path, help="dataset root (holding test/) or the test folder"
    )
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--workers", type=int, default=2, help="DataLoader worker processes")
    parser.add_argument("--device", default="auto", help="cpu, cuda, cuda:1 ... (default: cuda if available)")
    parser.add_argument(
        "--no-flip", action="store_true", help="skip the horizontal-flip test-time augmentation"
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the metrics to this JSON file")
    parser.add_argument(
        "--geotags", type=Path, default=None, help="geotags.csv: adds metre-level drone->satellite errors"
    )
    parser.add_argument(
        "--gallery",
        choices=GALLERY_PROTOCOLS,
        default="full",
        help="full: rank against the whole gallery, distractors included (the paper's and the "
        "University-1652 baseline's protocol; default); query-only: drop gallery classes that no query "
        "belongs to first (Sample4Geo, DAC, CAMP, MEAN)",
    )
    return parser


def run(args: argparse.Namespace) -> int:
    results = evaluate_checkpoint(
        args.checkpoint,
        args.data,
        args.batch_size,
        args.workers,
        args.device,
        flip=not args.no_flip,
        geotags=args.geotags,
        gallery=args.gallery,
    )
    print(format_table(results))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return exit_code_of("asa-eval", lambda: run(args))


if __name__ == "__main__":
    raise SystemExit(main())
