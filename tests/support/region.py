"""A tiny asa-synth region with its satellite and drone indexes (the service tests' gallery), and the
images in it."""

from __future__ import annotations

import io
from pathlib import Path

from PIL import Image

from index.build.options import BuildOptions
from index.build.runner import build_index
from index.sources import Sources
from model.checkpoint import DEMO_CHECKPOINT
from synth.writer import SynthConfig, generate


def build_region(root: Path) -> Path:
    """Generate the region under `root` and index it; one drone image has no geotag."""
    generate(
        SynthConfig(
            root / "synth", seed=21, train_locations=0, test_locations=6, distractors=2, views=2, size=64
        ),
        progress=False,
    )
    synth = root / "synth"
    stray = synth / "test" / "gallery_drone" / "unknown-place"
    stray.mkdir()
    Image.new("RGB", (64, 64), (40, 90, 40)).save(stray / "photo.jpg")
    options = {"workers": 0, "batch_size": 8}
    for view, folder in (("satellite", "gallery_satellite"), ("drone", "gallery_drone")):
        sources = Sources(images=[(synth / "test" / folder, synth / "geotags.csv")])
        build_index(root / view, sources, DEMO_CHECKPOINT, BuildOptions(view=view, **options), "cpu", False)
    return root


def drone_photo(region: Path, location: str = "0001") -> Path:
    folders = sorted((region / "synth" / "test" / "query_drone").iterdir())
    folder = next((f for f in folders if f.name == location), folders[0])
    return sorted(folder.iterdir())[0]


def satellite_tile(region: Path, index: int = 0) -> Path:
    folder = sorted((region / "synth" / "test" / "gallery_satellite").iterdir())[index]
    return next(folder.iterdir())


def png_bytes(image: Image.Image, fmt: str = "PNG", **params) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, fmt, **params)
    return buffer.getvalue()
