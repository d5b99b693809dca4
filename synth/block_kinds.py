"""What fills each kind of street block: houses, perimeter blocks, towers, industry, parks, parking lots,
sports grounds, and the campus around a location's target building.

Every generator takes one :class:`~synth.blocks.BlockContext` and works in block-local metres; ``KINDS``
weighs the ordinary ones for ``city``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from synth import scene as S
from synth.blocks import (
    FLAT_ROOFS,
    WALLS,
    WHITE,
    BlockContext,
    Box,
    bbox,
    ellipse,
    fit_turned,
    footprint,
    jitter,
    place_building,
    rect,
    rotate,
    scatter_trees,
    span,
)


def parking_lot(ctx: BlockContext, box: Box, fill: float) -> None:
    """Asphalt with rows of 2.6 x 5 m stalls along x, stripes, and cars in a ``fill`` share of them."""
    rng = ctx.rng
    x0, y0, x1, y1 = box
    ctx.area(S.PARKING, rect((x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0))
    turn = ctx.block.heading
    y = y0 + 0.5
    facing = 1.0
    while y + 5.0 <= y1 - 0.5:
        xs = np.arange(x0 + 1.0, x1 - 1.0, 2.6)
        stripes = np.stack(
            [np.stack([xs, np.full_like(xs, y)], 1), np.stack([xs, np.full_like(xs, y + 5)], 1)], 1
        )
        ctx.line(WHITE, stripes, 0.15)
        for x in xs[:-1]:
            if rng.random() < fill:
                centre = np.array([x + 1.3, y + 2.5 + rng.uniform(-0.2, 0.2)])
                ctx.car(centre, turn + math.pi / 2 + rng.uniform(-0.05, 0.05))
        y += 5.0 + (6.5 if facing > 0 else 0.3)
        facing = -facing


def houses(ctx: BlockContext) -> None:
    """Two rows of detached houses facing the long streets, with drives, pools and garden trees."""
    ctx = ctx.lengthwise()
    blk, rng = ctx.block, ctx.rng
    ctx.area(S.LAWN, rect(0, 0, 2 * blk.a, 2 * blk.b))
    for side in (-1.0, 1.0):
        x = -blk.a
        while x < blk.a - 10:
            width = min(rng.uniform(14, 22), blk.a - x)
            if width >= 10:
                _house(ctx, x, x + width, side)
            x += width
    scatter_trees(ctx, int(rng.integers(6, 24)))


def _house(ctx: BlockContext, x0: float, x1: float, side: float) -> None:
    blk, rng = ctx.block, ctx.rng
    w = span(rng, 8, min(14, x1 - x0 - 3))
    d = span(rng, 8, min(13, blk.b - 12))
    setback = rng.uniform(3, 7)
    cx = (x0 + x1) / 2 + rng.uniform(-1, 1)
    cy = side * (blk.b - setback - d / 2)
    style = "L" if rng.random() < 0.25 else "rect"
    storeys = int(rng.choice([1, 2, 3], p=[0.5, 0.35, 0.15]))
    place_building(ctx, (cx, cy), (w, d), storeys, style, pitched=style == "rect")
    drive_x = cx + (w / 2 + 2.0) * (1 if rng.random() < 0.5 else -1)
    if x0 + 1.5 < drive_x < x1 - 1.5:
        ctx.area(S.PAVING, rect(drive_x, side * (blk.b - setback / 2 - 1), 3.0, setback + 2))
    if rng.random() < 0.15:
        py = side * (blk.b - setback - d - 5)
        if abs(py) > 4:
            ctx.shape((70, 160, 200), rect(cx, py, 6.0, 3.5))
            ctx.occupied.take((cx - 3, py - 2, cx + 3, py + 2))


def perimeter(ctx: BlockContext) -> None:
    """A closed perimeter block: rows of 3-9 storey buildings around a courtyard."""
    rng = ctx.rng
    a, b = ctx.block.a, ctx.block.b
    t = rng.uniform(10, 16)
    ctx.area(S.PAVING, rect(0, 0, 2 * a, 2 * b))
    ctx.area(S.LAWN if rng.random() < 0.5 else S.PAVING, rect(0, 0, 2 * (a - t), 2 * (b - t)))
    base = int(rng.integers(3, 9))
    for side in (-1.0, 1.0):
        _row(ctx, base, along_x=True, fixed=side * (b - t / 2), extent=(-a, a), depth=t)
        _row(ctx, base, along_x=False, fixed=side * (a - t / 2), extent=(-b + t, b - t), depth=t)
    scatter_trees(ctx, int(rng.integers(2, 10)), (-a + t + 3, -b + t + 3, a - t - 3, b - t - 3))


def _row(
    ctx: BlockContext, base: int, along_x: bool, fixed: float, extent: tuple[float, float], depth: float
) -> None:
    """Buildings of 15-40 m side by side along one edge (``fixed`` across it) from ``extent[0]`` on."""
    rng = ctx.rng
    pos, end = extent
    while end - pos > 8:
        length = rng.uniform(15, 40)
        length = end - pos if end - pos - length < 15 else length
        if rng.random() > 0.12:
            mid = pos + length / 2
            centre, size = ((mid, fixed), (length, depth)) if along_x else ((fixed, mid), (depth, length))
            storeys = int(np.clip(base + rng.integers(-1, 2), 1, 15))
            ctx.occupied.take(bbox(rect(centre[0], centre[1], size[0], size[1])))
            ctx.building([rect(centre[0], centre[1], size[0] - 0.4, size[1])], storeys)
        pos += length


def towers(ctx: BlockContext) -> None:
    """1-4 towers of 8-15 storeys, some on podiums, on a paved plaza with lawns."""
    rng = ctx.rng
    a, b = ctx.block.a, ctx.block.b
    ctx.area(S.PAVING, rect(0, 0, 2 * a, 2 * b))
    spots = [(sx * a / 2, sy * b / 2) for sx in (-1, 1) for sy in (-1, 1)]
    for k in rng.permutation(4)[: int(rng.integers(1, 5))]:
        cx, cy = spots[k]
        w, h = span(rng, 16, min(34, a - 6)), span(rng, 16, min(34, b - 6))
        storeys = int(rng.integers(8, 16))
        if rng.random() < 0.35 and a > 40 and b > 40:
            _tower_on_podium(ctx, (cx, cy), (w, h), storeys)
        else:
            place_building(ctx, (cx, cy), (w, h), storeys, str(rng.choice(["rect", "L"])))
    for _ in range(int(rng.integers(1, 4))):
        c = rng.uniform(-0.7, 0.7, 2) * (a, b)
        ctx.area(S.LAWN, rect(c[0], c[1], rng.uniform(8, 25), rng.uniform(8, 25)))
    scatter_trees(ctx, int(rng.integers(4, 16)))


def _tower_on_podium(
    ctx: BlockContext, centre: tuple[float, float], size: tuple[float, float], storeys: int
) -> None:
    rng = ctx.rng
    pw, ph = min(size[0] + 12, 2 * ctx.block.a - 4), min(size[1] + 12, 2 * ctx.block.b - 4)
    podium = rect(centre[0], centre[1], pw, ph)
    box = bbox(podium)
    if not ctx.occupied.free(box):
        return
    ctx.occupied.take(box)
    group, z = ctx.building([podium], int(rng.integers(1, 3)), units=False)
    wall = jitter(rng, WALLS[int(rng.integers(len(WALLS)))])
    roof = jitter(rng, FLAT_ROOFS[int(rng.integers(len(FLAT_ROOFS)))])
    ctx.add_part(rect(centre[0], centre[1], size[0], size[1]), group, z, z + storeys * S.STOREY_M, roof, wall)


def industrial(ctx: BlockContext) -> None:
    """Large low halls with rooftop units, a yard and trucks."""
    ctx = ctx.lengthwise()
    rng = ctx.rng
    a, b = ctx.block.a, ctx.block.b
    ctx.area(S.GRAVEL if rng.random() < 0.5 else S.PAVING, rect(0, 0, 2 * a, 2 * b))
    for _ in range(int(rng.integers(1, 4))):
        w, h = span(rng, 30, max(31, min(90, 2 * a - 12))), span(rng, 20, max(21, min(60, 2 * b - 12)))
        c = (span(rng, -a + w / 2 + 2, a - w / 2 - 2), span(rng, -b + h / 2 + 2, b - h / 2 - 2))
        place_building(ctx, c, (w, h), int(rng.integers(1, 4)))
    for _ in range(int(rng.integers(1, 6))):
        p = rng.uniform(-0.85, 0.85, 2) * (a, b)
        if ctx.occupied.free_points(p[None], 8.0)[0]:
            ctx.car(p, ctx.block.heading + rng.choice([0, math.pi / 2]), truck=True)
    scatter_trees(ctx, int(rng.integers(0, 8)))


def park(ctx: BlockContext) -> None:
    """Grass, a pond, winding paths and clusters of trees."""
    rng = ctx.rng
    a, b = ctx.block.a, ctx.block.b
    ctx.area(S.GRASS, rect(0, 0, 2 * a, 2 * b))
    if rng.random() < 0.55:
        c = rng.uniform(-0.35, 0.35, 2) * (a, b)
        rx, ry = span(rng, 12, max(13, min(40, a / 2))), span(rng, 10, max(11, min(35, b / 2)))
        wobble = 1 + 0.12 * np.sin(np.linspace(0, 2 * math.pi, 24, endpoint=False) * 3 + rng.uniform(0, 6))
        ctx.area(S.WATER, ellipse(c[0], c[1], rx, ry, 24, wobble))
        ctx.occupied.take((c[0] - rx, c[1] - ry, c[0] + rx, c[1] + ry))
    for _ in range(int(rng.integers(1, 4))):
        ctx.stroke(S.GRAVEL, _path(rng, a, b), 2.5)
    centres = rng.uniform(-0.8, 0.8, (int(rng.integers(3, 7)), 2)) * (a, b)
    pts = (centres[rng.integers(len(centres), size=60)] + rng.normal(0, 12, (60, 2))).clip((-a, -b), (a, b))
    for p in pts[ctx.occupied.free_points(pts, 3.0)]:
        ctx.tree(p)
    if rng.random() < 0.3:
        place_building(ctx, tuple(rng.uniform(-0.5, 0.5, 2) * (a, b)), (8, 8), 1)


def _path(rng: np.random.Generator, a: float, b: float) -> np.ndarray:
    """A curved path between two random block edges (quadratic Bézier through a random mid point)."""
    t = np.linspace(0, 1, 16)[:, None]
    p0 = rng.choice([-1, 1]) * np.array([a, rng.uniform(-b, b)])
    p2 = rng.choice([-1, 1]) * np.array([rng.uniform(-a, a), b])
    p1 = rng.uniform(-0.5, 0.5, 2) * (a, b)
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2


def parking(ctx: BlockContext) -> None:
    """A big parking lot, often with a big-box store at one end."""
    ctx = ctx.lengthwise()
    rng = ctx.rng
    a, b = ctx.block.a, ctx.block.b
    ctx.area(S.PARKING, rect(0, 0, 2 * a, 2 * b))
    x_lot = -a
    if rng.random() < 0.5:
        w = span(rng, 35, min(60, a))
        place_building(ctx, (a - w / 2 - 3, 0.0), (w, span(rng, 30, 2 * b - 10)), 1)
        lot_end = a - w - 8
    else:
        lot_end = a - 2
    parking_lot(ctx, (x_lot + 2, -b + 2, lot_end, b - 2), rng.uniform(0.3, 0.9))


def sports(ctx: BlockContext) -> None:
    """A football pitch with its lines, often inside a running track, and a stand."""
    ctx = ctx.lengthwise()
    rng = ctx.rng
    a, b = ctx.block.a, ctx.block.b
    ctx.area(S.LAWN, rect(0, 0, 2 * a, 2 * b))
    track = rng.random() < 0.6
    h = min(64.0, 2 * b - 34)
    w = min(100.0, 2 * a - 34 - (h + 19 if track else 0))
    if track:
        ends = ellipse(0, 0, h / 2 + 6, h / 2 + 6, 24)
        oval = np.concatenate([ends[ends[:, 0] >= 0] + (w / 2, 0), ends[ends[:, 0] < 0] - (w / 2, 0)])
        ang = np.arctan2(oval[:, 1], oval[:, 0])
        oval = oval[np.argsort(ang)]
        ctx.stroke(S.TRACK, np.concatenate([oval, oval[:1]]), 7.0)
    ctx.area(S.PITCH, rect(0, 0, w, h))
    for line in _pitch_lines(w, h):
        ctx.line(WHITE, line, 0.15)
    reach = (w / 2 + h / 2 + 10, h / 2 + 10) if track else (w / 2 + 4, h / 2 + 4)
    ctx.occupied.take((-reach[0], -reach[1], reach[0], reach[1]))
    place_building(ctx, (0.0, b - 5), (min(50.0, w), 6.0), 1)
    scatter_trees(ctx, int(rng.integers(4, 20)))


def _pitch_lines(w: float, h: float) -> list[np.ndarray]:
    outline = rect(0, 0, w, h)
    circle = ellipse(0, 0, 9.15, 9.15, 24)
    box = [rect(s * (w / 2 - 8.25), 0, 16.5, 40.3) for s in (-1, 1)]
    closed = [np.concatenate([p, p[:1]]) for p in (outline, circle, *box)]
    return [*closed, np.array([[0.0, -h / 2], [0.0, h / 2]])]


def campus(ctx: BlockContext) -> float:
    """A location block: a distinctive target building at the centre with mixed surroundings.

    Returns the target's roof height (the drone cameras aim at it).
    """
    rng = ctx.rng
    a, b = ctx.block.a, ctx.block.b
    ctx.area(S.LAWN if rng.random() < 0.6 else S.PAVING, rect(0, 0, 2 * a, 2 * b))
    height = _target(ctx)
    if rng.random() < 0.6:
        ctx.area(S.PAVING, rect(0, rng.choice([-1, 1]) * (b - 6), rng.uniform(12, 30), 12))
    for _ in range(int(rng.integers(1, 3))):
        ctx.stroke(S.PAVING, _path(rng, a, b), 3.0)
    for _ in range(int(rng.integers(0, 6))):
        c = (rng.uniform(-a + 12, a - 12), rng.uniform(-b + 12, b - 12))
        size = (rng.uniform(10, 28), rng.uniform(10, 24))
        place_building(ctx, c, size, int(rng.integers(1, 7)), str(rng.choice(["rect", "L"])))
    if rng.random() < 0.5:
        _corner_lot(ctx)
    scatter_trees(ctx, int(rng.integers(10, 45)))
    return height


def _target(ctx: BlockContext) -> float:
    """The location's target building at the block centre; returns its roof height."""
    rng, blk = ctx.rng, ctx.block
    style = str(rng.choice(["rect", "L", "court", "U", "tower"], p=[0.25, 0.25, 0.2, 0.15, 0.15]))
    w, h = span(rng, 32, max(33, min(72, 1.2 * blk.a))), span(rng, 26, max(27, min(58, 1.2 * blk.b)))
    angle = 0.0 if rng.random() < 0.55 else rng.uniform(-0.6, 0.6)
    s = fit_turned(w, h, angle, 2 * blk.a - 36, 2 * blk.b - 36)
    storeys = int(rng.choice(np.arange(2, 14), p=np.linspace(2, 1, 12) / np.linspace(2, 1, 12).sum()))
    if style == "tower":
        podium = rotate(rect(0, 0, w * s, h * s), angle)
        ctx.occupied.take(bbox(podium))
        group, z = ctx.building([podium], 2, units=False)
        top = z + min(storeys + 2, 13) * S.STOREY_M
        roof = jitter(rng, FLAT_ROOFS[int(rng.integers(len(FLAT_ROOFS)))])
        tower = rotate(rect(0, 0, w * s * 0.5, h * s * 0.55), angle)
        ctx.add_part(tower, group, z, top, roof, jitter(rng, WALLS[int(rng.integers(len(WALLS)))]))
        return top
    parts = [rotate(p, angle) for p in footprint(rng, w * s, h * s, style)]
    ctx.occupied.take(bbox(np.concatenate(parts)))
    return ctx.building(parts, storeys)[1]


def _corner_lot(ctx: BlockContext) -> None:
    rng, blk = ctx.rng, ctx.block
    w, h = rng.uniform(26, 42), rng.uniform(18, 28)
    sx, sy = rng.choice([-1, 1], 2)
    x0, y0 = (blk.a - 2 - w if sx > 0 else -blk.a + 2), (blk.b - 2 - h if sy > 0 else -blk.b + 2)
    box = (x0, y0, x0 + w, y0 + h)
    if ctx.occupied.free(box):
        ctx.occupied.take(box)
        parking_lot(ctx, box, rng.uniform(0.3, 0.9))


def street_trees(ctx: BlockContext) -> None:
    """A row of trees just inside the block edge, skipping spots taken by buildings."""
    step = ctx.rng.uniform(9, 14)
    a, b = ctx.block.a - 1.5, ctx.block.b - 1.5
    xs, ys = np.arange(-a, a, step), np.arange(-b, b, step)
    edge = np.concatenate(
        [np.stack([xs, np.full_like(xs, s * b)], 1) for s in (-1, 1)]
        + [np.stack([np.full_like(ys, s * a), ys], 1) for s in (-1, 1)]
    )
    for p in edge[ctx.occupied.free_points(edge, 2.5)]:
        ctx.tree(p, 0.9)


KINDS: tuple[tuple[float, Callable[[BlockContext], None]], ...] = (  # (weight, generator) of ordinary blocks
    (0.25, houses),
    (0.2, perimeter),
    (0.1, towers),
    (0.1, industrial),
    (0.13, park),
    (0.08, parking),
    (0.05, sports),
)
