"""Paint a city plan into the ground raster: textured materials, markings and cars, then sun shadows.

Work on the full raster is done in fixed row strips (bounded memory); each strip's noise is a window of
one world-wide noise field and its grain has its own seed, so the result does not depend on who paints.
"""

from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageChops, ImageDraw, ImageFilter

from synth import scene as S
from synth.city import CityPlan

STRIP = 512
BLUR = 1  # box-blur radius of the shadow cover, pixels
NOISE, GRAIN = 201, 202
MIX_LEVELS, FINE_LEVELS, GRAIN_LEVELS = 32, 16, 8  # quantisation of the palette lookup
VEGETATION = (S.BASE, S.GRASS, S.LAWN, S.PITCH)
# Per material: two colours mixed by low-frequency noise, and the amplitude of the fine texture.
MATERIALS = {
    S.BASE: ((112, 122, 78), (146, 134, 100), 0.22),
    S.GRASS: ((84, 122, 58), (112, 138, 68), 0.18),
    S.LAWN: ((96, 138, 66), (110, 148, 76), 0.10),
    S.DRY: ((150, 140, 98), (128, 128, 84), 0.15),
    S.PAVING: ((168, 166, 158), (186, 182, 172), 0.07),
    S.SIDEWALK: ((182, 180, 174), (196, 193, 186), 0.05),
    S.ASPHALT: ((74, 76, 80), (92, 93, 96), 0.07),
    S.PARKING: ((84, 86, 90), (102, 102, 105), 0.07),
    S.WATER: ((48, 78, 96), (60, 92, 108), 0.04),
    S.FOOTPRINT: ((70, 70, 72), (80, 80, 82), 0.05),
    S.SAND: ((200, 186, 150), (186, 172, 140), 0.06),
    S.TRACK: ((168, 82, 66), (178, 90, 72), 0.05),
    S.PITCH: ((76, 138, 66), (88, 150, 74), 0.06),
    S.GRAVEL: ((160, 152, 136), (176, 168, 150), 0.12),
    S.DIRT: ((138, 114, 84), (124, 104, 78), 0.15),
}
SHADOW_RGB = (0.58, 0.55, 0.46)  # darkening per channel in full shadow: skylight keeps shadows bluish


class Pixels:
    """World metres to raster pixel coordinates (ImageDraw puts integer coordinates on pixel centres)."""

    def __init__(self, west: float, north: float, res: float) -> None:
        self.res = res
        self.offset = np.array([west + 0.5 * res, north - 0.5 * res])
        self.scale = np.array([1 / res, -1 / res])

    def __call__(self, pts: np.ndarray) -> list[float]:
        return ((pts - self.offset) * self.scale).ravel().tolist()

    def batch(self, pts: np.ndarray) -> list[list[float]]:
        """(k, m, 2) world points -> k flat coordinate lists, in one numpy pass."""
        return ((pts - self.offset) * self.scale).reshape(len(pts), -1).tolist()

    def width(self, metres: float) -> int:
        return max(1, round(metres / self.res))


def paint_ground(plan: CityPlan, seed: int, res: float = S.TEXTURE_RES_M) -> Image.Image:
    """The RGB ground raster of ``plan`` (north up, ``res`` metres per pixel over ``plan.extent``)."""
    west, south, east, north = plan.extent
    size = (round((east - west) / res), round((north - south) / res))
    px = Pixels(west, north, res)
    image = _colourise(_material_map(plan, size, px), seed, np.array(plan.vegetation))
    _overlays(plan, image, px)
    _shade(image, _shadow_mask(plan, size, px))
    return image


def _material_map(plan: CityPlan, size: tuple[int, int], px: Pixels) -> np.ndarray:
    canvas = Image.new("L", size, S.BASE)
    draw = ImageDraw.Draw(canvas)
    for material, poly in plan.flat.areas:
        draw.polygon(px(poly), fill=material)
    for material, line, width in plan.flat.strokes:
        draw.line(px(line), fill=material, width=px.width(width), joint="curve")
    return np.asarray(canvas)


def _overlays(plan: CityPlan, image: Image.Image, px: Pixels) -> None:
    """Markings, cars and roofs, drawn in colour over the textured ground (they stay crisp).

    Roofs make the raster a true orthophoto; the renderer draws extruded buildings over them anyway.
    """
    draw = ImageDraw.Draw(image)
    for rgb, lines, width in plan.flat.lines:
        for xy in px.batch(lines):
            draw.line(xy, fill=rgb, width=px.width(width))
    for rgb, poly in plan.flat.shapes:
        draw.polygon(px(poly), fill=rgb)
    for xy, rgb in zip(px.batch(plan.flat.car_shapes), plan.flat.car_colours.tolist(), strict=True):
        draw.polygon(xy, fill=tuple(rgb))
    prisms = plan.prisms
    for p in np.argsort(prisms.z1, kind="stable"):  # lower roofs first, as seen from above
        draw.polygon(px(prisms.footprint(p)), fill=tuple(int(v) for v in prisms.roof[p]))


def shadow_offset(sun: tuple[float, float]) -> np.ndarray:
    """Ground displacement of a shadow per metre of height (away from the sun)."""
    azimuth, elevation = (math.radians(v) for v in sun)
    return -np.array([math.sin(azimuth), math.cos(azimuth)]) / math.tan(elevation)


def _shadow_mask(plan: CityPlan, size: tuple[int, int], px: Pixels) -> Image.Image:
    """0-255 shadow cover, still unblurred: each prism swept from its base to its top, tree crowns, cars."""
    canvas = Image.new("L", size, 0)
    draw = ImageDraw.Draw(canvas)
    offset = shadow_offset(plan.sun)
    prisms = plan.prisms
    part_of, following = prisms.part_of(), prisms.following()
    lo = prisms.verts + offset * prisms.z0[part_of, None]
    hi = prisms.verts + offset * prisms.z1[part_of, None]
    for p in range(len(prisms)):  # the top's shadow, then every wall's sweep
        draw.polygon(px(hi[prisms.start[p] : prisms.start[p + 1]]), fill=255)
    for xy in px.batch(np.stack([lo, lo[following], hi[following], hi], axis=1)):
        draw.polygon(xy, fill=255)
    _tree_shadows(plan, draw, offset, px)
    for xy in px.batch(plan.flat.car_bodies + offset * 1.5):
        draw.polygon(xy, fill=255)
    for p in np.flatnonzero(prisms.z0 == 0):  # roofs stay lit (shadows fall on the ground only)
        draw.polygon(px(prisms.footprint(p)), fill=0)
    return canvas


def _tree_shadows(plan: CityPlan, draw: ImageDraw.ImageDraw, offset: np.ndarray, px: Pixels) -> None:
    """A sphere's shadow is an ellipse stretched along the shadow by 1 / sin(sun elevation)."""
    trees = plan.trees
    stretch = 1 / math.sin(math.radians(plan.sun[1]))
    along = offset / max(np.linalg.norm(offset), 1e-9)
    across = np.array([-along[1], along[0]])
    t = np.linspace(0, 2 * math.pi, 12, endpoint=False)
    unit = np.cos(t)[:, None] * along * stretch + np.sin(t)[:, None] * across
    centres = trees.xy + offset * (trees.top - trees.radius)[:, None]
    for c, r in zip(centres, trees.radius, strict=True):
        draw.polygon(px(c + r * unit), fill=200)


def _noise_strip(field: Image.Image, cell: float, width: int, r0: int, r1: int) -> np.ndarray:
    """Rows r0:r1 of a smooth noise field: a bicubic window of one coarse random grid."""
    box = (1.0, 1.0 + r0 / cell, 1.0 + width / cell, 1.0 + r1 / cell)
    return np.asarray(field.resize((width, r1 - r0), Image.BICUBIC, box=box))


def _fields(seed: int, size: tuple[int, int]) -> list[tuple[Image.Image, float]]:
    cells = (160.0, 40.0, 6.0)  # pixels per grid cell: patches, mottling, fine texture
    fields = []
    for k, cell in enumerate(cells):
        rng = np.random.default_rng([seed, NOISE, k])
        grid = rng.random((int(size[1] / cell) + 4, int(size[0] / cell) + 4), dtype=np.float32)
        fields.append((Image.fromarray(grid, mode="F"), cell))
    return fields


def _palette(tint: np.ndarray) -> np.ndarray:
    """Colour of every (material, mix level, fine-texture level, grain level), as one uint8 lookup table."""
    mix = (np.arange(MIX_LEVELS) + 0.5) / MIX_LEVELS
    fine = 2 * (np.arange(FINE_LEVELS) + 0.5) / FINE_LEVELS - 1
    grain = (np.arange(GRAIN_LEVELS) - (GRAIN_LEVELS - 1) / 2) * 1.2  # ~2.4 levels rms
    table = np.zeros((max(MATERIALS) + 1, MIX_LEVELS, FINE_LEVELS, GRAIN_LEVELS, 3))
    for m, (ca, cb, amp) in MATERIALS.items():
        scale = tint if m in VEGETATION else 1.0
        a, b = np.array(ca) * scale, np.array(cb) * scale
        base = a + (b - a) * mix[:, None]
        textured = base[:, None] * (1 + amp * fine)[None, :, None]
        table[m] = textured[:, :, None] + grain[None, None, :, None]
    return np.clip(table + 0.5, 0, 255).astype(np.uint8).reshape(-1, 3)


def _colourise(materials: np.ndarray, seed: int, tint: np.ndarray) -> Image.Image:
    """Material map -> RGB through the palette table: two noise fields and grain index it per pixel."""
    palette = _palette(tint)
    height, width = materials.shape
    fields = _fields(seed, (width, height))
    out = Image.new("RGB", (width, height))  # filled strip by strip: no second full-size copy
    for strip, r0 in enumerate(range(0, height, STRIP)):
        r1 = min(r0 + STRIP, height)
        low, mottle, fine = (_noise_strip(f, c, width, r0, r1) for f, c in fields)
        mix = np.clip(0.7 * low + 0.3 * mottle, 0, 0.999) * MIX_LEVELS
        index = materials[r0:r1].astype(np.uint16) * MIX_LEVELS + mix.astype(np.uint16)
        index = index * FINE_LEVELS + (np.clip(fine, 0, 0.999) * FINE_LEVELS).astype(np.uint16)
        grain = np.random.default_rng([seed, GRAIN, strip]).integers(
            0, GRAIN_LEVELS, (r1 - r0, width), np.uint8
        )
        out.paste(Image.fromarray(palette[index * GRAIN_LEVELS + grain]), (0, r0))
    return out


def _shade(image: Image.Image, shadows: Image.Image) -> None:
    """Soften the shadow cover (a 1-pixel box blur: penumbra) and darken the shadowed ground with it, in
    place, markings and cars included (per-channel LUTs and a multiply, all in C). Row strips bound the
    memory; each blurs with a ``BLUR`` row margin, so every kept row is the whole raster's blur."""
    luts = [[round(255 * (1 - v / 255 * k)) for v in range(256)] for k in SHADOW_RGB]
    width, height = image.size
    for r0 in range(0, height, STRIP):
        r1 = min(r0 + STRIP, height)
        a, b = max(r0 - BLUR, 0), min(r1 + BLUR, height)
        soft = shadows.crop((0, a, width, b)).filter(ImageFilter.BoxBlur(BLUR))
        soft = soft.crop((0, r0 - a, width, r1 - a))
        factors = Image.merge("RGB", [soft.point(lut) for lut in luts])
        image.paste(ImageChops.multiply(image.crop((0, r0, width, r1)), factors), (0, r0))
