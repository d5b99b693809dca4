"""A gallery of millions on one machine: `asa-index build`'s streaming path at N vectors, then serving it.

Data. Real descriptors of a large generated world are the base: the demo model's descriptors of every 140 m
tile at a 35 m stride of an `asa-synth --export-world` orthomosaic (`--make-base INDEX`, from an index built
of it: 13,225 tiles of a 4.2 km city). Item i of the generated gallery is tile i % B of replica i // B:

    x = normalize(b + eps * sqrt(dim / RANK) * U_r (V_r^T b))    V_r: [dim, RANK] Gaussian / sqrt(dim)
                                                                  U_r = S G_r, G_r: [r, RANK] Gaussian

a low-rank linear distortion, different per replica, along directions drawn as the real descriptors vary:
S [dim, r] holds the base's principal directions, each scaled by the square root of its share of the
variance (`variation_of`). It keeps each replica's neighbourhoods as the real tiles have them (overlapping
tiles stay near, look-alikes stay alike) while replicas are other places with the same kind of content;
eps is set so that a tile and its counterparts in other replicas are about as far apart as a tile and its
10th nearest real neighbour (`calibrate_eps`), i.e. the other replicas are look-alikes, not copies.
Replicas are laid out side by side on the ground, so positions (and `--near`) stay coherent with
descriptors. Queries are gallery items moved by noise of the same size and shape (S times a Gaussian),
never gallery members.

Why shaped (since 2026-12-23; before, U_r and the query noise were isotropic): the demo model's
descriptors vary in few directions (32 principal directions hold 99.4% of the base's variance, 162 all but
1e-6 of it), and real neighbours differ only there (99.9% of a tile's difference to its 10 nearest lies
in the first 64). An isotropic distortion put 77% of a look-alike's difference outside the first 256,
where no real descriptor varies: a PCA dropped most of what told the look-alikes apart, and a frame's
descriptor scored every look-alike lower than its true tile by the same margin. Shaped, a look-alike
differs from its tile as another real tile would (`python bench/scale_ordering.py` measures both effects).

Build: the records and descriptors go through `index.build` as `asa-index build --auto` runs it (plan, record
spool, partitions, streamed assembly); only the embedding is replaced by the generator, partition by
partition, so a killed run resumes. The partitions are deleted after publishing.

Measures, each index opened in a fresh process as the server opens it (memory-mapped): resident set after
the queries (all of it, and its anonymous part: the rest are clean file pages the kernel can drop), query
latency p50 / p99 through `GalleryIndex.search` (k = 10, the records read from SQLite as the service
does) at batch 1 and 16, recall@10 of the fresh queries against exact search over the stored vectors, build
peak RSS (the build process's high-water mark), build seconds and throughput, index bytes per vector.

Usage:
  python bench/bench_scale.py --make-base data/scale/world-index --base data/scale/base.npz
  python bench/bench_scale.py --vectors 1000000 --out data/scale/1m --json bench/results/scale-1m.json
  python bench/bench_scale.py --vectors 10000000 --out data/scale/10m --compare data/scale/1m \\
      --json bench/results/scale-10m.json
Re-running a killed build resumes it; an index already built is only measured (--rebuild to build anew).
--build-only stops after the build, so that the measures can run later on an idle machine.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from common import machine, proc_memory_mb, report
from tqdm import tqdm

from index.build.embedding import save_partition, unfinished_partitions
from index.build.options import BuildOptions
from index.build.plan import plan_build
from index.build.runner import finish_build
from index.errors import IndexConfigError, IndexFormatError
from index.faiss_index import RECALL_DEPTH, RecallSample, recall_positions, search_index, tune_search_params
from index.gallery import GalleryIndex
from index.records import GalleryRecord
from index.store import FAISS_FILE, replace_manifest
from index.vectors import EXACT_CHUNK, exact_neighbours
from model.runtime import start_processes

CHECKPOINT = Path(__file__).resolve().parent.parent / "weights" / "demo-synth.safetensors"
RANK = 32  # of each replica's distortion
CALIBRATION_REPLICAS = 8
M_PER_DEG = 111_320.0
ORIGIN = (37.0, 32.0)  # lat, lon of the first replica's south-west corner
TILE_M = 140.0
K = 10
TRUTH_QUERIES = 200  # of the measure's queries, with their exact top 10 (a pass over the whole store)


@dataclass(frozen=True)
class Base:
    vectors: np.ndarray  # [B, dim] float32 unit descriptors of the real tiles
    east_north: np.ndarray  # [B, 2] metres from the world's south-west corner
    extent_m: float  # side of the square the world covers
    source: str
    origin: tuple[float, float] = ORIGIN  # lat, lon of the world's south-west corner: replica 0 lies there

    @classmethod
    def load(cls, path: Path) -> Base:
        with np.load(path) as data:
            origin = tuple(data["origin"]) if "origin" in data else ORIGIN
            return cls(
                data["vectors"], data["east_north"], float(data["extent_m"]), str(data["source"]), origin
            )

    @classmethod
    def of_index(cls, index_dir: Path) -> Base:
        """The vectors and tile centres of an index of a generated world; replica 0 is that world, where
        it lies."""
        index = GalleryIndex.open(index_dir, mmap=False)
        vectors = index.vectors(np.arange(len(index)))
        records = index.table.records(list(range(len(index))))
        latlon = np.array([[records[i].lat, records[i].lon] for i in range(len(index))])
        index.close()
        lat0, lon0 = latlon[:, 0].min(), latlon[:, 1].min()
        east = (latlon[:, 1] - lon0) * M_PER_DEG * math.cos(math.radians(lat0))
        north = (latlon[:, 0] - lat0) * M_PER_DEG
        extent = float(max(east.max(), north.max()) + TILE_M)
        return cls(vectors, np.stack([east, north], 1), extent, str(index_dir), (float(lat0), float(lon0)))


def make_base(index_dir: Path, out: Path) -> None:
    """The base from an index of a generated world (its vectors and tile centres)."""
    base = Base.of_index(index_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        out,
        vectors=base.vectors,
        east_north=base.east_north,
        extent_m=base.extent_m,
        source=base.source,
        origin=np.array(base.origin),
    )
    print(f"base: {len(base.vectors)} descriptors of {index_dir}, {base.extent_m:.0f} m across -> {out}")


def variation_of(vectors: np.ndarray) -> np.ndarray:
    """[dim, r] the directions the descriptors vary in, each scaled by the square root of its share of the
    variance (r: all but 1e-6 of it): `variation @ g` for g ~ N(0, I_r) is a random change of unit
    expected norm shaped as the descriptors' own differences are."""
    centred = (vectors - vectors.mean(0)).astype(np.float64)
    share, directions = np.linalg.eigh(centred.T @ centred)
    share, directions = share[::-1].clip(min=0) / share.sum(), directions[:, ::-1]
    r = int(np.searchsorted(np.cumsum(share), 1 - 1e-6)) + 1
    return np.ascontiguousarray(directions[:, :r] * np.sqrt(share[:r]), dtype=np.float32)


def distortion(replica: int, variation: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Replica r's factors: x -> x + (x V) U^T moves x along U, in the directions descriptors vary in."""
    rng = np.random.default_rng([seed, replica])
    u = variation @ rng.standard_normal((variation.shape[1], RANK), dtype=np.float32)
    v = rng.standard_normal((variation.shape[0], RANK), dtype=np.float32) / math.sqrt(variation.shape[0])
    return u, v


def distort(base: np.ndarray, replica: int, eps: float, seed: int, variation: np.ndarray) -> np.ndarray:
    if replica == 0:
        return base.copy()
    u, v = distortion(replica, variation, seed)
    x = base + eps * math.sqrt(base.shape[1] / RANK) * (base @ v) @ u.T
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def calibrate_eps(base: np.ndarray, seed: int, variation: np.ndarray) -> float:
    """eps at which a tile's counterparts in other replicas are as far as its 10th nearest real neighbour
    (medians over 500 tiles and their counterparts in replicas 1 to CALIBRATION_REPLICAS: the size of a
    shaped distortion varies from replica to replica)."""
    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(len(base), min(500, len(base)), replace=False))
    tenth = np.sqrt(np.median(exact_distances(base, base[chosen], K + 1)[:, K]))
    lo, hi = 0.0, 4.0
    for _ in range(30):
        eps = (lo + hi) / 2
        gap = np.median([
            np.linalg.norm(distort(base[chosen], r, eps, seed, variation) - base[chosen], axis=1)
            for r in range(1, CALIBRATION_REPLICAS + 1)
        ])  # fmt: skip
        lo, hi = (eps, hi) if gap < tenth else (lo, eps)
    return (lo + hi) / 2


def exact_distances(rows: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    d = (queries**2).sum(1, keepdims=True) - 2 * queries @ rows.T + (rows**2).sum(1)[None]
    return np.sort(np.partition(d, k - 1, axis=1)[:, :k], axis=1).clip(min=0)


class GeneratedGallery:
    """`count` items generated from a base: records (positions on the ground) and descriptors, both a
    function of the item number, so any partition can be made (or remade) alone."""

    def __init__(self, base: Base, count: int, seed: int = 0) -> None:
        self.base, self.count, self.seed = base, count, seed
        self.variation = variation_of(base.vectors)
        self.eps = calibrate_eps(base.vectors, seed, self.variation)
        self.replicas = -(-count // len(base.vectors))
        self.columns = math.ceil(math.sqrt(self.replicas))

    def describe(self) -> list[str]:
        return [f"generated:{self.count} from {self.base.source} (eps {self.eps:.3f}, seed {self.seed})"]

    def descriptors(self, positions: range) -> np.ndarray:
        items = np.arange(positions.start, positions.stop)
        out = np.empty((len(items), self.base.vectors.shape[1]), np.float32)
        replicas = items // len(self.base.vectors)
        for r in np.unique(replicas):
            at = replicas == r
            out[at] = distort(
                self.base.vectors[items[at] % len(self.base.vectors)],
                int(r),
                self.eps,
                self.seed,
                self.variation,
            )
        return out

    def iter_records(self) -> Iterator[GalleryRecord]:
        half = TILE_M / 2
        lat0, lon0 = self.base.origin
        per_lon = M_PER_DEG * math.cos(math.radians(lat0))
        for i in range(self.count):
            replica, tile = divmod(i, len(self.base.vectors))
            row, col = divmod(replica, self.columns)
            east = col * self.base.extent_m + self.base.east_north[tile, 0]
            north = row * self.base.extent_m + self.base.east_north[tile, 1]
            lat, lon = lat0 + north / M_PER_DEG, lon0 + east / per_lon
            dlat, dlon = half / M_PER_DEG, half / per_lon
            ring = [
                [lon - dlon, lat - dlat],
                [lon + dlon, lat - dlat],
                [lon + dlon, lat + dlat],
                [lon - dlon, lat + dlat],
            ]
            yield GalleryRecord(
                name=f"r{replica}/t{tile}",
                source="images",
                path=f"generated/{replica}",
                lat=lat,
                lon=lon,
                footprint={"type": "Polygon", "coordinates": [ring + ring[:1]]},
            )

    def queries(self, count: int, seed: int) -> np.ndarray:
        """Gallery items moved by noise as large as the replicas' distortion and shaped as it is."""
        rng = np.random.default_rng([self.seed, seed])
        items = np.sort(rng.choice(self.count, count, replace=False))
        x = np.concatenate([self.descriptors(range(i, i + 1)) for i in items])
        gap = float(
            np.median(
                np.linalg.norm(
                    distort(self.base.vectors[:200], 1, self.eps, self.seed, self.variation)
                    - self.base.vectors[:200],
                    axis=1,
                )
            )
        )
        x += (
            rng.standard_normal((len(x), self.variation.shape[1]), dtype=np.float32) @ self.variation.T
        ) * gap
        return x / np.linalg.norm(x, axis=1, keepdims=True)


def build(
    out: Path, gallery: GeneratedGallery, options: BuildOptions, progress: bool = True
) -> dict[str, Any]:
    """The streamed build of `gallery` into `out` (`asa-index build` with the embedding replaced by the
    generator); its figures."""
    started = time.perf_counter()
    processes = start_processes("cpu")
    run = plan_build(
        out.resolve(), gallery, CHECKPOINT, options, processes, progress=progress, started=started
    )
    planned = time.perf_counter()
    for p in tqdm(unfinished_partitions(run), desc="generate", unit="part", disable=not progress):
        positions = run.partitions.positions(p)
        ok = np.ones(len(positions), bool)
        save_partition(run, p, gallery.descriptors(positions), np.arange(positions.start, positions.stop), ok)
    generated = time.perf_counter()
    manifest = finish_build(run)
    assembled = time.perf_counter()
    return {
        "factory": manifest.factory,
        "search_params": manifest.search_params,
        "build_recall_at_10": manifest.recall.at_10 if manifest.recall else None,
        "train_vectors": manifest.train_vectors,
        "plan_s": round(planned - started, 1),
        "generate_s": round(generated - planned, 1),
        "assemble_s": round(assembled - generated, 1),
        "build_throughput_vps": round(gallery.count / (assembled - generated), 1),
        "build_peak_rss_gb": round(proc_memory_mb("VmHWM") / 1024, 3),
    }


def measure(index_dir: Path, queries: np.ndarray, exact_ids: np.ndarray | None) -> dict[str, Any]:
    """Serving figures of one index, in this (fresh) process."""
    index = GalleryIndex.open(index_dir)
    opened_rss = proc_memory_mb("VmRSS")
    out: dict[str, Any] = {"vectors": len(index), "open_rss_gb": round(opened_rss / 1024, 3)}
    index.search(queries[:16], K)  # warm-up
    for batch in (1, 16):
        times = []
        for start in range(0, len(queries) - batch + 1, batch):
            t = time.perf_counter()
            index.search(queries[start : start + batch], K)
            times.append((time.perf_counter() - t) * 1000)
        out[f"p50_ms_batch{batch}"] = round(float(np.percentile(times, 50)), 3)
        out[f"p99_ms_batch{batch}"] = round(float(np.percentile(times, 99)), 3)
    out["serve_rss_gb"] = round(proc_memory_mb("VmRSS") / 1024, 3)
    out["serve_rss_anon_gb"] = round(proc_memory_mb("RssAnon") / 1024, 3)
    if exact_ids is not None:
        found = [[h.id for h in hits] for hits in index.search(queries[: len(exact_ids)], K)]
        out["recall_at_10"] = recall_at_10(found, exact_ids)
    size = (index_dir / FAISS_FILE).stat().st_size
    out["bytes_per_vector"] = round(size / len(index), 1)
    out["disk_bytes_per_vector"] = round(
        sum(f.stat().st_size for f in index_dir.rglob("*") if f.is_file()) / len(index), 1
    )
    return out


def recall_at_10(found, truth: np.ndarray) -> float:
    """The share of each query's exact top 10 among its 10 hits, averaged."""
    pairs = zip(found, truth, strict=True)
    return round(float(np.mean([len(set(f) & set(t)) / K for f, t in pairs])), 4)


def exact_truth(index_dir: Path, queries: np.ndarray) -> np.ndarray:
    """Each query's exact top 10 over the index's stored vectors (streamed)."""
    index = GalleryIndex.open(index_dir)
    if index.store is not None:
        chunks = index.store.chunks()
    else:
        chunks = (
            (s, index.vectors(np.arange(s, min(s + 65536, len(index))))) for s in range(0, len(index), 65536)
        )
    return exact_neighbours(chunks, queries, K)


def cached_truth(index_dir: Path, queries: np.ndarray) -> Path:
    """The file of the queries' exact top 10, computed once per build of the index (a pass over its whole
    store: minutes at 10M) and reused while the build and the queries are the same."""
    key = hashlib.sha256(queries.tobytes()).hexdigest()[:16]
    built_at = json.loads((index_dir / "manifest.json").read_text())["built_at"]
    path = index_dir.parent / f".{index_dir.name}.truth-{key}.npz"
    if path.is_file():
        with np.load(path) as cached:
            if str(cached["built_at"]) == built_at:
                return path
    np.savez(path, ids=exact_truth(index_dir, queries), built_at=built_at)
    return path


def retune(index_dir: Path) -> dict[str, Any]:
    """Tune a built compressed index's search parameters again, as its build does after the fill (the
    build's recall sample: the same gallery items, their exact neighbours over the store), and write them
    into its manifest: for an index built before a fix to the search or the tuner, without building again.
    The manifest's build stamp is kept (the vectors did not change)."""
    index = GalleryIndex.open(index_dir)
    if index.store is None:
        raise IndexConfigError(f"{index_dir}: not a compressed index with a vector store")
    at = recall_positions(len(index))
    queries = index.store.rows(at)
    chunks = tqdm(index.store.chunks(), desc="exact", total=-(-len(index) // EXACT_CHUNK), unit="chunk")
    sample = RecallSample(at, queries, exact_neighbours(chunks, queries, RECALL_DEPTH))
    params, recall = tune_search_params(index.index, sample, store=index.store)
    replace_manifest(index_dir, index.manifest.model_copy(update={"search_params": params, "recall": recall}))
    return {"search_params": params, "recall": recall.model_dump() if recall else None}


def search_grid(index_dir: Path, queries: np.ndarray, grid: list[tuple[int, int]]) -> list[dict[str, Any]]:
    """Recall@10 (and 1-recall@10: the exact nearest among the 10) of the truth queries and the p50 of 100
    of them at batch 1, at each (nprobe, rerank) of `grid`."""
    with np.load(cached_truth(index_dir, queries)) as cached:
        truth = cached["ids"]
    index = GalleryIndex.open(index_dir)
    rows = []
    for nprobe, rerank in grid:
        params = {"nprobe": nprobe, "rerank": rerank}
        times = []
        for i in range(100):
            started = time.perf_counter()
            search_index(index.index, queries[i : i + 1], K, params, index.store)
            times.append(1000 * (time.perf_counter() - started))
        _, found = search_index(index.index, queries, K, params, index.store)
        rows.append({
            **params,
            "recall_at_10": recall_at_10(found, truth),
            "one_recall_at_10": round(float(np.mean([t[0] in f for f, t in zip(found, truth)])), 4),  # noqa: B905
            "p50_ms_batch1": round(float(np.median(times)), 2),
        })  # fmt: skip
    return rows


def parse_grid(text: str) -> list[tuple[int, int]]:
    """NPROBE:RERANK,... as (nprobe, rerank) pairs (argparse type)."""
    try:
        pairs = [tuple(int(v) for v in pair.split(":")) for pair in text.split(",")]
    except ValueError:
        pairs = []
    if not pairs or any(len(p) != 2 or min(p) < 1 for p in pairs):
        raise argparse.ArgumentTypeError(
            f"expected NPROBE:RERANK[,NPROBE:RERANK...] of positive integers: {text!r}"
        )
    return pairs


def measure_in_subprocess(index_dir: Path, queries_file: Path, truth_file: Path | None) -> dict[str, Any]:
    command = [
        sys.executable,
        __file__,
        "--measure-only",
        str(index_dir),
        "--queries-file",
        str(queries_file),
    ]
    if truth_file is not None:
        command += ["--truth-file", str(truth_file)]
    done = subprocess.run(command, check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vectors", type=int)
    parser.add_argument("--base", type=Path, default=Path("data/scale/base.npz"))
    parser.add_argument("--make-base", type=Path, metavar="INDEX")
    parser.add_argument("--out", type=Path)
    parser.add_argument("--compare", type=Path, action="append", default=[], help="index measured alongside")
    parser.add_argument("--budget", default="4G", help="--memory-budget of the build (default 4G)")
    parser.add_argument("--queries", type=int, default=1000)
    parser.add_argument("--rebuild", action="store_true")
    parser.add_argument("--build-only", action="store_true", help="build (or resume), measure later")
    parser.add_argument("--retune", action="store_true", help="tune the built --out index's search again")
    parser.add_argument("--json", type=Path)
    parser.add_argument(
        "--grid",
        type=parse_grid,
        help="NPROBE:RERANK,...: recall@10 and p50 of the built --out index at each, nothing else measured",
    )
    parser.add_argument("--measure-only", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--queries-file", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--truth-file", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.make_base:
        make_base(args.make_base, args.base)
        return
    if args.retune:
        if args.out is None:
            parser.error("--retune needs --out DIR")
        try:
            print(json.dumps(retune(args.out), indent=2))
        except (IndexConfigError, IndexFormatError) as exc:
            parser.error(str(exc))
        return
    if args.measure_only:
        truth = np.load(args.truth_file)["ids"] if args.truth_file else None
        print(json.dumps(measure(args.measure_only, np.load(args.queries_file), truth)))
        return
    if args.vectors is None or args.out is None:
        parser.error("--vectors N and --out DIR are needed (or --make-base INDEX)")
    for index_dir in ([args.out] if args.grid else []) + args.compare:
        if not (index_dir / "manifest.json").is_file():
            parser.error(f"{index_dir}: not a built index (no manifest.json)")
    from index.faiss_index import parse_memory

    gallery = GeneratedGallery(Base.load(args.base), args.vectors)
    if args.grid:
        truth_queries = gallery.queries(args.queries, seed=1)[:TRUTH_QUERIES]
        print(json.dumps(search_grid(args.out, truth_queries, args.grid), indent=2))
        return
    results: dict[str, Any] = {"machine": machine(), "vectors": args.vectors, "base": gallery.describe()[0]}
    figures = args.out.with_name(args.out.name + ".build.json")  # beside the index, from its build
    if args.rebuild or not (args.out / "manifest.json").is_file():
        options = BuildOptions(view="satellite", factory="auto", memory_budget=parse_memory(args.budget))
        results["build"] = build(args.out, gallery, options)
        figures.write_text(json.dumps(results["build"], indent=2))
    else:
        results["build"] = json.loads(figures.read_text()) if figures.is_file() else None
    if args.build_only:
        print(json.dumps(results["build"], indent=2))
        return
    queries = gallery.queries(args.queries, seed=1)
    scratch = args.out.parent / f".{args.out.name}.queries.npy"
    np.save(scratch, queries)
    truth_file = cached_truth(args.out, queries[:TRUTH_QUERIES])
    results["serve"] = measure_in_subprocess(args.out, scratch, truth_file)
    serve = results["serve"]
    for other in args.compare:  # same queries, same run: the goals are ratios to these
        measured = measure_in_subprocess(other, scratch, None)
        measured["p50_ratio"] = round(serve["p50_ms_batch1"] / measured["p50_ms_batch1"], 2)
        other_build = other.with_name(other.name + ".build.json")
        if results["build"] and other_build.is_file():
            peak = json.loads(other_build.read_text())["build_peak_rss_gb"]
            measured["build_peak_rss_ratio"] = round(results["build"]["build_peak_rss_gb"] / peak, 2)
        results.setdefault("compare", {})[str(other)] = measured
    results.update(
        build_peak_rss_gb=results["build"]["build_peak_rss_gb"] if results["build"] else None,
        serve_rss_gb=serve["serve_rss_gb"],
        p50_ms=serve["p50_ms_batch1"],
        recall_at_10=serve.get("recall_at_10"),
        bytes_per_vector=serve["bytes_per_vector"],
    )
    report(results, args.json)
    print(json.dumps({k: v for k, v in results.items() if k != "machine"}, indent=2))


if __name__ == "__main__":
    main()
