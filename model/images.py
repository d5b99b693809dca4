"""Image files: which file names count as images, and the one decode path (open -> EXIF orientation -> RGB,
optionally resized) shared by training, evaluation, the index build, queries and the service."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import BinaryIO

import numpy as np
from PIL import Image, ImageOps

# File suffix (any case) -> the Pillow format that reads it: the images a University-1652 folder, a gallery
# folder or a flight folder may hold. (Service uploads are identified by their bytes: service/images.py.)
IMAGE_FORMATS: dict[str, str] = {
    ".jpg": "JPEG",
    ".jpeg": "JPEG",
    ".png": "PNG",
    ".tif": "TIFF",
    ".tiff": "TIFF",
    ".webp": "WEBP",
    ".bmp": "BMP",
}
IMAGE_SUFFIXES = frozenset(IMAGE_FORMATS)
PIL_FORMATS = tuple(dict.fromkeys(IMAGE_FORMATS.values()))  # JPEG also opens multi-picture (MPO) files

# What Pillow (and rasterio) raise for files that are not, or no longer, readable images.
DECODE_ERRORS: tuple[type[Exception], ...] = (
    OSError,
    ValueError,
    SyntaxError,
    EOFError,
    Image.DecompressionBombError,
)

# JPEG draft decoding (at 1/2, 1/4 or 1/8 scale) only when the photo is this many times the target size:
# a 16-megapixel flight photo then decodes ~8x faster, while ordinary tiles decode exactly as asa-eval does.
DRAFT_FACTOR = 8


def is_image_name(name: str) -> bool:
    """An image file by its suffix; dot-files are not (macOS "._x.jpg" resource forks are not images)."""
    return not name.startswith(".") and Path(name).suffix.lower() in IMAGE_SUFFIXES


def open_rgb(source: str | Path | BinaryIO, size: int | None = None) -> Image.Image:
    """Open, apply EXIF orientation, convert to RGB and (with `size`) resize to size x size (see
    `resize_square`). The file is closed before returning: no handle outlives the call (DataLoader
    workers, many files)."""
    with Image.open(source) as image:
        use_draft(image, size)
        return upright_rgb(image, size)


def use_draft(image: Image.Image, size: int | None) -> None:
    """Ask a large JPEG to decode at 1/2..1/8 scale (still >= DRAFT_FACTOR/2 x size); a no-op otherwise."""
    if size is not None and image.format == "JPEG" and min(image.size) >= DRAFT_FACTOR * size:
        image.draft("RGB", (DRAFT_FACTOR // 2 * size, DRAFT_FACTOR // 2 * size))


def upright_rgb(image: Image.Image, size: int | None = None) -> Image.Image:
    """An open image upright (EXIF orientation), RGB (any mode), pixels loaded, optionally resized."""
    with contextlib.suppress(ValueError, TypeError, SyntaxError):  # a malformed orientation tag: as stored
        image = ImageOps.exif_transpose(image)
    rgb = to_rgb(image)
    rgb.load()  # pixels read now, while the source is open
    return rgb if size is None else resize_square(rgb, size)


def resize_square(image: Image.Image, size: int) -> Image.Image:
    """Resize (aspect ratio not kept) to ``size`` x ``size`` with bicubic: the model input's resize rule
    (`ModelConfig.resize`, "squash-bicubic")."""
    return image.resize((size, size), Image.Resampling.BICUBIC)


def model_input(image: Image.Image, size: int, mean: tuple[float, ...], std: tuple[float, ...]) -> np.ndarray:
    """The model's input for one image, float32 [3, size, size]: resized (`resize_square`, unless already
    size x size), scaled to [0, 1], normalised per channel. Torch-free: the ONNX runtimes use it directly,
    `model.transforms.EvalTransform` wraps it in a tensor."""
    rgb = to_rgb(image)
    if rgb.size != (size, size):
        rgb = resize_square(rgb, size)
    return normalized_chw(rgb, mean, std)


def normalized_chw(image: Image.Image, mean: tuple[float, ...], std: tuple[float, ...]) -> np.ndarray:
    """An RGB image as float32 CHW in [0, 1], minus `mean`, divided by `std` (per channel)."""
    array = np.asarray(image, dtype=np.float32) / 255.0
    chw = np.ascontiguousarray(array.transpose(2, 0, 1))
    return (chw - _per_channel(mean)) / _per_channel(std)


def _per_channel(values: tuple[float, ...]) -> np.ndarray:
    return np.asarray(values, dtype=np.float32).reshape(3, 1, 1)


def to_rgb(image: Image.Image) -> Image.Image:
    """Any Pillow mode as 8-bit RGB. 16-bit integer images are scaled by 1/257 and float or 32-bit images
    min-max stretched (a plain convert would clip them to white); alpha is dropped."""
    if image.mode == "RGB":
        return image
    if image.mode in ("I", "F") or image.mode.startswith("I;16"):
        values = np.asarray(image, dtype=np.float64)
        if image.mode.startswith("I;16"):
            scaled = values / 257.0
        else:
            low, high = float(values.min()), float(values.max())
            scaled = (values - low) * (255.0 / (high - low)) if high > low else np.zeros_like(values)
        return Image.fromarray(np.clip(scaled + 0.5, 0, 255).astype(np.uint8), "L").convert("RGB")
    if image.mode == "P" and "transparency" in image.info:
        image = image.convert("RGBA")  # palette transparency is applied through RGBA, as Pillow advises
    return image.convert("RGB")
