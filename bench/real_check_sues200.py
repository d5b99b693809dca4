"""A small real-imagery check: the eight SUES-200 UAV photos against their satellite tile among distractors.

What the shared samples allow (`../shared/data/README.md`): the eight photos (150, 200, 250 and 300 m, one
campus scene, oblique, 1080 px) come without EXIF, GPS or altitude beyond the altitude in their file names;
their scene's own satellite tile (`satellite_s0.png`, 512 px, north-up) is there but not geo-referenced. So
the true tile is SUES-200's own, and the distractors are tiles of a comparable ground footprint cut with
`index/geotiff.py` (`plan_tiles`, read through `index.sources.load_item_image` as `asa-index build` reads
them) from the shared GeoTIFFs: Lausanne (urban, lake shore) and a rice-field orthomosaic; the 57 x 35 m
Denver raster is too small for any comparable tile and is skipped. SUES-200 does not publish the tiles'
ground size with these samples; the campus block in it (~100 m long) puts it at roughly 200-250 m, and
200 m (the default) is the largest tile the 200 m tall lake-shore raster holds.

Each photo's rank of the true tile among the 1 + N gallery tiles is 1 + the number of distractors scoring
at least as high (ties count against the true tile, as in `model.evaluate`). A control guards against a
model that merely prefers the SUES-200 tile's look (another imagery provider than the GeoTIFFs): the rank
of that tile for the seven unrelated real drone photos of `../shared/data/drone`. Only if the photos rank
it clearly better than the control does the check say anything about localisation.

`--baseline hsv` ranks with an HSV colour histogram instead of the model: a descriptor that learns
nothing, for scale (it shows how much the scene types alone separate the true tile from the distractors).

Deterministic (fixed tile grid, evenly spaced choice of distractors, CPU by default). Without the shared
data it prints one line and exits 0.

Usage: python bench/real_check_sues200.py [--checkpoint CKPT] [--distractors 40] [--tile-size-m 200]
       [--stride-m 25] [--data ../shared/data] [--baseline hsv] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.checkpoint import DEMO_CHECKPOINT, file_sha256
from model.errors import CheckpointError

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = Path(os.environ.get("ASA_SHARED_DATA") or REPO.parent / "shared" / "data")
PHOTOS = ("150-0", "150-1", "150-2", "200-0", "250-0", "300-0", "300-1", "300-2")
TRUE_TILE = "satellite_s0.png"
CONTROL_FOLDERS = ("drone/keio", "drone/caliterra")
MAX_NODATA = 0.05  # distractors are (nearly) whole tiles: the rice-field mosaic's alpha edge stays out


class CheckError(ValueError):
    """A check that cannot be built as asked (say, more distractors than the rasters hold)."""


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=DEMO_CHECKPOINT, help="default: the demo model")
    parser.add_argument("--distractors", type=int, default=40, help="N distractor tiles (gallery = 1 + N)")
    parser.add_argument("--tile-size-m", type=float, default=200.0, help="distractor ground size, metres")
    parser.add_argument("--stride-m", type=float, default=None, help="tile grid step (default: size / 8)")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared data folder")
    parser.add_argument("--device", default="cpu", help="cpu (default, deterministic), cuda, auto")
    parser.add_argument(
        "--baseline", choices=("hsv",), default=None, help="rank with an HSV colour histogram, not the model"
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args(argv)
    if args.distractors < 1:
        parser.error("--distractors must be at least 1")
    if not args.tile_size_m > 0 or (args.stride_m is not None and not args.stride_m > 0):
        parser.error("--tile-size-m and --stride-m must be positive")
    return args


def distractor_pool(geotiffs: list[Path], tile_m: float, stride_m: float) -> tuple[list[Any], dict[str, str]]:
    """Every tile of the grid of each raster (path order), and the rasters that hold none, with why."""
    from index.errors import GeoTiffError
    from index.geotiff import plan_tiles

    pool, skipped = [], {}
    for path in geotiffs:
        try:
            tiles = plan_tiles(path, tile_m, stride_m, max_nodata=MAX_NODATA)
        except GeoTiffError as exc:
            skipped[path.name] = str(exc).removeprefix(f"{path.resolve()}: ")
            continue
        if not tiles:
            skipped[path.name] = f"no tile with at most {MAX_NODATA:.0%} nodata"
        pool += tiles
    return pool, skipped


def evenly(items: list[Any], n: int) -> list[Any]:
    """n items spread evenly over the list (first and last included): every raster contributes in
    proportion to its area, and nothing random is involved."""
    return [items[i] for i in np.linspace(0, len(items) - 1, n).round().astype(int)]


class HsvHistogram:
    """A descriptor that learns nothing: a 8x4x4-bin HSV histogram of the image at 128 px, square-rooted
    and L2-normalised (so the dot product is the Bhattacharyya coefficient)."""

    img_size = 128

    def describe_images(self, images: list[Any]) -> np.ndarray:
        rows = []
        for image in images:
            hsv = np.asarray(image.convert("HSV"), dtype=np.int64)
            bins = (hsv[..., 0] * 8 // 256) * 16 + (hsv[..., 1] * 4 // 256) * 4 + hsv[..., 2] * 4 // 256
            rows.append(np.sqrt(np.bincount(bins.ravel(), minlength=128) / bins.size))
        return np.stack(rows).astype(np.float32)


def ranks_of_true_tile(queries: np.ndarray, gallery: np.ndarray) -> tuple[list[int], np.ndarray]:
    """Rank (1-based) of gallery item 0 for each query, ties against it; and the score matrix."""
    scores = queries @ gallery.T
    return [int(r) for r in 1 + (scores[:, 1:] >= scores[:, :1]).sum(axis=1)], scores


def describer(args: argparse.Namespace) -> tuple[Any, int]:
    """What turns images into descriptors (the checkpoint through the index's `TorchDescriber`, or the
    baseline) and the image size it reads them at."""
    if args.baseline:
        return HsvHistogram(), HsvHistogram.img_size
    from index.torch_describer import TorchDescriber

    describer = TorchDescriber.from_checkpoint(args.checkpoint, args.device)
    return describer, describer.config.img_size


def photo_rows(paths: list[Path], gallery: np.ndarray, queries: np.ndarray, tiles: list[Any]) -> list[dict]:
    ranks, scores = ranks_of_true_tile(queries, gallery)
    return [
        {
            "photo": path.name,
            "altitude_m": int(path.stem.split("-")[0]),
            "rank": rank,
            "true_score": float(row[0]),
            "best_distractor": tiles[int(row[1:].argmax())].name,
            "best_distractor_score": float(row[1:].max()),
            "scores": [round(float(s), 6) for s in row],
        }
        for path, rank, row in zip(paths, ranks, scores, strict=True)
    ]


def control_ranks(data: Path, describe: Any, size: int, gallery: np.ndarray) -> dict[str, Any] | None:
    """The true tile's rank for the unrelated real drone photos (None when there are none)."""
    from model.images import is_image_name, open_rgb

    folders = [data / f for f in CONTROL_FOLDERS if (data / f).is_dir()]
    photos = sorted(p for folder in folders for p in folder.iterdir() if is_image_name(p.name))
    if not photos:
        return None
    ranks, _ = ranks_of_true_tile(describe.describe_images([open_rgb(p, size) for p in photos]), gallery)
    return {
        "photos": {str(p.relative_to(data)): r for p, r in zip(photos, ranks, strict=True)},
        "median_rank": statistics.median(ranks),
    }


def run_check(args: argparse.Namespace, sues: Path, geotiffs: list[Path]) -> dict[str, Any]:
    from index.sources import load_item_image
    from model.images import open_rgb

    stride = args.stride_m or args.tile_size_m / 8
    pool, skipped = distractor_pool(geotiffs, args.tile_size_m, stride)
    if len(pool) < args.distractors:
        raise CheckError(
            f"only {len(pool)} distractor tiles of {args.tile_size_m:g} m at a "
            f"{stride:g} m stride; ask for fewer --distractors or a smaller --stride-m"
        )
    tiles = evenly(pool, args.distractors)
    describe, size = describer(args)
    gallery = describe.describe_images(
        [open_rgb(sues / TRUE_TILE, size), *(load_item_image(t, size) for t in tiles)]
    )
    paths = [sues / f"{name}.jpg" for name in PHOTOS]
    photos = photo_rows(paths, gallery, describe.describe_images([open_rgb(p, size) for p in paths]), tiles)
    ranks = [p["rank"] for p in photos]
    return {
        "descriptor": f"baseline {args.baseline}" if args.baseline else "model",
        "checkpoint": None if args.baseline else str(args.checkpoint),
        "checkpoint_sha256": None if args.baseline else file_sha256(args.checkpoint),
        "img_size": size,
        "tile_size_m": args.tile_size_m,
        "stride_m": stride,
        "distractors": args.distractors,
        "gallery_size": 1 + args.distractors,
        "distractor_pool": len(pool),
        "distractor_sources": {p.name: sum(t.path == str(p.resolve()) for t in tiles) for p in geotiffs},
        "skipped_rasters": skipped,
        "photos": photos,
        "median_rank": statistics.median(ranks),
        "rank1": sum(r == 1 for r in ranks),
        "chance_median_rank": (args.distractors + 2) / 2,
        "control": control_ranks(args.data, describe, size, gallery),
    }


def write_json(path: Path, result: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")


def print_report(result: dict[str, Any]) -> None:
    n = result["gallery_size"]
    used = ", ".join(f"{name} {k}" for name, k in result["distractor_sources"].items() if k)
    by = result["descriptor"] if result["checkpoint"] is None else Path(result["checkpoint"]).name
    print(
        f"SUES-200 scene: {len(result['photos'])} UAV photos vs its satellite tile + {result['distractors']} "
        f"distractor tiles of {result['tile_size_m']:g} m ({used}); ranked by {by}"
    )
    print(f"{'photo':<11}{'altitude':>9}{'rank':>7}{'true':>8}{'best other':>12}  best other tile")
    for p in result["photos"]:
        print(
            f"{p['photo']:<11}{p['altitude_m']:>7} m{p['rank']:>4}/{n:<3}{p['true_score']:>7.3f}"
            f"{p['best_distractor_score']:>12.3f}  {p['best_distractor']}"
        )
    print(
        f"median rank {result['median_rank']:g} of {n} (chance {result['chance_median_rank']:g}); "
        f"rank 1: {result['rank1']}/{len(result['photos'])}"
    )
    if result["control"]:
        c = result["control"]
        print(
            f"control: the SUES-200 tile's median rank for {len(c['photos'])} unrelated real drone photos: "
            f"{c['median_rank']:g} of {n}"
        )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    sues, geotiff = args.data / "sues200", args.data / "geotiff"
    photos = [sues / f"{name}.jpg" for name in PHOTOS] + [sues / TRUE_TILE]
    geotiffs = sorted(geotiff.glob("*.tif")) if geotiff.is_dir() else []
    if not all(p.is_file() for p in photos) or not geotiffs:
        print(
            f"real_check_sues200: skipped: SUES-200 samples or GeoTIFFs not found under {args.data} (set "
            "ASA_SHARED_DATA or --data to the shared data folder)"
        )
        return 0
    torch.manual_seed(0)
    try:
        result = run_check(args, sues, geotiffs)
    except (CheckpointError, CheckError) as exc:
        print(f"real_check_sues200: error: {exc}", file=sys.stderr)
        return 2
    if args.json:  # written first: the table is a view of this record
        write_json(args.json, result)
    print_report(result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
