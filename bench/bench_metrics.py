"""Benchmark `retrieval_metrics` at the two full University-1652 sizes (1536-d descriptors).

For each direction it measures, in the same run:
  * `retrieval_metrics` end to end;
  * the floor: the chunked score-matrix products alone (the arithmetic any method must do);
  * the baseline's per-query loop (`reference_retrieval_metrics`) on a subset of queries, scaled to the full
    query count, and the largest difference between the two on that subset. The loop scores with numpy
    matrix-vector products, the vectorised code with torch matrix products; float32 rounding differs by
    ~1e-8, which can swap near-tied gallery items, so differences of ~1e-5 points are expected, not bugs.

Descriptors are unit vectors drawn around per-building centres, so rankings are realistic (neither trivial
nor random). Usage: python bench/bench_metrics.py [--json OUT] [--repeats 3]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from common import best_of, machine, report

from model.evaluate import CHUNK_ELEMENTS, reference_retrieval_metrics, retrieval_metrics

DIM = 1536
TRAIN_BUILDINGS, DISTRACTORS, DRONE_VIEWS = 701, 250, 54
NOISE = 3.3  # per-dimension noise around unit-variance centres: R@1 well below 100, AP far from 0


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def university1652_like(rng: np.random.Generator) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Drone (37,855 incl. building 0's 55th view) and satellite (951) descriptors with their labels."""
    buildings = TRAIN_BUILDINGS + DISTRACTORS
    centres = rng.normal(size=(buildings, DIM)).astype(np.float32)
    sat_labels = np.arange(buildings)
    sat = unit(centres + rng.normal(size=(buildings, DIM)).astype(np.float32) * NOISE)
    views = np.full(buildings, DRONE_VIEWS)
    views[0] += 1  # University-1652's building 0000 has 55 drone images
    drone_labels = np.repeat(np.arange(buildings), views)
    drone = unit(centres[drone_labels] + rng.normal(size=(len(drone_labels), DIM)).astype(np.float32) * NOISE)
    query_drone = drone_labels < TRAIN_BUILDINGS  # queries: the 701 test buildings; distractors: gallery only
    return {
        "query_drone": (drone[query_drone], drone_labels[query_drone]),
        "gallery_satellite": (sat, sat_labels),
        "query_satellite": (sat[:TRAIN_BUILDINGS], sat_labels[:TRAIN_BUILDINGS]),
        "gallery_drone": (drone, drone_labels),
    }


def products_only(qf: torch.Tensor, gf: torch.Tensor) -> float:
    step = max(1, CHUNK_ELEMENTS // len(gf))
    checksum = 0.0
    for start in range(0, len(qf), step):
        checksum += float((qf[start : start + step] @ gf.T)[:, 0].sum())
    return checksum


def bench_direction(name, query, gallery, subset, repeats):
    (qf, ql), (gf, gl) = query, gallery
    tq, tg = torch.from_numpy(qf), torch.from_numpy(gf)
    total, metrics = best_of(repeats, lambda: retrieval_metrics(qf, ql, gf, gl))
    floor, _ = best_of(repeats, lambda: products_only(tq, tg))
    pick = np.random.default_rng(1).choice(len(qf), size=subset, replace=False)
    loop, slow = best_of(1, lambda: reference_retrieval_metrics(qf[pick], ql[pick], gf, gl))
    fast = retrieval_metrics(qf[pick], ql[pick], gf, gl)
    max_difference = max(abs(fast[k] - slow[k]) for k in fast)
    loop_full = loop * len(qf) / subset
    return {
        "direction": name,
        "queries": len(qf),
        "gallery": len(gf),
        "metrics": metrics,
        "seconds": total,
        "floor_products_seconds": floor,
        "ratio_to_floor": total / floor,
        "per_query_loop_seconds_scaled": loop_full,
        "per_query_loop_subset": subset,
        "speedup_vs_loop": loop_full / total,
        "subset_max_metric_difference": max_difference,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    data = university1652_like(np.random.default_rng(0))
    results = {
        "machine": machine(),
        "runs": [
            bench_direction(
                "drone->satellite", data["query_drone"], data["gallery_satellite"], 4000, args.repeats
            ),
            bench_direction(
                "satellite->drone", data["query_satellite"], data["gallery_drone"], 70, args.repeats
            ),
        ],
    }
    for run in results["runs"]:
        print(
            f"{run['direction']:<17} {run['queries']:>6} x {run['gallery']:<6} total {run['seconds']:.2f}s  "
            f"floor {run['floor_products_seconds']:.2f}s (x{run['ratio_to_floor']:.2f})  "
            f"per-query loop {run['per_query_loop_seconds_scaled']:.1f}s "
            f"(speed-up x{run['speedup_vs_loop']:.1f})  "
            f"max |diff| on subset {run['subset_max_metric_difference']:.1e} points  "
            f"R@1 {run['metrics']['R@1']:.2f} AP {run['metrics']['AP']:.2f}"
        )
    report(results, args.json)


if __name__ == "__main__":
    main()
