"""A generated top-down ground image: coloured blocks and discs on a plain field, like roofs and trees seen
from above; enough corners and blobs for any local feature, no shared data needed."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw, ImageFilter


def textured_ground(size: int, seed: int) -> np.ndarray:
    """An RGB uint8 [size, size, 3] image, the same for the same seed."""
    rng = np.random.default_rng(seed)
    image = Image.new("RGB", (size, size), tuple(int(c) for c in rng.integers(60, 120, 3)))
    draw = ImageDraw.Draw(image)
    for _ in range(size * size // 700):
        x, y = (int(v) for v in rng.integers(-20, size, 2))
        w, h = (int(v) for v in rng.integers(5, 36, 2))
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        shape = draw.rectangle if rng.random() < 0.7 else draw.ellipse
        shape([x, y, x + w, y + h], fill=colour)
    return np.asarray(image.filter(ImageFilter.GaussianBlur(0.7)))
