"""Image transforms for University-1652 training and evaluation.

Every random choice of a training transform is drawn from an explicit
``torch.Generator`` passed per call, so an augmentation depends only on the
seed of the sample, never on which DataLoader worker computes it or on the
global Python/NumPy/torch RNG state.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

import numpy as np
import torch
from PIL import Image, ImageEnhance, ImageFilter
from pydantic import BaseModel, ConfigDict, Field

from model.images import model_input, normalized_chw, resize_square

if TYPE_CHECKING:
    from model.config import ModelConfig

Triple = tuple[float, float, float]
# The default input normalisation (a model records its own: ModelConfig.mean / std).
IMAGENET_MEAN: Triple = (0.485, 0.456, 0.406)
IMAGENET_STD: Triple = (0.229, 0.224, 0.225)

View = Literal["satellite", "drone"]

# Satellite tiles are north-up but the drone circles the building, so only the
# satellite branch gets large rotations by default (as in the paper).
_DEFAULT_ROTATION: dict[str, float] = {"satellite": 90.0, "drone": 0.0}
_ENHANCERS = (ImageEnhance.Brightness, ImageEnhance.Contrast, ImageEnhance.Color)


def to_normalized_tensor(
    image: Image.Image, mean: Triple = IMAGENET_MEAN, std: Triple = IMAGENET_STD
) -> torch.Tensor:
    """Convert to a float32 CHW tensor in [0, 1], then normalise per channel (default: ImageNet's)."""
    if image.mode != "RGB":
        image = image.convert("RGB")
    return torch.from_numpy(normalized_chw(image, mean, std))


class Augment(BaseModel):
    """Opt-in augmentations for the viewpoint gap (`data.augment`); every default is off (today's
    transforms, draw for draw). Each option is a strength (0 or crop_scale 1: off) and the probability that
    a sample gets it; all apply to both views except `drone_rotation`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    drone_rotation: float = Field(0.0, ge=0, le=180, description="drone views: rotation uniform in +-degrees")
    crop_scale: float = Field(1.0, gt=0, le=1, description="random resized crop: least area fraction kept")
    crop_p: float = Field(0.5, ge=0, le=1)
    perspective: float = Field(0.0, ge=0, lt=1, description="corner shift, fraction of the half side")
    perspective_p: float = Field(0.5, ge=0, le=1)
    blur_sigma: float = Field(0.0, ge=0, description="Gaussian blur: largest radius, pixels at img_size")
    blur_p: float = Field(0.5, ge=0, le=1)
    haze: float = Field(0.0, ge=0, le=1, description="blend towards a light grey airlight: largest weight")
    haze_p: float = Field(0.5, ge=0, le=1)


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


def _happens(generator: torch.Generator, strength_on: bool, probability: float) -> bool:
    # No draw at all for an option that is off, so turning options on never changes the others' draws
    # and the defaults reproduce today's transforms exactly.
    return strength_on and probability > 0 and _uniform(generator, 0.0, 1.0) < probability


def _resized_crop(image: Image.Image, min_scale: float, generator: torch.Generator) -> Image.Image:
    """A random window of area fraction in [min_scale, 1] and aspect ratio in [3/4, 4/3], resized back."""
    w, h = image.size
    area = _uniform(generator, min_scale, 1.0) * w * h
    ratio = float(np.exp(_uniform(generator, np.log(3 / 4), np.log(4 / 3))))
    cw, ch = min(w, round((area * ratio) ** 0.5)), min(h, round((area / ratio) ** 0.5))
    left, top = _randint(generator, w - cw + 1), _randint(generator, h - ch + 1)
    return image.resize((w, h), Image.Resampling.BICUBIC, box=(left, top, left + cw, top + ch))


def _perspective(image: Image.Image, strength: float, generator: torch.Generator) -> Image.Image:
    """Move each corner inwards by up to `strength` x half the side (torchvision's RandomPerspective rule)
    and warp the image onto the new quadrilateral, black outside."""
    w, h = image.size
    dx, dy = strength * w / 2, strength * h / 2
    corners = [(0, 0), (w, 0), (w, h), (0, h)]
    signs = [(1, 1), (-1, 1), (-1, -1), (1, -1)]  # inwards
    moved = [(x + sx * _uniform(generator, 0, dx), y + sy * _uniform(generator, 0, dy))
             for (x, y), (sx, sy) in zip(corners, signs, strict=True)]  # fmt: skip
    # PIL maps output pixels to input pixels: solve the homography taking `moved` to `corners`.
    rows = []
    for (x, y), (u, v) in zip(moved, corners, strict=True):
        rows.append([x, y, 1, 0, 0, 0, -u * x, -u * y])
        rows.append([0, 0, 0, x, y, 1, -v * x, -v * y])
    coeffs = np.linalg.solve(np.array(rows, dtype=np.float64), np.array(corners, dtype=np.float64).ravel())
    return image.transform((w, h), Image.Transform.PERSPECTIVE, tuple(coeffs), Image.Resampling.BILINEAR)


def _haze(image: Image.Image, strength: float, generator: torch.Generator) -> Image.Image:
    """Blend towards a uniform light grey airlight (the atmospheric scattering model at constant depth)."""
    weight = _uniform(generator, 0.0, strength)
    grey = round(255 * _uniform(generator, 0.75, 0.95))
    return Image.blend(image, Image.new("RGB", image.size, (grey, grey, grey)), weight)


def _viewpoint(image: Image.Image, augment: Augment, generator: torch.Generator) -> Image.Image:
    if _happens(generator, augment.crop_scale < 1, augment.crop_p):
        image = _resized_crop(image, augment.crop_scale, generator)
    if _happens(generator, augment.perspective > 0, augment.perspective_p):
        image = _perspective(image, augment.perspective, generator)
    return image


def _atmosphere(image: Image.Image, augment: Augment, generator: torch.Generator) -> Image.Image:
    if _happens(generator, augment.blur_sigma > 0, augment.blur_p):
        image = image.filter(ImageFilter.GaussianBlur(_uniform(generator, 0.1, augment.blur_sigma)))
    if _happens(generator, augment.haze > 0, augment.haze_p):
        image = _haze(image, augment.haze, generator)
    return image


class TrainTransform:
    """Training augmentation for one view; randomness comes from ``generator``.

    Order: bicubic resize -> rotation (satellite default +-90 deg; drone views
    `augment.drone_rotation`) -> optional random resized crop, perspective ->
    random horizontal flip -> optional edge pad + random crop -> optional colour
    jitter -> optional blur, haze -> normalised tensor (the model's mean / std).
    """

    def __init__(
        self,
        size: int,
        view: View,
        rotate_degrees: float | None = None,
        hflip: bool = True,
        pad: int = 0,
        color_jitter: float = 0.0,
        mean: Triple = IMAGENET_MEAN,
        std: Triple = IMAGENET_STD,
        augment: Augment | None = None,
    ) -> None:
        if view not in _DEFAULT_ROTATION:
            raise ValueError(f"view must be 'satellite' or 'drone', got {view!r}")
        if size <= 0 or pad < 0 or color_jitter < 0:
            raise ValueError(
                f"need size > 0, pad >= 0, color_jitter >= 0; got {size=}, {pad=}, {color_jitter=}"
            )
        self.augment = augment or Augment()
        if rotate_degrees is None and view == "drone" and self.augment.drone_rotation:
            rotate_degrees = self.augment.drone_rotation
        degrees = _DEFAULT_ROTATION[view] if rotate_degrees is None else float(rotate_degrees)
        if degrees < 0:
            raise ValueError(f"rotate_degrees must be >= 0, got {degrees}")
        self.size = size
        self.view = view
        self.rotate_degrees = degrees
        self.hflip = hflip
        self.pad = pad
        self.color_jitter = color_jitter
        self.mean, self.std = mean, std

    def __call__(self, image: Image.Image, generator: torch.Generator) -> torch.Tensor:
        image = resize_square(image.convert("RGB"), self.size)
        if self.rotate_degrees > 0:
            angle = _uniform(generator, -self.rotate_degrees, self.rotate_degrees)
            image = _rotate(image, angle)
        image = _viewpoint(image, self.augment, generator)
        if self.hflip and _uniform(generator, 0.0, 1.0) < 0.5:
            image = image.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
        if self.pad > 0:
            image = _pad_and_crop(image, self.pad, generator)
        if self.color_jitter > 0:
            image = _color_jitter(image, self.color_jitter, generator)
        image = _atmosphere(image, self.augment, generator)
        return to_normalized_tensor(image, self.mean, self.std)

    def __repr__(self) -> str:
        return (
            f"TrainTransform(size={self.size}, view={self.view!r}, "
            f"rotate_degrees={self.rotate_degrees}, hflip={self.hflip}, "
            f"pad={self.pad}, color_jitter={self.color_jitter}, mean={self.mean}, std={self.std}, "
            f"augment={self.augment!r})"
        )


class EvalTransform:
    """Deterministic evaluation transform: the model's input preprocessing (resize + normalisation)."""

    def __init__(self, size: int, mean: Triple = IMAGENET_MEAN, std: Triple = IMAGENET_STD) -> None:
        if size <= 0:
            raise ValueError(f"size must be > 0, got {size}")
        self.size = size
        self.mean, self.std = mean, std

    @classmethod
    def for_model(cls, config: ModelConfig) -> EvalTransform:
        """The preprocessing a model was trained with, as its config records it."""
        return cls(config.img_size, config.mean, config.std)

    def __call__(self, image: Image.Image) -> torch.Tensor:
        return torch.from_numpy(model_input(image, self.size, self.mean, self.std))

    def __repr__(self) -> str:
        return f"EvalTransform(size={self.size}, mean={self.mean}, std={self.std})"
