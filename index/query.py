"""From a query image to ranked hits with a checkpoint: the path shared by `asa-index query` and
`asa-track` (the hits become GeoJSON in `index.features`)."""

from __future__ import annotations

import numpy as np

from index.embed import Embedder
from index.gallery import GalleryIndex, Near, SearchHit
from index.sources import open_queries


def describe_files(embedder: Embedder, paths: list[str]) -> np.ndarray:
    """Descriptors of image files, decoded as the service decodes uploads."""
    return embedder.describe_images(open_queries(paths, embedder.config.img_size))


def localize_files(
    embedder: Embedder, index: GalleryIndex, paths: list[str], k: int, near: Near | None = None
) -> list[list[SearchHit]]:
    return index.search(describe_files(embedder, paths), k, near=near)
