"""index.vlad: the VLAD of local descriptors equals its definition, is a unit vector, and ranks an image's
own gallery entry first when their descriptors come from the same place."""

from __future__ import annotations

import numpy as np
import pytest

from index.vlad import VladCodebook


def unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def test_the_vlad_is_the_definition_written_out():
    rng = np.random.default_rng(0)
    codebook = VladCodebook(unit(rng.normal(size=(8, 16))).astype(np.float32))
    x = unit(rng.normal(size=(300, 16))).astype(np.float32)
    expected = np.zeros((8, 16))
    for v in x:  # the definition, one descriptor at a time
        nearest = int(np.argmin(((codebook.centroids - v) ** 2).sum(1)))
        expected[nearest] += v - codebook.centroids[nearest]
    expected = unit(expected).ravel()
    expected = np.sign(expected) * np.sqrt(np.abs(expected))
    np.testing.assert_allclose(codebook.describe(x), expected / np.linalg.norm(expected), atol=1e-5)
    assert codebook.describe(x[:0]).shape == (128,) and not codebook.describe(x[:0]).any()


def test_an_image_ranks_its_own_place_first_among_others():
    rng = np.random.default_rng(1)
    places = [unit(rng.normal(size=(40, 32))) for _ in range(12)]  # each place: its own local patterns

    def seen(place: np.ndarray, n: int) -> np.ndarray:  # a view: some of the place's patterns, with noise
        picked = place[rng.integers(0, len(place), n)]
        return unit(picked + rng.normal(scale=0.15, size=picked.shape)).astype(np.float32)

    gallery_views = [seen(p, 400) for p in places]
    codebook = VladCodebook.fit(np.concatenate(gallery_views), codewords=16)
    gallery = codebook.describe_many(gallery_views)
    assert gallery.shape == (12, 16 * 32)
    np.testing.assert_allclose(np.linalg.norm(gallery, axis=1), 1.0, atol=1e-5)
    queries = codebook.describe_many([seen(p, 150) for p in places])
    assert (np.argmax(queries @ gallery.T, axis=1) == np.arange(12)).all()


def test_a_codebook_needs_more_descriptors_than_codewords():
    with pytest.raises(ValueError, match="cannot fit 64 codewords"):
        VladCodebook.fit(np.zeros((10, 8), np.float32))
