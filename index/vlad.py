"""VLAD: one global descriptor per image aggregated from a matcher's local descriptors (Jégou et al., CVPR
2010), with a codebook fitted on the gallery's own descriptors: a retrieval that needs no training.

Each local descriptor is assigned to its nearest codeword; the residuals (descriptor - codeword) are summed
per codeword, each codeword's sum is L2-normalised (intra-normalisation, Arandjelović and Zisserman 2013),
the whole is power-normalised (signed square root) and L2-normalised, so that the dot product of two VLADs
is their cosine similarity. Measured against the committed model on real photos in docs/real-imagery.md.

`asa-features` stores each item's VLAD beside its local features (`store_gallery_vlads`); `search_vlad`
ranks a gallery by it (what the service's `ASA_CANDIDATES=vlad` verifies).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from index.local_features import FeatureSet, LocalFeatureStore, write_vlad

CODEWORDS = 64  # 64 x 128-d ALIKED descriptors: an 8,192-d VLAD
KMEANS_ITERATIONS = 25
KMEANS_SAMPLE = 200_000  # descriptors the codebook is fitted on at most


@dataclass(frozen=True)
class VladCodebook:
    centroids: np.ndarray  # [k, d] float32

    @classmethod
    def fit(cls, descriptors: np.ndarray, codewords: int = CODEWORDS, seed: int = 0) -> VladCodebook:
        """k-means (FAISS) on up to `KMEANS_SAMPLE` of the gallery's local descriptors [n, d]."""
        import faiss

        data = np.ascontiguousarray(descriptors, dtype=np.float32)
        if len(data) < codewords:
            raise ValueError(f"{len(data)} descriptors cannot fit {codewords} codewords")
        if len(data) > KMEANS_SAMPLE:
            data = data[np.random.default_rng(seed).choice(len(data), KMEANS_SAMPLE, replace=False)]
        kmeans = faiss.Kmeans(data.shape[1], codewords, niter=KMEANS_ITERATIONS, seed=seed, verbose=False)
        kmeans.train(data)
        return cls(np.ascontiguousarray(kmeans.centroids, dtype=np.float32))

    @property
    def dim(self) -> int:
        return self.centroids.size

    def describe(self, descriptors: np.ndarray) -> np.ndarray:
        """The unit VLAD [k * d] of one image's local descriptors [n, d] (zeros for none)."""
        x = np.asarray(descriptors, dtype=np.float32)
        k, d = self.centroids.shape
        if not len(x):
            return np.zeros(k * d, np.float32)
        distances = (self.centroids**2).sum(1)[None] - 2 * x @ self.centroids.T
        nearest = np.argmin(distances, axis=1)
        assigned = np.zeros((len(x), k), np.float32)
        assigned[np.arange(len(x)), nearest] = 1.0
        residuals = assigned.T @ x - assigned.sum(0)[:, None] * self.centroids  # [k, d]
        norms = np.linalg.norm(residuals, axis=1, keepdims=True)
        residuals = np.divide(residuals, norms, out=np.zeros_like(residuals), where=norms > 0)
        flat = residuals.ravel()
        flat = np.sign(flat) * np.sqrt(np.abs(flat))
        return (flat / max(float(np.linalg.norm(flat)), 1e-12)).astype(np.float32)

    def describe_many(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """[len(images), k * d]: `describe` of each image's descriptors."""
        return np.stack([self.describe(d) for d in images]) if images else np.zeros((0, self.dim), np.float32)


SEARCH_ROWS = 4096  # gallery VLADs scored per block (float16 on disk, float32 in the product)


def store_gallery_vlads(index_dir: Path, entry: FeatureSet, seed: int = 0) -> FeatureSet:
    """Fit a codebook on a stored feature set's descriptors and store every item's VLAD beside them
    (`index.local_features.write_vlad`); the set is returned unchanged when it has too few descriptors."""
    store = LocalFeatureStore(index_dir / entry.directory, entry)
    total = len(store.descriptors)
    if total < CODEWORDS:
        return entry
    rows = np.sort(np.random.default_rng(seed).choice(total, min(total, KMEANS_SAMPLE), replace=False))
    codebook = VladCodebook.fit(np.asarray(store.descriptors[rows], np.float32), seed=seed)
    empty = np.zeros(codebook.dim, np.float32)
    vectors = (
        empty if (item := store.get(i)) is None else codebook.describe(item.descriptors)
        for i in range(len(store))
    )
    return write_vlad(index_dir, entry, codebook.centroids, vectors)


def search_vlad(
    store: LocalFeatureStore, queries: np.ndarray, k: int, allowed: Sequence[int] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The `k` items (ids, best first) whose stored VLAD has the highest cosine with any of `queries`
    ([v, dim]: a query's VLAD at each orientation tried), and those cosines; only `allowed` ids when given.
    Items without a reference score 0."""
    if store.vlad is None:
        raise ValueError(f"the {store.name!r} feature set has no VLAD vectors (run asa-features again)")
    queries = np.atleast_2d(np.asarray(queries, np.float32))
    ids = np.arange(len(store)) if allowed is None else np.asarray(sorted(set(allowed)), np.int64)
    scores = np.empty(len(ids), np.float32)
    for start in range(0, len(ids), SEARCH_ROWS):
        block = np.asarray(store.vlad[ids[start : start + SEARCH_ROWS]], np.float32)
        scores[start : start + SEARCH_ROWS] = (block @ queries.T).max(axis=1)
    best = np.argsort(-scores, kind="stable")[:k]
    return ids[best], scores[best]
