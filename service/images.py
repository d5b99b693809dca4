"""Uploaded images: format from the bytes, size limits before decoding, every failure a client error.

Order matters for safety: `Image.open` only parses the header, so the format and the pixel count are checked
before any pixel is decoded (a decompression bomb is refused by its header, never expanded).
"""

from __future__ import annotations

import io
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from PIL import Image, UnidentifiedImageError

from model.images import resize_square, upright_rgb, use_draft
from service.problems import Problem

# The one table of accepted uploads: Pillow format -> (media type, name in messages).
UPLOAD_FORMATS: dict[str, tuple[str, str]] = {
    "JPEG": ("image/jpeg", "JPEG"),
    "PNG": ("image/png", "PNG"),
    "WEBP": ("image/webp", "WebP"),
    "TIFF": ("image/tiff", "TIFF"),
}
FORMATS = tuple(UPLOAD_FORMATS)
MEDIA_TYPES = tuple(media_type for media_type, _ in UPLOAD_FORMATS.values())
_NAMES = [name for _, name in UPLOAD_FORMATS.values()]
UNSUPPORTED = f"the body is not a {', '.join(_NAMES[:-1])} or {_NAMES[-1]} image"


@dataclass(frozen=True)
class ImageLimits:
    max_pixels: int
    min_side: int


def decode_upload(data: bytes, limits: ImageLimits, size: int) -> Image.Image:
    """The upload as an upright RGB image of size x size, or a Problem (400 / 413 / 415)."""
    with open_upload(data, limits) as image:
        use_draft(image, size)
        return _decoded(image, lambda im: upright_rgb(im, size))  # a multi-frame image: its first frame


def decode_upload_pair(
    data: bytes, limits: ImageLimits, size: int, keep_side: int
) -> tuple[Image.Image, np.ndarray]:
    """The model's size x size image and the upload's own pixels (upright RGB, longest side at most
    `keep_side`, aspect kept) for geometric verification: one decode for both."""
    with open_upload(data, limits) as image:
        use_draft(image, keep_side)
        full = _decoded(image, upright_rgb)
    if max(full.size) > keep_side:
        full.thumbnail((keep_side, keep_side), Image.Resampling.LANCZOS)
    return resize_square(full, size), np.asarray(full)


def open_upload(data: bytes, limits: ImageLimits) -> Image.Image:
    """The upload opened (header only) and its format and size checked, or a Problem (400 / 413 / 415)."""
    if not data:
        raise Problem(400, "Empty image", "the request carried no image bytes")
    try:  # Pillow raises DecompressionBombError itself past 2x MAX_IMAGE_PIXELS (set from max_pixels)
        image = Image.open(io.BytesIO(data), formats=FORMATS)
    except UnidentifiedImageError as exc:
        if signature(data):  # the right magic bytes, an unreadable header
            raise Problem(
                400, "Corrupt image", f"a {signature(data)} signature but no readable header"
            ) from exc
        raise Problem(415, "Unsupported image format", UNSUPPORTED) from exc
    except Image.DecompressionBombError as exc:
        raise Problem(413, "Image too large", str(exc)) from exc
    except (OSError, SyntaxError, ValueError) as exc:  # a recognised format with a broken header
        raise Problem(400, "Corrupt image", f"the image header cannot be read: {exc}") from exc
    try:
        check_dimensions(image, limits)
    except Problem:
        image.close()
        raise
    return image


def _decoded(image: Image.Image, decode: Callable[[Image.Image], Image.Image]) -> Image.Image:
    try:
        return decode(image)
    except (OSError, SyntaxError, ValueError, EOFError) as exc:  # truncated or corrupt pixel data
        raise Problem(400, "Corrupt image", f"the {image.format} data cannot be decoded: {exc}") from exc


def signature(data: bytes) -> str | None:
    """The supported format whose magic bytes start `data`, if any."""
    if data.startswith(b"\xff\xd8\xff"):
        return "JPEG"
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "PNG"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "WebP"
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        return "TIFF"
    return None


def check_dimensions(image: Image.Image, limits: ImageLimits) -> None:
    width, height = image.size
    if width * height > limits.max_pixels:
        raise Problem(
            413,
            "Image too large",
            f"{width}x{height} = {width * height} pixels; the limit is {limits.max_pixels}",
        )
    if min(width, height) < limits.min_side:
        raise Problem(
            400, "Image too small", f"{width}x{height}; each side must be >= {limits.min_side} pixels"
        )
