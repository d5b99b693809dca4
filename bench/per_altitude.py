"""Drone -> satellite metrics of a checkpoint per altitude ring of an asa-synth test set.

asa-synth writes each place's drone views sorted by ring, highest first (`synth.camera.view_rings`): with
12 views, image-01..04 are the 150 m ring, image-05..08 the 105 m ring and image-09..12 the 70 m ring.
This script ranks every drone query against the whole satellite gallery (the paper's full-gallery
protocol by default, or `--gallery query-only`) and reports R@1, R@5 and AP per ring, beside the total
that `asa-eval` gives.

Usage: python bench/per_altitude.py --checkpoint CKPT --data SYNTH_TEST_ROOT [--gallery full|query-only]
       [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from torch import Tensor

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from model.checkpoint import load_checkpoint  # noqa: E402
from model.data import University1652Test  # noqa: E402
from model.evaluate import describe_dataset, retrieval_metrics, select_gallery  # noqa: E402
from model.transforms import EvalTransform  # noqa: E402
from synth.camera import RINGS, view_rings  # noqa: E402


def view_ring_of_files(paths: list[Path], views: int) -> list[int]:
    """Ring of each drone image from its file name (image-NN, 1-based, sorted by ring as synth writes)."""
    rings = sorted(view_rings(views))
    return [rings[int(path.stem.split("-")[-1]) - 1] for path in paths]


def _descriptors(model: torch.nn.Module, data: Path, split: str) -> tuple[list[Path], Tensor, Tensor]:
    dataset = University1652Test(data, split, transform=EvalTransform.for_model(model.config))
    return dataset.paths, *describe_dataset(model, dataset, desc=split)


def per_ring_metrics(checkpoint: Path, data: Path, gallery: str) -> dict[str, dict[str, float | int]]:
    """R@1, R@5, AP and the query count per ring ("150 m", ...) and for all queries ("all")."""
    views = json.loads((data / "synth.json").read_text())["views"]
    model = load_checkpoint(checkpoint, torch.device("cpu"))
    paths, query_features, query_labels = _descriptors(model, data, "query_drone")
    _, *satellites = _descriptors(model, data, "gallery_satellite")
    gallery_features, gallery_labels = select_gallery(gallery, query_labels, *satellites)
    rings = torch.tensor(view_ring_of_files(paths, views))
    groups = {f"{RINGS[ring][0]:.0f} m": rings == ring for ring in sorted(set(rings.tolist()))}
    groups["all"] = torch.ones_like(rings, dtype=torch.bool)
    results = {}
    for name, mask in groups.items():
        metrics = retrieval_metrics(
            query_features[mask], query_labels[mask], gallery_features, gallery_labels
        )
        results[name] = {key: metrics[key] for key in ("R@1", "R@5", "AP")} | {"queries": int(mask.sum())}
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=REPO / "weights" / "demo-synth.safetensors")
    parser.add_argument("--data", type=Path, required=True, help="an asa-synth test set (has synth.json)")
    parser.add_argument("--gallery", choices=("full", "query-only"), default="full")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args(argv)
    results = per_ring_metrics(args.checkpoint, args.data, args.gallery)
    print(f"drone -> satellite by altitude ring ({args.gallery} gallery)")
    print(f"{'ring':>8} {'queries':>8} {'R@1':>7} {'R@5':>7} {'AP':>7}")
    for name, row in results.items():
        print(f"{name:>8} {row['queries']:>8} {row['R@1']:>7.2f} {row['R@5']:>7.2f} {row['AP']:>7.2f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
