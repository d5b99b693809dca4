"""Gallery search: exact Flat vs IVF-Flat, IVF-SQ8, HNSW and IVF-PQ (FAISS, L2 on unit descriptors).

For each gallery size and index configuration it measures build time (train + add), serialized bytes per
vector, queries/s at batch 1 and batch 64, and recall@1 / recall@10 against exact search (IndexFlatL2) on the
same data. Search parameters (nprobe, efSearch) are passed per call as `faiss.SearchParametersIVF` /
`faiss.SearchParametersHNSW`, as the service does; each value is a separate row.

Data: plain random unit vectors have no neighbourhood structure (every neighbour is about as far as every
other), which misstates ANN recall. The gallery is therefore drawn around N / cluster_size random unit
centres: x = normalize(centre + noise), noise ~ N(0, sigma^2 / d) per dimension, so ||noise|| ~ sigma and
two members of one cluster have cosine ~ 1 / (1 + sigma^2) (0.61 at the default sigma 0.8, within the
0.5-0.8 that real descriptors of one place show). Queries are fresh draws around random centres, never
gallery members. Everything is seeded and generated in chunks, so a 1M x 1536 gallery is never held twice.

The descriptor dimension is 1536 both for the committed demo model and for the paper's ViT-S model
((K+1) * 512 with K = 2), so one --dim covers both.

IVF: nlist is `index.faiss_index.nlist_for` (4 * sqrt(N) rounded to a power of two, the rule `asa-index build
--auto` uses, so the recommended row is an index the product builds), trained on the first
min(N, max(256 * nlist, 10000)) gallery vectors (asa-index's rule, `ivf_training_size`; --train-size
overrides it; the gallery is an i.i.d. draw, so its first vectors are a uniform sample).
Bytes/vector: size of `faiss.write_index` output (streamed to a counting writer, not held in memory) / N.

Timings: QPS@64 = queries / fastest pass over all queries in batches of 64; QPS@1 = best rate of a loop
over single queries (up to 200, or --budget seconds); both with --threads OpenMP threads. Build time =
train + add, excluding the time spent drawing the synthetic vectors. HNSW builds are skipped above
--skip-hnsw-above (default: skipped at 1M, where the N log N extrapolation exceeds ~25 min on 2 cores).
`ivfpqr` is IndexRefineFlat over the same trained IVF-PQ (full vectors kept for re-ranking).

On a machine whose cores are busy with other work, run with `nice -n 19` and `--threads 1`: with 2
OpenMP threads at low priority every barrier waits for a descheduled thread (PQ training ran > 25x slower).

Usage: python bench/bench_search.py [--sizes 10000,100000,1000000] [--dim 1536] [--queries 1000]
       [--configs flat,ivf,ivfsq,ivfpq,hnsw[,ivfpqr]] [--nlist N] [--train-size N] [--pq-m 96]
       [--threads 2] [--skip-hnsw-above 100000]
       [--out bench/results/search.json]
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import faiss
import numpy as np
from common import machine, report

from index.faiss_index import ivf_training_size, new_index, nlist_for

CHUNK = 50_000  # gallery vectors generated / added at a time (307 MB at 1536 dims)
K = 10
BATCH = 64
CONFIGS = ("flat", "ivf", "ivfsq", "ivfpq", "hnsw", "ivfpqr")


def train_size(n: int, nlist: int, override: int = 0) -> int:
    """Gallery vectors the IVF k-means sees: asa-index's rule (256 per list, >= 10k), or --train-size."""
    return min(n, override or ivf_training_size(nlist))


class Data:
    """Seeded clustered unit vectors; gallery chunks are regenerated on demand instead of kept."""

    def __init__(self, n: int, dim: int, queries: int, cluster_size: int, sigma: float, seed: int):
        self.n, self.dim, self.sigma, self.seed = n, dim, sigma, seed
        self.clusters = max(1, n // cluster_size)
        centres = np.random.default_rng([seed, 0]).standard_normal((self.clusters, dim), dtype=np.float32)
        self.centres = unit(centres)
        self.queries = self._draw(np.random.default_rng([seed, 2]), queries)

    def _draw(self, rng: np.random.Generator, count: int) -> np.ndarray:
        labels = rng.integers(self.clusters, size=count)
        noise = rng.standard_normal((count, self.dim), dtype=np.float32)
        noise *= np.float32(self.sigma / math.sqrt(self.dim))
        noise += self.centres[labels]
        return unit(noise)

    def chunks(self, limit: int | None = None) -> Iterator[np.ndarray]:
        """The gallery (or its first `limit` vectors) in CHUNK-sized pieces, identical on every pass."""
        total = self.n if limit is None else min(limit, self.n)
        for number, start in enumerate(range(0, total, CHUNK)):
            chunk = self._draw(np.random.default_rng([self.seed, 1, number]), min(CHUNK, self.n - start))
            yield chunk[: total - start]

    def head(self, count: int) -> np.ndarray:
        return np.concatenate(list(self.chunks(count)))

    def intra_cluster_cosine(self, pairs: int = 2000) -> float:
        rng = np.random.default_rng([self.seed, 3])
        labels = rng.integers(self.clusters, size=pairs)
        a, b = (
            unit(
                self.centres[labels]
                + rng.standard_normal((pairs, self.dim), dtype=np.float32)
                * (self.sigma / math.sqrt(self.dim))
            )
            for _ in range(2)
        )
        return float(np.mean(np.sum(a * b, axis=1)))


def unit(x: np.ndarray) -> np.ndarray:
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x.astype(np.float32, copy=False)


def serialized_bytes(index: faiss.Index) -> int:
    """Length of `write_index` output, counted chunk by chunk (a 1M Flat index is not copied)."""
    total = 0

    def count(buffer: bytes) -> int:
        nonlocal total
        total += len(buffer)
        return len(buffer)

    faiss.write_index(index, faiss.PyCallbackIOWriter(count, 1 << 22))
    return total


def build(
    factory: str,
    data: Data,
    nlist: int,
    coarse: dict[str, Any] | None,
    refine: bool = False,
    train_override: int = 0,
) -> tuple[faiss.Index, faiss.Index, dict[str, float]]:
    """Train on a gallery sample and add the gallery in chunks; returns (index searched, base index, times).

    `coarse`: trained IVF centroids (and the seconds their k-means took) from an earlier IVF build of this
    size; FAISS then skips the coarse k-means, and those seconds are added to this build's train time, so
    build_s is what a standalone build costs. `refine` wraps the base in IndexRefineFlat before adding.
    """
    index = new_index(factory, data.dim)  # as asa-index builds it (spherical k-means for IVF lists)
    ivf = faiss.try_extract_index_ivf(index)
    reused = 0.0
    if ivf is not None and coarse is not None:
        ivf.quantizer.add(coarse["centroids"])
        reused = coarse["train_s"]
    start = time.perf_counter()
    if not index.is_trained:
        index.train(data.head(train_size(data.n, nlist, train_override)))
    trained = time.perf_counter()
    target = faiss.IndexRefineFlat(index) if refine else index
    generate = 0.0
    chunks = data.chunks()
    while True:
        t0 = time.perf_counter()
        chunk = next(chunks, None)
        generate += time.perf_counter() - t0
        if chunk is None:
            break
        target.add(chunk)
    end = time.perf_counter()
    # Drawing the synthetic vectors is not part of building an index: it is timed and taken out.
    return (
        target,
        index,
        {
            "train_s": trained - start + reused,
            "coarse_train_reused_s": reused,
            "add_s": end - trained - generate,
            "build_s": end - start - generate + reused,
        },
    )


def timed_search(
    search: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    queries: np.ndarray,
    budget_s: float,
    repeats: int,
) -> dict[str, Any]:
    """Batch-64 passes over all queries (first kept for recall) while cheap; batch-1 loop within budget."""
    nq = len(queries)
    passes, ids, dist = [], None, None
    while len(passes) < repeats and (not passes or sum(passes) < budget_s):
        start = time.perf_counter()
        out = [search(queries[s : s + BATCH]) for s in range(0, nq, BATCH)]
        passes.append(time.perf_counter() - start)
        dist = np.concatenate([d for d, _ in out])
        ids = np.concatenate([i for _, i in out])
    singles = []  # (queries, seconds) per pass
    spent = 0.0
    while len(singles) < repeats and (not singles or spent < budget_s):
        done, start = 0, time.perf_counter()
        while done < min(nq, 200) and (done < 3 or time.perf_counter() - start < budget_s):
            search(queries[done : done + 1])
            done += 1
        elapsed = time.perf_counter() - start
        singles.append((done, elapsed))
        spent += elapsed
    return {
        "qps_64": nq / min(passes),
        "qps_1": max(done / seconds for done, seconds in singles),
        "batch1_queries": singles[0][0],
        "passes_64": len(passes),
        "passes_1": len(singles),
        "ids": ids,
        "dist": dist,
    }


def recalls(ids: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    at_1 = float(np.mean(ids[:, 0] == truth[:, 0]))
    at_10 = float(np.mean([len(np.intersect1d(a[:K], t[:K])) / K for a, t in zip(ids, truth, strict=True)]))
    return at_1, at_10


def sweeps(name: str, nlist: int, pq_m: int) -> tuple[str, list[tuple[str, Any]]]:
    """Factory string and (label, per-call search parameters) rows of one configuration."""
    probes = [p for p in (1, 4, 8, 16, 32, 64, 128) if p <= nlist]
    if name == "flat":
        return "Flat", [("-", None)]
    if name == "ivf":
        return f"IVF{nlist},Flat", [(f"nprobe={p}", faiss.SearchParametersIVF(nprobe=p)) for p in probes]
    if name == "ivfsq":
        return f"IVF{nlist},SQ8", [(f"nprobe={p}", faiss.SearchParametersIVF(nprobe=p)) for p in probes]
    if name == "ivfpq":
        return f"IVF{nlist},PQ{pq_m}", [(f"nprobe={p}", faiss.SearchParametersIVF(nprobe=p)) for p in probes]
    if name == "ivfpqr":
        rows = []
        for p in (16, 32, 64):
            for factor in (4, 16):
                params = faiss.IndexRefineSearchParameters(
                    k_factor=factor, base_index_params=faiss.SearchParametersIVF(nprobe=p)
                )
                rows.append((f"nprobe={p} k_factor={factor}", params))
        return f"IVF{nlist},PQ{pq_m},RFlat", rows
    if name == "hnsw":
        return "HNSW32,Flat", [
            (f"efSearch={ef}", faiss.SearchParametersHNSW(efSearch=ef)) for ef in (16, 32, 64, 128, 256)
        ]
    raise ValueError(name)


def hnsw_estimate(previous: list[dict[str, Any]], n: int) -> float | None:
    """HNSW build seconds at n, scaled by N log N from the largest HNSW build measured in this run."""
    built = [
        (size["n"], row["build_s"]) for size in previous for row in size["rows"] if row["config"] == "hnsw"
    ]
    if not built:
        return None
    m, seconds = max(built)
    return seconds * n * math.log(n) / (m * math.log(m))


def bench_size(n: int, args: argparse.Namespace, previous: list[dict[str, Any]], save: Callable) -> dict:
    data = Data(n, args.dim, args.queries, args.cluster_size, args.sigma, args.seed)
    nlist = args.nlist or nlist_for(n)
    size: dict[str, Any] = {
        "n": n,
        "clusters": data.clusters,
        "nlist": nlist,
        "ivf_train_vectors": train_size(n, nlist, args.train_size),
        "intra_cluster_cosine": data.intra_cluster_cosine(),
        "rows": [],
        "skipped": [],
    }
    previous.append(size)
    print(f"\n## N = {n:,} ({data.clusters:,} clusters, nlist {nlist})", flush=True)
    # Exact Flat first: its results are the ground truth. The refined IVF-PQ comes from the IVF-PQ build.
    wanted = {"flat", *args.configs} | ({"ivfpq"} if "ivfpqr" in args.configs else set())
    order = [c for c in ("flat", "ivf", "ivfsq", "ivfpq", "hnsw") if c in wanted]
    coarse, truth = None, {}
    for name in order:
        if name == "hnsw" and n > args.skip_hnsw_above:
            skip_hnsw(size, previous[:-1], n, args.skip_hnsw_above)
            continue
        factory, rows = sweeps(name, nlist, args.pq_m)
        refine = name == "ivfpq" and "ivfpqr" in args.configs
        print(f"build {factory}{' (+ RFlat)' if refine else ''} ...", flush=True)
        index, base, times = build(factory, data, nlist, coarse, refine, args.train_size)
        if name == "ivf":
            ivf = faiss.extract_index_ivf(index)
            coarse = {"centroids": ivf.quantizer.reconstruct_n(0, ivf.nlist), "train_s": times["train_s"]}
        groups = [(name, factory, base, rows)]
        if refine:  # the same trained IVF-PQ, its vectors also kept in full for re-ranking
            groups.append(("ivfpqr", f"{factory},RFlat", index, sweeps("ivfpqr", nlist, args.pq_m)[1]))
        for group in groups:
            measure_group(size, truth, group, times, data, args, save)
        del index, base, groups
        gc.collect()
    return size


def skip_hnsw(size: dict[str, Any], built: list[dict[str, Any]], n: int, limit: int) -> None:
    """Record (and say) that HNSW is not built at this N, with the build time it would take."""
    estimate = hnsw_estimate(built, n)
    reason = f"N > --skip-hnsw-above {limit}"
    if estimate is not None:
        reason += f"; build estimated at {estimate / 60:.0f} min (N log N from the largest build here)"
    size["skipped"].append({"config": "hnsw", "reason": reason})
    print(f"skip hnsw: {reason}", flush=True)


def measure_group(size, truth, group, times, data, args, save: Callable) -> None:
    """Every parameter row of one built index (config, factory, index, rows), saved after each."""
    config, label_factory, searched, config_rows = group
    nbytes = serialized_bytes(searched)
    per_vector = nbytes / size["n"]
    print(f"  {label_factory} built in {times['build_s']:.1f}s, {per_vector:.1f} bytes/vector", flush=True)
    for label, params in config_rows:
        names = (config, label_factory, label)
        size["rows"].append(measure(size, truth, names, params, searched, times, nbytes, data, args))
        save()


def measure(size, truth, names, params, index, times, nbytes, data, args) -> dict[str, Any]:
    """Time one (index, search parameters) row and score it against the exact top-10 (the first row)."""
    config, factory, label = names
    result = timed_search(
        lambda q: index.search(q, K, params=params), data.queries, args.budget, args.repeats
    )
    if "ids" not in truth:
        truth["ids"] = result["ids"]
        cos = 1 - result["dist"] / 2  # ||a - b||^2 = 2 - 2 cos for unit vectors
        size["mean_top1_cosine"] = float(cos[:, 0].mean())
        size["mean_top10_cosine"] = float(cos[:, K - 1].mean())
    at_1, at_10 = recalls(result["ids"], truth["ids"])
    row = {
        "config": config,
        "factory": factory,
        "params": label,
        **times,
        "bytes": nbytes,
        "bytes_per_vector": nbytes / size["n"],
        **{k: v for k, v in result.items() if k not in ("ids", "dist")},
        "recall_at_1": at_1,
        "recall_at_10": at_10,
    }
    if config == "flat":
        size["qps_flat_64"], size["qps_flat_1"] = row["qps_64"], row["qps_1"]
    if "qps_flat_64" in size:
        row["speedup_64"] = row["qps_64"] / size["qps_flat_64"]
        row["speedup_1"] = row["qps_1"] / size["qps_flat_1"]
    print(
        f"  {label:<22} QPS@1 {row['qps_1']:9.1f}  QPS@64 {row['qps_64']:9.1f}  "
        f"R@1 {at_1:.3f}  R@10 {at_10:.3f}",
        flush=True,
    )
    return row


def table(size: dict[str, Any]) -> str:
    lines = [
        f"N = {size['n']:,} (nlist {size['nlist']}, {size['clusters']:,} clusters; mean exact top-1 cosine "
        f"{size.get('mean_top1_cosine', math.nan):.3f}, 10th {size.get('mean_top10_cosine', math.nan):.3f})",
        "",
        "| config | search params | build s | bytes/vector | QPS@1 | QPS@64 | speed-up @64 | speed-up @1 "
        "| recall@1 | recall@10 |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in size["rows"]:
        up64 = f"{r['speedup_64']:.1f}x" if "speedup_64" in r else "-"
        up1 = f"{r['speedup_1']:.1f}x" if "speedup_1" in r else "-"
        lines.append(
            f"| `{r['factory']}` | {r['params']} | {r['build_s']:.1f} | {r['bytes_per_vector']:.0f} "
            f"| {r['qps_1']:.1f} | {r['qps_64']:.1f} | {up64} | {up1} | {r['recall_at_1']:.3f} "
            f"| {r['recall_at_10']:.3f} |"
        )
    for s in size["skipped"]:
        lines.append(f"| {s['config']} | skipped: {s['reason']} | | | | | | | | |")
    return "\n".join(lines)


def recommendation(size: dict[str, Any], target: float) -> dict[str, Any] | None:
    good = [
        r for r in size["rows"] if r["config"] != "flat" and r["recall_at_10"] >= target and "speedup_64" in r
    ]
    if not good:
        return None
    best = max(good, key=lambda r: r["qps_64"])
    return {
        k: best[k] for k in ("factory", "params", "recall_at_1", "recall_at_10", "speedup_64", "speedup_1")
    }


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="10000,100000,1000000")
    parser.add_argument("--dim", type=int, default=1536)
    parser.add_argument("--queries", type=int, default=1000)
    parser.add_argument(
        "--configs", default="flat,ivf,ivfsq,ivfpq,hnsw", help=f"comma list of {', '.join(CONFIGS)}"
    )
    parser.add_argument("--pq-m", type=int, default=96, help="PQ sub-quantizers (8 bits each)")
    parser.add_argument("--cluster-size", type=int, default=20)
    parser.add_argument("--sigma", type=float, default=0.8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--nlist", type=int, default=0, help="IVF lists (default 0: nlist_for(N))")
    parser.add_argument(
        "--train-size", type=int, default=0, help="IVF training vectors (default 0: asa-index's rule)"
    )
    parser.add_argument("--skip-hnsw-above", type=int, default=100_000)
    parser.add_argument(
        "--repeats", type=int, default=3, help="timing passes (best kept) while within --budget"
    )
    parser.add_argument("--budget", type=float, default=2.0, help="seconds per timing before repeats stop")
    parser.add_argument("--target", type=float, default=0.95, help="recall@10 the recommendation must reach")
    parser.add_argument("--out", type=Path, default=Path("bench/results/search.json"))
    return parser


def main() -> None:
    parser = build_parser()
    args = parser.parse_args()
    args.configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    unknown = set(args.configs) - set(CONFIGS)
    if unknown:
        parser.error(f"unknown configs {sorted(unknown)}; choose from {', '.join(CONFIGS)}")
    faiss.omp_set_num_threads(args.threads)
    sizes: list[dict[str, Any]] = []
    results = {
        "machine": {
            **machine(),
            "faiss": faiss.__version__,
            "faiss_threads": args.threads,
            "nice": os.nice(0),
            "loadavg_at_start": os.getloadavg(),
        },
        "data": {
            "kind": "synthetic clustered unit vectors (normalize(centre + N(0, sigma^2/d)))",
            "dim": args.dim,
            "cluster_size": args.cluster_size,
            "sigma": args.sigma,
            "seed": args.seed,
            "queries": args.queries,
            "k": K,
            "batch": BATCH,
            "nlist_rule": "2 ** round(log2(4 * sqrt(N))) (index.faiss_index.nlist_for)",
            "ivf_train_rule": "first min(N, --train-size or max(256 * nlist, 10000)) gallery vectors",
            "bytes_per_vector": "len(faiss.write_index output) / N",
        },
        "sizes": sizes,
    }

    def save() -> None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2) + "\n")

    for n in (int(s) for s in args.sizes.split(",")):
        bench_size(n, args, sizes, save)
    for size in sizes:
        print("\n" + table(size))
    best = recommendation(sizes[-1], args.target)
    results["recommendation"] = best
    if best:
        print(
            f"\nAt N = {sizes[-1]['n']:,}: fastest with recall@10 >= {args.target} (by QPS@64): "
            f"`{best['factory']}` {best['params']}: recall@10 {best['recall_at_10']:.3f}, "
            f"{best['speedup_64']:.1f}x Flat at batch 64, {best['speedup_1']:.1f}x at batch 1"
        )
    else:
        print(f"\nAt N = {sizes[-1]['n']:,}: no configuration reached recall@10 >= {args.target}")
    report(results, args.out)


if __name__ == "__main__":
    main()
