"""Image transforms for University-1652 training and evaluation.

Every random choice of a training transform is drawn from an explicit
``torch.Generator`` passed per call, so an augmentation depends only on the
seed of the sample, never on which DataLoader worker computes it or on the
global Python/NumPy/torch RNG state.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
import torch
from PIL import Image, ImageEnhance, ImageOps

IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)

View = Literal["satellite", "drone"]

# Satellite tiles are north-up but the drone circles the building, so only the
# satellite branch gets large rotations by default (as in the paper).
_DEFAULT_ROTATION: dict[str, float] = {"satellite": 90.0, "drone": 0.0}
_MEAN = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
_STD = torch.tensor(IMAGENET_STD).view(3, 1, 1)
_ENHANCERS = (ImageEnhance.Brightness, ImageEnhance.Contrast, ImageEnhance.Color)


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


def load_rgb(path: str | Path) -> Image.Image:
    """Open an image, apply its EXIF orientation and return an RGB copy.

    The file is closed before returning, so no handle outlives the call
    (important with DataLoader workers and many open files).
    """
    with Image.open(path) as image:
        rgb = to_rgb(ImageOps.exif_transpose(image))
        rgb.load()  # while the file is open
        return rgb


def to_normalized_tensor(image: Image.Image) -> torch.Tensor:
    """Convert to a float32 CHW tensor in [0, 1], then ImageNet-normalise."""
    if image.mode != "RGB":
        image = image.convert("RGB")
    array = np.asarray(image, dtype=np.float32) / 255.0
    tensor = torch.from_numpy(array).permute(2, 0, 1).contiguous()
    return (tensor - _MEAN) / _STD


def resize_square(image: Image.Image, size: int) -> Image.Image:
    """Resize (aspect ratio not kept) to ``size`` x ``size`` with bicubic."""
    return image.resize((size, size), Image.Resampling.BICUBIC)


def _uniform(generator: torch.Generator, low: float, high: float) -> float:
    return low + (high - low) * float(torch.rand((), generator=generator))


def _randint(generator: torch.Generator, high: int) -> int:
    """Uniform integer in [0, high)."""
    return int(torch.randint(high, (), generator=generator))


def _rotate(image: Image.Image, degrees: float) -> Image.Image:
    # Same canvas, rotation about the centre, black fill outside the source.
    return image.rotate(degrees, resample=Image.Resampling.BILINEAR, expand=False, fillcolor=(0, 0, 0))


def _pad_and_crop(image: Image.Image, pad: int, generator: torch.Generator) -> Image.Image:
    """Edge-pad by ``pad`` pixels, then crop a random window of the old size."""
    padded = np.pad(np.asarray(image), ((pad, pad), (pad, pad), (0, 0)), mode="edge")
    top = _randint(generator, 2 * pad + 1)
    left = _randint(generator, 2 * pad + 1)
    window = padded[top : top + image.height, left : left + image.width]
    return Image.fromarray(np.ascontiguousarray(window))


def _color_jitter(image: Image.Image, strength: float, generator: torch.Generator) -> Image.Image:
    """Brightness/contrast/saturation factors in [1-s, 1+s], in random order."""
    low, high = max(0.0, 1.0 - strength), 1.0 + strength
    for which in torch.randperm(len(_ENHANCERS), generator=generator).tolist():
        image = _ENHANCERS[which](image).enhance(_uniform(generator, low, high))
    return image


class TrainTransform:
    """Training augmentation for one view; randomness comes from ``generator``.

    Order: bicubic resize -> rotation (satellite default +-90 deg) -> random
    horizontal flip -> optional edge pad + random crop -> optional colour
    jitter -> normalised tensor.
    """

    def __init__(
        self,
        size: int,
        view: View,
        rotate_degrees: float | None = None,
        hflip: bool = True,
        pad: int = 0,
        color_jitter: float = 0.0,
    ) -> None:
        if view not in _DEFAULT_ROTATION:
            raise ValueError(f"view must be 'satellite' or 'drone', got {view!r}")
        if size <= 0 or pad < 0 or color_jitter < 0:
            raise ValueError(
                f"need size > 0, pad >= 0, color_jitter >= 0; got {size=}, {pad=}, {color_jitter=}"
            )
        degrees = _DEFAULT_ROTATION[view] if rotate_degrees is None else float(rotate_degrees)
        if degrees < 0:
            raise ValueError(f"rotate_degrees must be >= 0, got {degrees}")
        self.size = size
        self.view = view
        self.rotate_degrees = degrees
        self.hflip = hflip
        self.pad = pad
        self.color_jitter = color_jitter

    def __call__(self, image: Image.Image, generator: torch.Generator) -> torch.Tensor:
        image = resize_square(image.convert("RGB"), self.size)
        if self.rotate_degrees > 0:
            angle = _uniform(generator, -self.rotate_degrees, self.rotate_degrees)
            image = _rotate(image, angle)
        if self.hflip and _uniform(generator, 0.0, 1.0) < 0.5:
            image = image.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
        if self.pad > 0:
            image = _pad_and_crop(image, self.pad, generator)
        if self.color_jitter > 0:
            image = _color_jitter(image, self.color_jitter, generator)
        return to_normalized_tensor(image)

    def __repr__(self) -> str:
        return (
            f"TrainTransform(size={self.size}, view={self.view!r}, "
            f"rotate_degrees={self.rotate_degrees}, hflip={self.hflip}, "
            f"pad={self.pad}, color_jitter={self.color_jitter})"
        )


class EvalTransform:
    """Deterministic evaluation transform: bicubic resize + normalisation."""

    def __init__(self, size: int) -> None:
        if size <= 0:
            raise ValueError(f"size must be > 0, got {size}")
        self.size = size

    def __call__(self, image: Image.Image) -> torch.Tensor:
        return to_normalized_tensor(resize_square(image.convert("RGB"), self.size))

    def __repr__(self) -> str:
        return f"EvalTransform(size={self.size})"
