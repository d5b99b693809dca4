"""What the model looks at: each part's ASA weights over the patch grid (the paper's Figure 1(d)), the
parts' anchors and the k-means assignment, for a batch of images, and heat-map overlays of them.

`explain` runs the backbone once per batch, as `describe` does (no flip), and reads ASA's own part maps
(`model.asa.part_maps`): for `soft` ASA the attention A_k of eq. 7 normalised over the patches, for
`kmeans-hard` / `uniform` each part's membership. Grids are [B, K, h, w] with h x w the patch grid; the
overlays upsample them bilinearly to the image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont
from torch import Tensor

from model.asa import part_maps
from model.network import ASANet

# a perceptually ordered dark-to-bright ramp (anchors of an inferno-like map), interpolated linearly
RAMP = np.array(
    [
        [0, 0, 4],
        [40, 11, 84],
        [101, 21, 110],
        [159, 42, 99],
        [212, 72, 66],
        [245, 125, 21],
        [250, 193, 39],
        [252, 255, 164],
    ],
    dtype=np.float64,
)
OVERLAY_ALPHA = 0.6  # heat-map share of an overlay pixel
CAPTION_PX = 18  # the band under the panels that names each one
LEGEND_PX = 48  # the colour scale's column at the right: each part's weights, min-max scaled


@dataclass(frozen=True)
class Explanation:
    weights: Tensor  # [B, K, h, w] each part's weights over the patch grid (sum 1 per part)
    assignment: Tensor  # [B, h, w] the part of each patch
    anchors: Tensor | None  # [B, K] each part's anchor patch (row-major index), None for `uniform`
    semantic: Tensor  # [B, h, w] Q, the semantic value of each patch

    @property
    def grid(self) -> tuple[int, int]:
        return int(self.weights.shape[2]), int(self.weights.shape[3])


@torch.inference_mode()
def explain(model: ASANet, images: Tensor) -> Explanation:
    """The part maps of preprocessed images [B, 3, S, S] (eval mode, like `describe`)."""
    if model.training:
        raise RuntimeError("explain() needs eval mode: call model.eval() first")
    _, patches = model.backbone(images)
    c = model.config
    maps = part_maps(patches.float(), c.num_parts, c.strategy, c.alpha, c.beta, c.kmeans_iters)
    side = model.backbone.grid
    b, k = maps.weights.shape[:2]
    return Explanation(
        weights=maps.weights.reshape(b, k, side, side).cpu(),
        assignment=maps.assignment.reshape(b, side, side).cpu(),
        anchors=None if maps.anchors is None else maps.anchors.cpu(),
        semantic=maps.semantic.reshape(b, side, side).cpu(),
    )


def colour(values: np.ndarray) -> np.ndarray:
    """Values in [0, 1] -> RGB uint8 along `RAMP`."""
    stops = np.linspace(0, 1, len(RAMP))
    v = np.clip(values, 0, 1)
    return np.stack([np.interp(v, stops, RAMP[:, c]) for c in range(3)], axis=-1).round().astype(np.uint8)


def heatmap(grid: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A [h, w] grid min-max scaled to [0, 1] and resized bilinearly to `size` (width, height)."""
    lo, hi = float(grid.min()), float(grid.max())
    scaled = (grid - lo) / (hi - lo) if hi > lo else np.zeros_like(grid)
    resized = Image.fromarray(scaled.astype(np.float32), mode="F").resize(size, Image.Resampling.BILINEAR)
    return np.asarray(resized)


def overlay(image: Image.Image, grid: np.ndarray) -> Image.Image:
    """The image with a part's heat-map blended over it."""
    rgb = np.asarray(image.convert("RGB"), dtype=np.float64)
    heat = colour(heatmap(grid, image.size)).astype(np.float64)
    return Image.fromarray((OVERLAY_ALPHA * heat + (1 - OVERLAY_ALPHA) * rgb).round().astype(np.uint8))


def panels(
    image: Image.Image, explanation: Explanation, index: int = 0, part: int | None = None
) -> Image.Image:
    """Figure 1(d)-style: the image, then one overlay per part (or only `part`), side by side, each named
    in a caption band below (`CAPTION_PX`), and the colour scale at the right (`LEGEND_PX`)."""
    k = explanation.weights.shape[1]
    chosen = range(k) if part is None else [part]
    if part is not None and not 0 <= part < k:
        raise ValueError(f"part must be in 0..{k - 1}, got {part}")
    tiles = [image.convert("RGB")] + [overlay(image, explanation.weights[index, p].numpy()) for p in chosen]
    names = ["image"] + [f"part {p + 1} of {k}" for p in chosen]
    w, h = image.size
    sheet = Image.new("RGB", (w * len(tiles) + LEGEND_PX, h + CAPTION_PX), "white")
    draw = ImageDraw.Draw(sheet)
    font = ImageFont.load_default(size=CAPTION_PX - 6)
    for i, (tile, name) in enumerate(zip(tiles, names, strict=True)):
        sheet.paste(tile, (i * w, 0))
        draw.text((i * w + w // 2, h + CAPTION_PX // 2), name, fill="black", font=font, anchor="mm")
    _legend(sheet, draw, font, (w * len(tiles), 0, sheet.width, h))
    return sheet


def _legend(sheet: Image.Image, draw: ImageDraw.ImageDraw, font, box: tuple[int, int, int, int]) -> None:
    """The colour scale in `box`: a vertical ramp from the part's highest weight (top) to its lowest."""
    left, top, _, bottom = box
    bar = colour(np.linspace(1, 0, max(bottom - top - 2 * CAPTION_PX, 2)))[:, None, :]
    ramp = Image.fromarray(np.repeat(bar, LEGEND_PX // 3, axis=1))
    sheet.paste(ramp, (left + LEGEND_PX // 3, top + CAPTION_PX))
    centre = left + LEGEND_PX // 2
    draw.text((centre, top + CAPTION_PX // 2), "high", fill="black", font=font, anchor="mm")
    draw.text((centre, bottom - CAPTION_PX // 2), "low", fill="black", font=font, anchor="mm")
    draw.text((centre, bottom + CAPTION_PX // 2), "weight", fill="black", font=font, anchor="mm")


def as_json(explanation: Explanation, index: int = 0) -> dict:
    """One image's grids as lists (rows of the patch grid)."""
    return {
        "grid": list(explanation.grid),
        "weights": explanation.weights[index].tolist(),
        "assignment": explanation.assignment[index].tolist(),
        "anchors": None if explanation.anchors is None else explanation.anchors[index].tolist(),
        "semantic": explanation.semantic[index].tolist(),
    }
