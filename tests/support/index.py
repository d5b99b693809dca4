"""Building test indexes of a tiny asa-synth gallery with the committed demo model."""

from __future__ import annotations

from pathlib import Path

import faiss
import numpy as np

from index.build.options import BuildOptions
from index.build.runner import build_index
from index.gallery import GalleryIndex
from index.sources import Sources
from model.checkpoint import DEMO_CHECKPOINT


def gallery_sources(synth: Path, view: str = "satellite") -> Sources:
    folder = "gallery_satellite" if view == "satellite" else "gallery_drone"
    return Sources(images=[(synth / "test" / folder, synth / "geotags.csv")])


def build(out: Path, sources: Sources, **options) -> None:
    options = {"view": "satellite", "workers": 0, "batch_size": 4, **options}
    build_index(out, sources, DEMO_CHECKPOINT, BuildOptions(**options), device="cpu", progress=False)


def vectors_of(path: Path) -> np.ndarray:
    index = faiss.read_index(str(path / "index.faiss"))
    return index.reconstruct_n(0, index.ntotal)


def names_of(path: Path) -> list[str]:
    return [r.name for r in GalleryIndex.open(path).table.all_records()]
