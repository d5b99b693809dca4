"""How deep must a compressed index's candidate list be at N vectors? (issue 30: recall@10 at 10M)

bench_scale's compressed indexes find candidates by codes of a 256-d PCA of the descriptors and re-rank
them exactly from the float16 store: recall@10 is the share of the exact top 10 inside the candidates. This
measures that share for candidate lists of each depth R ordered by a code, over the whole generated gallery
of N items (bench_scale's generator and its 200 truth queries), without the inverted lists (so it is what
the codes allow with every list probed):

- `pca{d}`: exact distances between the d-d PCA projections (any code of that projection does no better);
- `pca256-pq64`: the PQ64 codes of the 256-d projection, asymmetric distances (the index's until
  2026-12-23);
- `pca{d}-sq{b}`: b-bit scalar codes of the d-d projection (d bytes a vector at 8 bits).

Every replica is generated from the base by its low-rank distortion (bench_scale's `distort`): its
projections are computed from the base's projections and the distortion's factors, so a pass over 10M
items takes minutes, not a pass over 61 GB of descriptors.

Usage: python bench/scale_ordering.py --vectors 10000000 [--base data/scale/base.npz] [--json OUT]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import faiss
import numpy as np
from bench_scale import RANK, TRUTH_QUERIES, Base, GeneratedGallery, distortion
from common import machine, report
from tqdm import tqdm

DEPTHS = (10, 32, 64, 128, 256, 512, 1024, 2048, 4096)
PCA_DIMS = (256, 384, 512, 768)
SQ_BITS = {
    4: faiss.ScalarQuantizer.QT_4bit,
    6: faiss.ScalarQuantizer.QT_6bit,
    8: faiss.ScalarQuantizer.QT_8bit,
}
CODES = (("pq64", 256, 0), ("sq8", 256, 8), ("sq6", 256, 6), ("sq4", 256, 4), ("sq8", 128, 8))
PCA_SAMPLE = 60_000  # generated items the projection and the codes are trained on


class TopR:
    """Each query's R smallest distances so far, over (ids, distances) blocks."""

    def __init__(self, queries: int, depth: int) -> None:
        self.depth = depth
        self.d = np.full((queries, 0), np.inf, np.float32)
        self.ids = np.zeros((queries, 0), np.int64)

    def add(self, first: int, d: np.ndarray) -> None:
        ids = np.broadcast_to(np.arange(first, first + d.shape[1]), d.shape)
        d, ids = np.concatenate([self.d, d], 1), np.concatenate([self.ids, ids], 1)
        if d.shape[1] > self.depth:
            keep = np.argpartition(d, self.depth - 1, axis=1)[:, : self.depth]
            d, ids = np.take_along_axis(d, keep, 1), np.take_along_axis(ids, keep, 1)
        self.d, self.ids = d, ids

    def ranked(self) -> np.ndarray:
        return np.take_along_axis(self.ids, np.argsort(self.d, axis=1, kind="stable"), 1)


def pca(sample: np.ndarray, dims: int) -> np.ndarray:
    """[dim, dims] principal directions of the sample (centred)."""
    centred = sample - sample.mean(0)
    _, vectors = np.linalg.eigh(centred.T @ centred)
    return np.ascontiguousarray(vectors[:, ::-1][:, :dims], dtype=np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vectors", type=int, required=True)
    parser.add_argument("--base", type=Path, default=Path("data/scale/base.npz"))
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    gallery = GeneratedGallery(Base.load(args.base), args.vectors)
    base, n_base = gallery.base.vectors, len(gallery.base.vectors)
    queries = gallery.queries(1000, seed=1)[:TRUTH_QUERIES]  # bench_scale's truth queries
    rng = np.random.default_rng(5)
    sample = np.concatenate(
        [gallery.descriptors(range(i, i + 1)) for i in np.sort(rng.choice(args.vectors, PCA_SAMPLE, False))]
    )
    directions = pca(sample, max(PCA_DIMS))
    q_proj = queries @ directions
    base_proj = base @ directions
    codes = {}
    for kind, dims, bits in CODES:
        code = (
            faiss.IndexPQ(dims, 64, 8) if kind == "pq64" else faiss.IndexScalarQuantizer(dims, SQ_BITS[bits])
        )
        code.train(np.ascontiguousarray(sample @ directions[:, :dims]))
        codes[f"pca{dims}-{kind}"] = (dims, code)
    deepest = max(DEPTHS)
    exact = TopR(len(queries), 10)
    lists = {f"pca{d}": TopR(len(queries), deepest) for d in PCA_DIMS}
    lists.update({name: TopR(len(queries), deepest) for name in codes})
    scale = gallery.eps * math.sqrt(base.shape[1] / RANK)
    for replica in tqdm(range(gallery.replicas), desc="replicas", unit="replica"):
        first, count = replica * n_base, min(n_base, args.vectors - replica * n_base)
        b, b_proj = base[:count], base_proj[:count]
        if replica:
            u, v = distortion(replica, gallery.variation, gallery.seed)
            bv = (b @ v) * scale
            x = b + bv @ u.T
            norms = np.linalg.norm(x, axis=1, keepdims=True)
            x_proj = (b_proj + bv @ (u.T @ directions)) / norms
            x = x / norms
        else:
            x, x_proj = b, b_proj
        exact.add(first, 2 - 2 * queries @ x.T)
        for d in PCA_DIMS:
            p = x_proj[:, :d]
            lists[f"pca{d}"].add(first, (p**2).sum(1)[None] - 2 * q_proj[:, :d] @ p.T)
        for name, (dims, code) in codes.items():
            code.reset()
            code.add(np.ascontiguousarray(x_proj[:, :dims]))
            dist, ids = code.search(np.ascontiguousarray(q_proj[:, :dims]), min(deepest, count))
            full = np.full((len(queries), count), np.inf, np.float32)
            np.put_along_axis(full, ids, dist, 1)
            lists[name].add(first, full)
    truth = exact.ranked()
    results = {"machine": machine(), "vectors": args.vectors, "queries": len(queries), "share": {}}
    for name, top in lists.items():
        ranked = top.ranked()
        results["share"][name] = {
            str(r): round(float(np.mean([len(set(t) & set(c[:r])) / 10 for t, c in zip(truth, ranked)])), 4)  # noqa: B905
            for r in DEPTHS
        }
    report(results, args.json)
    width = max(len(n) for n in lists)
    print(f"{'code':{width}} " + " ".join(f"{r:>6}" for r in DEPTHS))
    for name, shares in results["share"].items():
        print(f"{name:{width}} " + " ".join(f"{shares[str(r)]:6.3f}" for r in DEPTHS))


if __name__ == "__main__":
    main()
