"""Ground to match against: a generated top-down image (coloured blocks and discs on a plain field, like
roofs and trees seen from above; corners and blobs for any local feature, no shared data needed), and
photos cut from a reference by a known similarity."""

from __future__ import annotations

import math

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


def similarity(angle_deg: float, scale: float, tx: float, ty: float) -> np.ndarray:
    """Query pixels -> reference pixels: rotate (clockwise on screen, y down) and scale about the origin,
    then shift. A query so cut looks along `angle_deg` clockwise from the reference's up."""
    c, s = scale * math.cos(math.radians(angle_deg)), scale * math.sin(math.radians(angle_deg))
    return np.array([[c, -s, tx], [s, c, ty], [0, 0, 1.0]])


def cut(reference: np.ndarray, truth: np.ndarray, size: int = 256) -> np.ndarray:
    import cv2

    return cv2.warpPerspective(reference, truth, (size, size), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)


def centre_error(result, truth: np.ndarray, size: int = 256) -> float:
    centre = ((size - 1) / 2, (size - 1) / 2)
    expected = truth @ np.array([*centre, 1.0])
    return float(np.linalg.norm(np.array(result.map(*centre)) - expected[:2] / expected[2]))
