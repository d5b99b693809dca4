"""Satellite and drone views: warped ground plus extruded buildings and trees (painter's algorithm).

The ground is sampled at the view's size from a mip pyramid, the level chosen per pixel from the warp's
Jacobian so far ground does not shimmer; it is then blown up ``SUPERSAMPLE`` times (nearest), the buildings
and trees are drawn at that size and everything is box-reduced, which anti-aliases polygon edges only.
"""

from __future__ import annotations

import io
import math
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image, ImageChops, ImageEnhance, ImageFilter

from synth.camera import HAZE_M, Camera, Look, View
from synth.extrude import draw_objects
from synth.scene import GroundPatch

if TYPE_CHECKING:
    from synth.world import World

JPEG_QUALITY = 90
SUPERSAMPLE = 2
BLEND = 0.25  # half-width, in pyramid levels, of the soft switch between two levels
NOISE_TILE, NOISE_SIGMA, NOISE_SEED = 1024, 32.0, 302


# --------------------------------------------------------------------------- rendering


def render_view(
    world: World, patch: GroundPatch, view: View, mask: bool = False
) -> Image.Image | tuple[Image.Image, np.ndarray]:
    """Render ``view``; with ``mask`` also return the boolean (size, size) map of visible building pixels."""
    camera = view.camera
    ground = _ground_ortho(patch, camera) if camera.ortho else _ground_perspective(patch, camera, view.look)
    big = camera.scaled(SUPERSAMPLE)
    image = ground.resize((big.size, big.size), Image.NEAREST)
    cover = Image.new("L", image.size, 0) if mask else None
    draw_objects(world, big, view.look, image, cover)
    image = _photometric(image.reduce(SUPERSAMPLE), view.look)
    if cover is None:
        return image
    return image, np.asarray(cover.reduce(SUPERSAMPLE)) >= 128


def _ground_ortho(patch: GroundPatch, camera: Camera) -> Image.Image:
    """Antialiased crop of the finest level (resize with a source box is a filtered resample)."""
    g = 1 / camera.P[0, 0]
    west, top = -camera.P[0, 3] * g, camera.P[1, 3] * g
    c0, r0 = (west - patch.west) / patch.res, (patch.north - top) / patch.res
    span = camera.size * g / patch.res
    base = patch.levels[0]
    if c0 < 0 or r0 < 0 or c0 + span > base.size[0] or r0 + span > base.size[1]:
        return _ground_perspective(patch, camera, Look())
    return base.resize((camera.size, camera.size), Image.BILINEAR, box=(c0, r0, c0 + span, r0 + span))


def _texel_matrix(patch: GroundPatch, level: int) -> np.ndarray:
    r = patch.res * 2**level
    return np.array([[1 / r, 0, -patch.west / r], [0, -1 / r, patch.north / r], [0, 0, 1.0]])


def _ground_perspective(patch: GroundPatch, camera: Camera, look: Look) -> Image.Image:
    """Ground plane warped by the camera homography from the pyramid, hazed with distance.

    Each row uses the level of its most minified pixel (so nothing aliases) rounded to the nearest, with a
    soft switch over +-BLEND levels between neighbours; a level is warped only for the rows that use it.
    """
    n = camera.size
    to_ground = np.linalg.inv(camera.P[:, [0, 1, 3]])
    level, distance = _level_and_distance(patch, camera, to_ground)
    rows = np.interp(np.arange(n) + 0.5, np.linspace(0, n, len(level)), level.max(axis=1))
    top = len(patch.levels) - 1
    first = int(np.clip(math.floor(rows.min() + 0.5 + BLEND), 0, top))
    last = int(np.clip(math.floor(rows.max() + 0.5 + BLEND), 0, top))
    image = Image.new("RGB", (n, n), patch.fill)
    for k in range(first, last + 1):
        weight = np.clip((rows - (k - 0.5 - BLEND)) / (2 * BLEND), 0, 1) if k > first else np.ones(n)
        used = np.flatnonzero((weight > 0) & ((rows < k + 0.5 + BLEND) | (k == top)))
        if not len(used):
            continue
        y0, y1 = int(used[0]), int(used[-1]) + 1
        M = _texel_matrix(patch, k) @ to_ground @ np.array([[1.0, 0, 0], [0, 1, y0], [0, 0, 1]])
        coeffs = tuple((M / M[2, 2]).ravel()[:8])
        band = patch.levels[k].transform(
            (n, y1 - y0), Image.PERSPECTIVE, coeffs, Image.BILINEAR, fillcolor=patch.fill
        )
        mask = Image.fromarray((weight[y0:y1, None] * 255 + 0.5).astype(np.uint8)).resize((n, y1 - y0))
        image.paste(band, (0, y0), mask)
    if look.haze > 0 and not camera.ortho:
        fog = _upsampled(look.haze * (1 - np.exp(-distance / HAZE_M)), n).convert("L")
        image.paste(Image.new("RGB", (n, n), look.haze_rgb), (0, 0), fog)
    return image


def _level_and_distance(
    patch: GroundPatch, camera: Camera, to_ground: np.ndarray, grid: int = 33
) -> tuple[np.ndarray, np.ndarray]:
    """Mip level (log2 of texels per pixel) and camera distance of the ground seen, on a coarse grid."""
    n = camera.size
    u, v = np.meshgrid(np.linspace(0, n, grid), np.linspace(0, n, grid))
    M = _texel_matrix(patch, 0) @ to_ground
    p = np.stack([u, v, np.ones_like(u)], axis=-1)
    X, Y, W = (p @ M[r] for r in range(3))
    W = np.where(np.abs(W) < 1e-12, 1e-12, W)
    du = np.hypot(M[0, 0] * W - X * M[2, 0], M[1, 0] * W - Y * M[2, 0]) / W**2
    dv = np.hypot(M[0, 1] * W - X * M[2, 1], M[1, 1] * W - Y * M[2, 1]) / W**2
    level = np.clip(np.log2(np.maximum(np.maximum(du, dv), 1e-6)), 0, len(patch.levels) - 1)
    if camera.ortho:
        return level, np.zeros_like(level)
    g = p @ to_ground.T
    ground = g[..., :2] / g[..., 2:3]
    C = camera.position
    distance = np.sqrt(((ground - C[:2]) ** 2).sum(-1) + C[2] ** 2)
    behind = g[..., 2] <= 0  # the inverse homography's w is 1 / depth
    return level, np.where(behind, 1e5, distance)


def _upsampled(values: np.ndarray, n: int) -> Image.Image:
    """A coarse 0-1 grid sampled at the grid nodes, stretched bilinearly to an n x n 'F' image (0-255)."""
    small = Image.fromarray((np.clip(values, 0, 1) * 255).astype(np.float32), mode="F")
    g = values.shape[0] - 1  # node j sits at source pixel centre j + 0.5
    return small.resize((n, n), Image.BILINEAR, box=(0.5, 0.5, g + 0.5, g + 0.5))


# --------------------------------------------------------------------------- photometry


@lru_cache(maxsize=64)
def _falloff(size: int, percent: int) -> Image.Image:
    """RGB vignetting multiplier (255 = none) losing ``percent`` % of the light in the corners."""
    c = (np.arange(size, dtype=np.float32) + 0.5) / size - 0.5
    gain = 1 - percent / 100 * 2 * (c[None, :] ** 2 + c[:, None] ** 2)
    return Image.merge("RGB", [Image.fromarray((255 * gain + 0.5).astype(np.uint8))] * 3)


@lru_cache(maxsize=1)
def _noise_tile() -> Image.Image:
    """Fixed Gaussian noise (sigma 32 around 128); views add seeded crops of it, scaled by a LUT."""
    rng = np.random.default_rng([NOISE_SEED])
    noise = rng.normal(128, NOISE_SIGMA, (NOISE_TILE, NOISE_TILE, 3))
    return Image.fromarray(np.clip(noise + 0.5, 0, 255).astype(np.uint8))


def _sensor_noise(size: int, look: Look) -> Image.Image:
    tile = _noise_tile()
    if size > NOISE_TILE:
        tile = tile.resize((size, size), Image.NEAREST)
    x, y = np.random.default_rng(list(look.seed)).integers(0, tile.size[0] - size + 1, 2)
    gain = 255 * look.noise / NOISE_SIGMA
    lut = [min(255, max(0, round(128 + (v - 128) * gain))) for v in range(256)] * 3
    return tile.crop((int(x), int(y), int(x) + size, int(y) + size)).point(lut)


def _photometric(image: Image.Image, look: Look) -> Image.Image:
    """Optics blur, saturation, exposure / white balance / gamma (one LUT), vignetting, sensor noise."""
    if look.blur > 0.05:
        image = image.filter(ImageFilter.BoxBlur(look.blur))  # cheaper than Gaussian, alike at < 1 px
    if look.saturation != 1.0:
        image = ImageEnhance.Color(image).enhance(look.saturation)
    ramp = np.arange(256, dtype=np.float64) / 255
    lut = []
    for balance in (1 + look.warmth, 1.0, 1 - look.warmth):
        lut += (np.clip(ramp * look.gain * balance, 0, 1) ** look.gamma * 255 + 0.5).astype(int).tolist()
    image = image.point(lut)
    size = image.size[0]
    if round(look.vignette * 100) > 0:  # whole percents, so the few masks are cached
        image = ImageChops.multiply(image, _falloff(size, round(look.vignette * 100)))
    if look.noise > 0:
        image = ImageChops.add(image, _sensor_noise(size, look), 1.0, -128)
    return image


def jpeg_bytes(image: Image.Image) -> bytes:
    """A rendered view as the JPEG file every image of a set is written as."""
    buffer = io.BytesIO()
    image.save(buffer, "JPEG", quality=JPEG_QUALITY)
    return buffer.getvalue()
