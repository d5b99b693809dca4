"""A tiny University-1652-layout training set: four locations of noisy single-colour images."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

CLASSES = ["0001", "0002", "0003", "0004"]
COLOURS = [(200, 40, 40), (40, 200, 40), (40, 40, 200), (200, 200, 40)]


def write_image(path: Path, colour: tuple[int, int, int], seed: int) -> None:
    rng = np.random.default_rng(seed)
    pixels = np.clip(np.array(colour) + rng.normal(0, 25, (48, 48, 3)), 0, 255).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(pixels).save(path)


def write_train_root(root: Path) -> Path:
    """`root/train/{satellite,drone}/<location>/...`: one satellite image and three drone views each."""
    for n, (name, colour) in enumerate(zip(CLASSES, COLOURS, strict=True)):
        write_image(root / "train" / "satellite" / name / f"{name}.jpg", colour, seed=n)
        for v in range(3):
            write_image(root / "train" / "drone" / name / f"image-{v + 1:02d}.jpeg", colour, seed=10 * n + v)
    return root
