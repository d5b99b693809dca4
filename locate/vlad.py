"""VLAD: one global descriptor per image aggregated from a matcher's local descriptors (Jégou et al., CVPR
2010), with a codebook fitted on the gallery's own descriptors: a retrieval that needs no training.

Each local descriptor is assigned to its nearest codeword; the residuals (descriptor - codeword) are summed
per codeword, each codeword's sum is L2-normalised (intra-normalisation, Arandjelović and Zisserman 2013),
the whole is power-normalised (signed square root) and L2-normalised, so that the dot product of two VLADs
is their cosine similarity. Measured against the committed model on real photos in docs/real-imagery.md.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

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
