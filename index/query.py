"""From query image files to ranked hits: the path shared by `asa-index query`, `asa-track` and `asa-edge`
(the hits become GeoJSON in `index.features`). Torch-free: it takes any describer, the checkpoint's
`index.embed.DescriptorModel` or the exported model's `index.onnx_model.OnnxDescriber`."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
from PIL import Image

from index.gallery import GalleryIndex, Near, SearchHit
from index.sources import open_queries

BATCH = 16  # images decoded and described at once: memory bounded whatever the number of files


class ImageDescriber(Protocol):
    @property
    def img_size(self) -> int: ...

    def describe_images(self, images: Sequence[Image.Image]) -> np.ndarray: ...


def describe_files(describer: ImageDescriber, paths: Sequence[str | Path]) -> np.ndarray:
    """Descriptors of image files, decoded as the service decodes uploads."""
    return describer.describe_images(open_queries(paths, describer.img_size))


def localize_files(
    describer: ImageDescriber,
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
