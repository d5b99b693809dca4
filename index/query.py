"""From query image files to ranked hits: the path shared by `asa-index query`, `asa-track` and `asa-edge`
(the hits become GeoJSON in `index.geojson`). Torch-free: it takes any `index.describer.Describer`."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from index.describer import Describer, describe_files
from index.gallery import GalleryIndex, Near, SearchHit

BATCH = 16  # images decoded and described at once: memory bounded whatever the number of files


def localize_files(
    describer: Describer,
    index: GalleryIndex,
    paths: Sequence[str | Path],
    k: int,
    near: Near | None = None,
) -> list[list[SearchHit]]:
    """The top-k gallery items of each image file, `BATCH` files at a time (SourceError names an unreadable
    one)."""
    hits: list[list[SearchHit]] = []
    for start in range(0, len(paths), BATCH):
        hits += index.search(describe_files(describer, paths[start : start + BATCH]), k, near=near)
    return hits
