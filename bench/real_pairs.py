"""Real imagery, pair by pair: does each matcher verify true pairs and refuse false ones?

Section `sues` (SUES-200, `../shared/data/sues200`): each of the eight UAV photos (150-300 m, oblique,
heading unknown) against its scene's satellite tile (512 px) and against `--distractors` tiles of a
comparable ground footprint cut from the real orthophotos in `../shared/data/geotiff` (the grid and choice
of `real_check_sues200.py`: 200 m tiles at a 25 m stride, evenly spaced over the rasters, read at 512 px as
`asa-index build` reads them). Every photo is matched against every tile with the matcher's strategy for
an unknown heading (SIFT: none needed; learned: the 45-degree search, orientation chosen per tile by
mutual-nearest matches, LightGlue at it). Reported per photo: the inliers on its own tile and the most on
any distractor, and whether each verifies; in all: own tiles verified and false verifications.

Goal (issue 29): at least 7 of 8 own tiles verified, no false verification, for the default learned matcher.

Times are wall-clock on this machine with whatever else runs; the cost figures of docs/real-imagery.md come
from a quiet run of `--section cost`.

Usage: python bench/real_pairs.py [--section sues] [--matchers sift,aliked,disk] [--distractors 40]
       [--data ../shared/data] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from common import machine  # noqa: E402
from real_check_sues200 import DEFAULT_DATA, PHOTOS, TRUE_TILE, distractor_pool, evenly  # noqa: E402

from locate.matchers import MATCHERS, matcher_named  # noqa: E402
from locate.verify import Matcher, query_features, verify  # noqa: E402

TILE_PX = 512  # the SUES-200 satellite tile's size; the distractors are read at it
SECTIONS = ("sues",)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--section", choices=(*SECTIONS, "all"), default="all")
    parser.add_argument("--matchers", default=",".join(MATCHERS), help="comma-separated (default: all)")
    parser.add_argument("--distractors", type=int, default=40, help="SUES-200: distractor tiles")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared data folder")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args(argv)
    args.matchers = [m.strip() for m in args.matchers.split(",") if m.strip()]
    if unknown := [m for m in args.matchers if m not in MATCHERS]:
        parser.error(f"unknown matcher(s) {', '.join(unknown)}: choose from {', '.join(MATCHERS)}")
    if args.distractors < 1:
        parser.error("--distractors must be at least 1")
    return args


def sues_tiles(data: Path, distractors: int) -> tuple[list[str], list[np.ndarray]]:
    """Names and pixels of the SUES-200 scene's own tile (first) and the distractor tiles."""
    from index.sources import load_item_image
    from model.images import open_rgb

    geotiffs = sorted((data / "geotiff").glob("*.tif"))
    pool, _ = distractor_pool(geotiffs, 200.0, 25.0)
    tiles = evenly(pool, distractors)
    names = [TRUE_TILE, *(t.name for t in tiles)]
    pixels = [np.asarray(open_rgb(data / "sues200" / TRUE_TILE, TILE_PX))]
    pixels += [np.asarray(load_item_image(t, TILE_PX)) for t in tiles]
    return names, pixels


def sues_section(matcher: Matcher, data: Path, names: list[str], tiles: list[np.ndarray]) -> dict[str, Any]:
    from model.images import open_rgb

    started = time.perf_counter()
    references = [matcher.reference(tile) for tile in tiles]
    reference_s = (time.perf_counter() - started) / len(tiles)
    rows, query_s, pair_s = [], [], []
    for name in PHOTOS:
        photo = np.asarray(open_rgb(data / "sues200" / f"{name}.jpg"))
        started = time.perf_counter()
        query = query_features(photo, matcher)  # heading unknown
        query_s.append(time.perf_counter() - started)
        started = time.perf_counter()
        results = [verify(query, reference, matcher) for reference in references]
        pair_s.append((time.perf_counter() - started) / len(references))
        negatives = results[1:]
        worst = int(np.argmax([r.inliers for r in negatives]))
        rows.append(
            {
                "photo": name,
                "own_inliers": results[0].inliers,
                "own_verified": results[0].succeeded,
                "own_rotation_deg": results[0].rotation_deg,
                "best_negative_inliers": negatives[worst].inliers,
                "best_negative_tile": names[1 + worst],
                "false_verifications": sum(r.succeeded for r in negatives),
            }
        )
    return {
        "matcher": matcher.name,
        "min_inliers": matcher.min_inliers,
        "query_views": len(query.views),
        "photos": rows,
        "own_verified": sum(r["own_verified"] for r in rows),
        "false_verifications": sum(r["false_verifications"] for r in rows),
        "negative_pairs": len(rows) * (len(tiles) - 1),
        "seconds": {
            "reference_features": round(reference_s, 3),
            "query_features": round(float(np.mean(query_s)), 3),
            "verify_per_pair": round(float(np.mean(pair_s)), 3),
        },
    }


def print_sues(result: dict[str, Any]) -> None:
    print(
        f"\nSUES-200: {len(result['photos'])} photos, each vs its own tile + {result['distractors']} "
        "distractor tiles from the shared GeoTIFFs (inliers; * verified)"
    )
    matchers = result["matchers"]
    print(f"{'photo':<8}" + "".join(f"{m['matcher'] + ' own':>12}{'best neg':>10}" for m in matchers))
    for i, name in enumerate(PHOTOS):
        cells = []
        for m in matchers:
            row = m["photos"][i]
            own = f"{row['own_inliers']}{'*' if row['own_verified'] else ' '}"
            neg = f"{row['best_negative_inliers']}{'*' if row['false_verifications'] else ' '}"
            cells.append(f"{own:>12}{neg:>10}")
        print(f"{name:<8}" + "".join(cells))
    for m in matchers:
        s = m["seconds"]
        print(
            f"{m['matcher']:>7}: own tile verified {m['own_verified']}/{len(m['photos'])}, false "
            f"verifications {m['false_verifications']}/{m['negative_pairs']} (threshold {m['min_inliers']} "
            f"inliers); s: reference {s['reference_features']}, query ({m['query_views']} views) "
            f"{s['query_features']}, per pair {s['verify_per_pair']}"
        )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if not (args.data / "sues200" / TRUE_TILE).is_file() or not list((args.data / "geotiff").glob("*.tif")):
        print(f"real_pairs: skipped: no SUES-200 samples or GeoTIFFs under {args.data} (set --data)")
        return 0
    report: dict[str, Any] = {"machine": machine()}
    if args.section in ("sues", "all"):
        names, tiles = sues_tiles(args.data, args.distractors)
        matchers = [sues_section(matcher_named(m), args.data, names, tiles) for m in args.matchers]
        report["sues"] = {"distractors": args.distractors, "matchers": matchers}
        print_sues(report["sues"])
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
