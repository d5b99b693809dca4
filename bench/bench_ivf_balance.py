"""Inverted-list balance: plain vs spherical k-means for an IVF index over unit descriptors.

Why asa-index trains IVF lists with spherical k-means (index.faiss_index.new_index). On bench_search's
clustered unit vectors (1536-d, clusters of 20 around near-orthogonal random centres), plain L2 k-means ends
with centroids of unequal norm; the short ones (averages of many near-orthogonal descriptors) are nearest to
most vectors, so a few lists hold much of the gallery and every query probes them. For each mode this
measures the list imbalance factor (FAISS: nlist * sum(size^2) / N^2; 1.0 = equal lists), the mean number of
stored vectors a query scans at nprobe 1 and 16, and queries/s (256 queries in one call, and 20 one by one).
Recall is bench_search's job.

Usage: python bench/bench_ivf_balance.py [--n 1000000] [--dim 1536] [--nlist 4096] [--train 40000]
       [--niter 10] [--out bench/results/ivf_balance.json]
(the defaults take ~20 min and 7 GB on 2 cores: one k-means and one 1M add per mode)
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import faiss
import numpy as np
from bench_search import Data
from common import machine, report


def balance(data: Data, nlist: int, train: int, niter: int, spherical: bool) -> dict[str, Any]:
    index = faiss.index_factory(data.dim, f"IVF{nlist},Flat", faiss.METRIC_L2)
    ivf = faiss.extract_index_ivf(index)
    ivf.cp.niter, ivf.cp.spherical = niter, spherical
    start = time.perf_counter()
    index.train(data.head(train))
    trained = time.perf_counter()
    for chunk in data.chunks():
        index.add(chunk)
    added = time.perf_counter()
    sizes = np.array([ivf.invlists.list_size(i) for i in range(nlist)])
    row: dict[str, Any] = {
        "spherical": spherical,
        "train_s": trained - start,
        "add_s": added - trained,
        "imbalance_factor": ivf.invlists.imbalance_factor(),
        "largest_list": int(sizes.max()),
        "empty_lists": int((sizes == 0).sum()),
    }
    for nprobe in (1, 16):
        _, probed = ivf.quantizer.search(data.queries, nprobe)
        scanned = float(sizes[probed].sum(axis=1).mean())
        params = faiss.SearchParametersIVF(nprobe=nprobe)
        t = time.perf_counter()
        index.search(data.queries[:256], 10, params=params)
        batched = 256 / (time.perf_counter() - t)
        t = time.perf_counter()
        for i in range(20):
            index.search(data.queries[i : i + 1], 10, params=params)
        single = 20 / (time.perf_counter() - t)
        row[f"nprobe_{nprobe}"] = {
            "scanned_per_query": scanned,
            "scanned_fraction": scanned / data.n,
            "qps_batch_256": batched,
            "qps_1": single,
        }
    probes = [
        f"nprobe {p}: scans {r['scanned_fraction']:.2%} of N, {r['qps_batch_256']:.0f} QPS batched, "
        f"{r['qps_1']:.0f} single"
        for p, r in ((p, row[f"nprobe_{p}"]) for p in (1, 16))
    ]
    print(
        f"spherical={spherical}: imbalance {row['imbalance_factor']:.1f}, "
        f"largest list {row['largest_list']}; " + "; ".join(probes),
        flush=True,
    )
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1_000_000)
    parser.add_argument("--dim", type=int, default=1536)
    parser.add_argument("--nlist", type=int, default=4096)
    parser.add_argument("--train", type=int, default=40_000)
    parser.add_argument("--niter", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    faiss.omp_set_num_threads(args.threads)
    data = Data(args.n, args.dim, 1000, cluster_size=20, sigma=0.8, seed=0)
    rows = [balance(data, args.nlist, args.train, args.niter, spherical) for spherical in (False, True)]
    results = {
        "machine": {**machine(), "faiss": faiss.__version__, "faiss_threads": args.threads},
        "settings": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "rows": rows,
    }
    report(results, args.out)


if __name__ == "__main__":
    main()
