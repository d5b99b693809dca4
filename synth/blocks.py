"""Street blocks and what their generators draw with: block geometry, footprint shapes, the city draft
and the placement helpers.

A :class:`CityDraft` collects the whole city in world metres. Block generators (``block_kinds``) take one
:class:`BlockContext` (the block's random stream, its geometry, the draft and the boxes already taken), work
in block-local metres (x along the block's long side after ``BlockContext.lengthwise``), and the context
writes world-coordinate geometry into the draft.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from synth import scene as S
from synth.scene import RGB, Flat, PrismBuilder

Box = tuple[float, float, float, float]  # x0, y0, x1, y1 in block-local metres
TreeRow = tuple[float, float, float, float, RGB]  # x, y, crown radius, top, colour
CarRow = tuple[float, float, float, float, bool, int]  # x, y, heading, length, truck, colour index
WHITE, YELLOW = (235, 235, 230), (230, 190, 60)
FLAT_ROOFS = (
    (165, 165, 160), (200, 198, 190), (120, 120, 118), (90, 92, 96), (175, 160, 135),
    (222, 222, 215), (110, 122, 136), (98, 120, 80), (150, 110, 90), (185, 185, 195),
)  # fmt: skip
PITCHED_ROOFS = ((170, 86, 60), (122, 82, 62), (78, 78, 84), (150, 62, 52), (104, 60, 50), (60, 64, 72))
WALLS = (
    (212, 196, 170), (226, 223, 216), (172, 170, 168), (160, 92, 72), (104, 122, 142), (200, 176, 136),
)  # fmt: skip
CARS = (
    (230, 230, 228), (190, 192, 196), (120, 122, 126), (30, 30, 34), (40, 60, 110), (160, 30, 30),
    (200, 200, 205), (70, 90, 70), (215, 215, 210),
)  # fmt: skip


@dataclass(frozen=True)
class Block:
    """A street block: ``centre`` and unit axes in world metres, inner half sizes ``a`` x ``b``."""

    centre: np.ndarray
    ex: np.ndarray
    ey: np.ndarray
    a: float
    b: float
    quad: np.ndarray

    def world(self, local: np.ndarray) -> np.ndarray:
        local = np.asarray(local, dtype=np.float64)
        return self.centre + local[..., :1] * self.ex + local[..., 1:2] * self.ey

    def turned(self) -> Block:
        """The same block with its axes turned 90° (so generators can assume x is the long side)."""
        return Block(self.centre, self.ey, -self.ex, self.b, self.a, self.quad)

    @property
    def heading(self) -> float:
        """Direction of the block's x axis (radians counter-clockwise from east)."""
        return math.atan2(self.ex[1], self.ex[0])


# --------------------------------------------------------------------------- shapes (local metres)


def rect(cx: float, cy: float, w: float, h: float, angle: float = 0.0) -> np.ndarray:
    """Counter-clockwise w x h rectangle centred on (cx, cy), turned by ``angle`` radians."""
    pts = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2
    return rotate(pts, angle) + np.array([cx, cy])


def rotate(pts: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return pts @ np.array([[c, s], [-s, c]])


def ellipse(
    cx: float, cy: float, rx: float, ry: float, n: int = 20, wobble: np.ndarray | None = None
) -> np.ndarray:
    t = np.linspace(0, 2 * math.pi, n, endpoint=False)
    r = 1.0 if wobble is None else wobble
    return np.stack([cx + rx * r * np.cos(t), cy + ry * r * np.sin(t)], axis=1)


def _l_shape(w: float, h: float, cw: float, ch: float, flip_x: bool, flip_y: bool) -> np.ndarray:
    x, y = w / 2, h / 2
    pts = np.array([[-x, -y], [x, -y], [x, y - ch], [x - cw, y - ch], [x - cw, y], [-x, y]])
    pts = pts * (-1.0 if flip_x else 1.0, -1.0 if flip_y else 1.0)
    return pts[::-1] if flip_x != flip_y else pts  # one mirror reverses the winding


def _courtyard(w: float, h: float, t: float, open_north: bool) -> list[np.ndarray]:
    """Wings around a court; T-junction vertices split shared edges so internal walls can be found."""
    x, y = w / 2, h / 2
    south = [[-x, -y], [x, -y], [x, -y + t], [x - t, -y + t], [-x + t, -y + t], [-x, -y + t]]
    top = y if open_north else y - t
    west = [[-x, -y + t], [-x + t, -y + t], [-x + t, top], [-x, top]]
    east = [[x - t, -y + t], [x, -y + t], [x, top], [x - t, top]]
    wings = [south, west, east]
    if not open_north:
        wings.append([[-x, y - t], [-x + t, y - t], [x - t, y - t], [x, y - t], [x, y], [-x, y]])
    return [np.array(p, dtype=np.float64) for p in wings]


def footprint(rng: np.random.Generator, w: float, h: float, style: str) -> list[np.ndarray]:
    """Parts of a building of outer size w x h centred on 0 (unrotated)."""
    if style == "L":
        cw, ch = w * rng.uniform(0.35, 0.6), h * rng.uniform(0.35, 0.6)
        return [_l_shape(w, h, cw, ch, bool(rng.integers(2)), bool(rng.integers(2)))]
    if style in ("court", "U") and min(w, h) > 24:
        t = span(rng, 8.0, min(14.0, min(w, h) / 3))
        wings = _courtyard(w, h, t, style == "U")
        return [rotate(p, math.pi) for p in wings] if rng.integers(2) else wings  # U opening north or south
    return [rect(0, 0, w, h)]


def fit_turned(w: float, h: float, angle: float, box_w: float, box_h: float) -> float:
    """Scale (<= 1) that makes a w x h rectangle turned by ``angle`` fit a box_w x box_h box."""
    c, s = abs(math.cos(angle)), abs(math.sin(angle))
    return min(1.0, box_w / (w * c + h * s), box_h / (w * s + h * c))


# --------------------------------------------------------------------------- what generators write into


class CityDraft:
    """The city's contents while it is generated, in world metres: building parts, flat things to paint,
    tree crowns and cars. One draft collects every block and every road of a world."""

    def __init__(self, vegetation: np.ndarray) -> None:
        self.prisms = PrismBuilder()
        self.flat = Flat()
        self.trees: list[TreeRow] = []
        self.cars: list[CarRow] = []
        self.vegetation = vegetation

    def car(self, rng: np.random.Generator, xy: np.ndarray, heading: float, truck: bool = False) -> None:
        """A car (or truck) seen from above, in world coordinates; built in one batch by ``pack_cars``."""
        length = rng.uniform(9, 13) if truck else rng.uniform(4.1, 4.8)
        self.cars.append((float(xy[0]), float(xy[1]), heading, length, truck, int(rng.integers(len(CARS)))))

    def pack_cars(self) -> None:
        """Car outlines as arrays, each car's pieces in drawing order: body, glass, roof (truck: cab)."""
        if not self.cars:
            return
        x, y, heading, length, truck, colour = (np.array(c) for c in zip(*self.cars, strict=True))
        width = np.where(truck, 2.5, 1.85)
        one = np.ones_like(length)
        body = np.array(CARS, np.uint8)[colour]
        # (centre offset along the car, length, width, colour) of each piece
        pieces = [
            (0 * one, length, width, body),
            (
                np.where(truck, 0.4 * length, 0.1),
                np.where(truck, 0.18 * length, 2.4),
                np.where(truck, 0.95 * width, 1.55),
                np.where(truck[:, None], 200, np.array([45, 50, 58])).astype(np.uint8),
            ),
            (-0.05 * one, 1.3 * one, 1.45 * one, body),
        ]
        c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
        unit = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) / 2
        polys = []
        for along, size_l, size_w, _ in pieces:
            lx, ly = along[:, None] + unit[:, 0] * size_l[:, None], unit[:, 1] * size_w[:, None]
            polys.append(np.stack([x[:, None] + lx * c - ly * s, y[:, None] + lx * s + ly * c], axis=-1))
        keep = np.concatenate([one > 0, one > 0, ~truck])  # trucks have no glass-and-roof piece
        position = np.concatenate([np.arange(len(x)) * 3 + k for k in range(3)])[keep]
        order = np.argsort(position, kind="stable")
        self.flat.car_shapes = np.concatenate(polys)[keep][order]
        self.flat.car_colours = np.concatenate([p[3] for p in pieces])[keep][order]
        self.flat.car_bodies = polys[0]

    def tree(self, rng: np.random.Generator, xy: np.ndarray, scale: float = 1.0) -> None:
        radius = rng.uniform(1.8, 4.5) * scale
        top = radius * 2 + rng.uniform(2.0, 7.0) * scale
        base = np.array([62, 98, 48]) * self.vegetation * rng.uniform(0.8, 1.15, 3)
        self.trees.append((float(xy[0]), float(xy[1]), radius, top, tuple(np.clip(base, 0, 255).astype(int))))

    def building(
        self,
        rng: np.random.Generator,
        parts: list[np.ndarray],
        storeys: int,
        pitched: bool = False,
        units: bool = True,
    ) -> tuple[int, float]:
        """Add a building from world-coordinate parts; returns (group, roof height)."""
        palette = PITCHED_ROOFS if pitched else FLAT_ROOFS
        roof = jitter(rng, palette[int(rng.integers(len(palette)))])
        wall = jitter(rng, WALLS[int(rng.integers(len(WALLS)))])
        height = storeys * S.STOREY_M + (0.0 if pitched else 0.6)
        for p in parts:
            self.flat.areas.append((S.FOOTPRINT, p))
        group = self.prisms.add_building(parts, height, roof, wall, ridge=pitched and len(parts) == 1)
        if units and not pitched:
            self._roof_units(rng, parts[0], group, height)
        return group, height

    def _roof_units(self, rng: np.random.Generator, poly: np.ndarray, group: int, height: float) -> None:
        lo, hi = poly.min(axis=0), poly.max(axis=0)
        size = hi - lo
        if size.min() < 14:
            return
        for _ in range(int(rng.integers(0, 4))):
            c = lo + rng.uniform(0.25, 0.75, 2) * size
            box = rect(c[0], c[1], rng.uniform(2.0, 5.0), rng.uniform(2.0, 4.0))
            if S.point_in_polygon(box, poly).all():
                grey = int(rng.integers(150, 215))
                colour = (grey, grey, grey - 5)
                self.prisms.add_part(box, group, height, height + rng.uniform(1.0, 2.8), colour, colour)


def span(rng: np.random.Generator, low: float, high: float) -> float:
    """Uniform in [low, high], or ``low`` when a small block leaves no room (high < low)."""
    return float(rng.uniform(low, max(low, high)))


def jitter(rng: np.random.Generator, rgb: RGB) -> RGB:
    return tuple(int(v) for v in np.clip(np.asarray(rgb) + rng.integers(-10, 11, 3), 0, 255))


class Occupancy:
    """Axis-aligned boxes taken in block-local coordinates (rejection sampling of placements)."""

    def __init__(self) -> None:
        self.boxes: list[Box] = []

    def free(self, box: Box, pad: float = 2.0) -> bool:
        x0, y0, x1, y1 = box
        return all(
            x0 >= b[2] + pad or x1 <= b[0] - pad or y0 >= b[3] + pad or y1 <= b[1] - pad for b in self.boxes
        )

    def take(self, box: Box) -> None:
        self.boxes.append(box)

    def free_points(self, pts: np.ndarray, pad: float) -> np.ndarray:
        ok = np.ones(len(pts), bool)
        for x0, y0, x1, y1 in self.boxes:
            ok &= ~(
                (pts[:, 0] > x0 - pad)
                & (pts[:, 0] < x1 + pad)
                & (pts[:, 1] > y0 - pad)
                & (pts[:, 1] < y1 + pad)
            )
        return ok


@dataclass(frozen=True)
class BlockContext:
    """One street block being filled: everything a block generator works with, passed as one argument.

    ``rng`` is the block's own random stream (seeded by the world seed and the block's grid cell, so a
    block's contents do not depend on the order blocks are filled in); ``block`` is its geometry, whose
    block-local metres the drawing methods below turn into world metres; ``draft`` is the world-wide
    :class:`CityDraft` everything is written into; ``occupied`` holds the block-local boxes already taken
    (a :meth:`lengthwise` context shares it).
    """

    rng: np.random.Generator
    block: Block
    draft: CityDraft
    occupied: Occupancy

    def lengthwise(self) -> BlockContext:
        """The same context with the block turned, when needed, so that x runs along its long side."""
        return dataclasses.replace(self, block=self.block.turned()) if self.block.b > self.block.a else self

    def area(self, material: int, local: np.ndarray) -> None:
        self.draft.flat.areas.append((material, self.block.world(local)))

    def stroke(self, material: int, local: np.ndarray, width: float) -> None:
        self.draft.flat.strokes.append((material, self.block.world(local), width))

    def line(self, rgb: RGB, local: np.ndarray, width: float) -> None:
        """One polyline (m, 2) or a batch of k polylines (k, m, 2) of the same colour and width."""
        local = np.asarray(local, dtype=np.float64)
        batch = local if local.ndim == 3 else local[None]
        self.draft.flat.lines.append((rgb, self.block.world(batch), width))

    def shape(self, rgb: RGB, local: np.ndarray) -> None:
        self.draft.flat.shapes.append((rgb, self.block.world(local)))

    def tree(self, local: np.ndarray, scale: float = 1.0) -> None:
        self.draft.tree(self.rng, self.block.world(local), scale)

    def car(self, local: np.ndarray, heading: float, truck: bool = False) -> None:
        self.draft.car(self.rng, self.block.world(local), heading, truck)

    def building(
        self, parts: list[np.ndarray], storeys: int, pitched: bool = False, units: bool = True
    ) -> tuple[int, float]:
        """Add a building from block-local parts; returns (group, roof height)."""
        world_parts = [self.block.world(p) for p in parts]
        return self.draft.building(self.rng, world_parts, storeys, pitched=pitched, units=units)

    def add_part(self, local: np.ndarray, group: int, z0: float, z1: float, roof: RGB, wall: RGB) -> None:
        """A box standing on a building of ``group`` at ``z0`` (a tower on its podium)."""
        self.draft.prisms.add_part(self.block.world(local), group, z0, z1, roof, wall)


# --------------------------------------------------------------------------- placement


def scatter_trees(ctx: BlockContext, count: int, region: Box | None = None, scale: float = 1.0) -> None:
    """Up to ``count`` trees at free random points of ``region`` (x0, y0, x1, y1; default the block)."""
    blk, rng = ctx.block, ctx.rng
    x0, y0, x1, y1 = region or (-blk.a + 2, -blk.b + 2, blk.a - 2, blk.b - 2)
    if count <= 0 or x1 <= x0 or y1 <= y0:
        return
    pts = np.stack([rng.uniform(x0, x1, count), rng.uniform(y0, y1, count)], axis=1)
    for p in pts[ctx.occupied.free_points(pts, 3.0)]:
        ctx.tree(p, scale)


def bbox(poly: np.ndarray) -> Box:
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def place_building(
    ctx: BlockContext,
    centre: tuple[float, float],
    size: tuple[float, float],
    storeys: int,
    style: str = "rect",
    angle: float = 0.0,
    pitched: bool = False,
) -> bool:
    """Add a building at a block-local spot if that spot is free; ``False`` when it is not."""
    blk = ctx.block
    parts = [rotate(p, angle) + centre for p in footprint(ctx.rng, size[0], size[1], style)]
    box = bbox(np.concatenate(parts))
    inside = box[0] > -blk.a and box[1] > -blk.b and box[2] < blk.a and box[3] < blk.b
    if not (inside and ctx.occupied.free(box)):
        return False
    ctx.occupied.take(box)
    ctx.building(parts, storeys, pitched=pitched)
    return True
