"""Procedural city plan: a rotated, jittered street grid with a river, whose blocks hold the locations.

Randomness comes from generators seeded by (seed, purpose, indices): a block's content does not depend on
the order blocks are visited in, and nothing reads process-global random state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from synth import blocks as B
from synth import scene as S
from synth.block_kinds import KINDS, campus, park, street_trees
from synth.scene import Flat, Prisms, Trees

PITCH_M = (150.0, 185.0)  # road spacing; minus twice the jitter it stays >= one tile footprint
JITTER_M = 4.0
SIDEWALK_M = 3.0
MARGIN_M = 120.0  # painted ground beyond the outermost tiles
ROADS = (  # (probability, width range in m, kind)
    (0.2, (16.0, 22.0), "arterial"),
    (0.3, (11.0, 14.0), "avenue"),
    (0.5, (7.0, 9.5), "street"),
)
Extent = tuple[float, float, float, float]  # west, south, east, north (world metres)
# Seed-sequence purposes, so that no two random streams coincide.
WORLD, BLOCK, ROAD = 101, 102, 103


@dataclass
class CityPlan:
    prisms: Prisms
    trees: Trees
    flat: Flat
    sites: list[tuple[float, float, float]]  # (east, north, target top) per location, in location order
    extent: Extent  # of the painted raster
    sun: tuple[float, float]  # azimuth (deg clockwise from north), elevation (deg)
    vegetation: tuple[float, float, float]  # per-world tint of grass and trees


@dataclass
class Grid:
    nodes: np.ndarray  # (nu, nv, 2) world metres
    width_u: np.ndarray  # (nu,) widths of the roads along constant-u lines
    width_v: np.ndarray  # (nv,)
    kind_u: list[str]
    kind_v: list[str]
    angle: float


def plan_city(seed: int, n_locations: int, height_scale: float = 1.0, min_half_m: float = 0.0) -> CityPlan:
    """The whole vector plan of a procedural world with ``n_locations`` location blocks, grown (more
    candidate blocks, the locations drawn among them) until its edges lie ``min_half_m`` from the origin."""
    rng = np.random.default_rng([seed, WORLD])
    sun = (float(rng.uniform(0, 360)), float(rng.uniform(35, 65)))
    vegetation = np.array([rng.uniform(0.85, 1.2), rng.uniform(0.9, 1.1), rng.uniform(0.8, 1.1)])
    # Blocks are at least PITCH_M[0] apart, so this many nearest ones reach past min_half_m (edge = their
    # half side + a tile + the margin).
    grown = math.ceil(max(0.0, 2 * (min_half_m - S.TILE_FOOTPRINT_M / 2 - MARGIN_M)) / PITCH_M[0]) ** 2
    need = max(n_locations, 1, grown)
    reach = 0.75 * (1.4 * math.ceil(math.sqrt(need)) * PITCH_M[1] + S.TILE_FOOTPRINT_M + 2 * MARGIN_M)
    grid = _grid(rng, reach + PITCH_M[1])
    river = _river(rng, reach) if rng.random() < 0.6 else None
    centres = (
        grid.nodes[:-1, :-1] / 4 + grid.nodes[1:, :-1] / 4 + grid.nodes[:-1, 1:] / 4 + grid.nodes[1:, 1:] / 4
    )
    wet = _near_river(centres.reshape(-1, 2), river).reshape(centres.shape[:2])
    cells, half = _location_cells(centres, wet, need)
    chosen = [cells[k] for k in rng.permutation(len(cells))[:n_locations]]  # location order
    edge = half + S.TILE_FOOTPRINT_M / 2 + MARGIN_M
    extent = (-edge, -edge, edge, edge)

    draft = B.CityDraft(vegetation)
    sites = _blocks(seed, grid, wet, chosen, extent, draft)
    if river is not None:
        draft.flat.strokes.append((S.GRASS, river[0], river[1] + 14))
        draft.flat.strokes.append((S.WATER, river[0], river[1]))
    _roads(np.random.default_rng([seed, ROAD]), grid, extent, draft)
    draft.pack_cars()
    trees = _pack_trees(draft.trees, river)
    prisms = draft.prisms.build().with_height_scale(height_scale)
    sites = [(e, n, top * height_scale) for e, n, top in sites]
    return CityPlan(prisms, trees, draft.flat, sites, extent, sun, tuple(float(v) for v in vegetation))


# --------------------------------------------------------------------------- grid and river


def _grid(rng: np.random.Generator, reach: float) -> Grid:
    angle = math.radians(rng.uniform(-25, 25))
    count = 2 * math.ceil(reach / PITCH_M[0]) + 2
    lines = []
    for _ in range(2):
        pos = np.concatenate([[0.0], np.cumsum(rng.uniform(*PITCH_M, count))])
        lines.append(pos - pos.mean() + rng.uniform(-PITCH_M[0], PITCH_M[0]) / 2)
    u, v = np.meshgrid(lines[0], lines[1], indexing="ij")
    local = np.stack([u, v], axis=-1) + rng.uniform(-JITTER_M, JITTER_M, (*u.shape, 2))
    c, s = math.cos(angle), math.sin(angle)
    nodes = local @ np.array([[c, s], [-s, c]])
    kinds = [[_road_kind(rng) for _ in axis] for axis in lines]
    widths = [np.array([rng.uniform(*ROADS[k][1]) for k in ks]) for ks in kinds]
    names = [[ROADS[k][2] for k in ks] for ks in kinds]
    return Grid(nodes, widths[0], widths[1], names[0], names[1], angle)


def _road_kind(rng: np.random.Generator) -> int:
    return int(rng.choice(len(ROADS), p=[r[0] for r in ROADS]))


def _river(rng: np.random.Generator, reach: float) -> tuple[np.ndarray, float]:
    """A gently meandering centre line across the whole world and its width."""
    heading = rng.uniform(0, math.pi)
    t = np.arange(-1.5 * reach, 1.5 * reach, 20.0)
    phase, wave = rng.uniform(0, 2 * math.pi, 2), rng.uniform(300, 700, 2)
    side = 40 * np.sin(t / wave[0] * 2 * math.pi + phase[0]) + 25 * np.sin(
        t / wave[1] * 2 * math.pi + phase[1]
    )
    side += rng.uniform(-0.4, 0.4) * reach
    d, n = np.array([math.cos(heading), math.sin(heading)]), np.array([-math.sin(heading), math.cos(heading)])
    return t[:, None] * d + side[:, None] * n, float(rng.uniform(22, 45))


def distance_to_polyline(points: np.ndarray, line: np.ndarray, chunk: int = 1 << 21) -> np.ndarray:
    """Distance of every point to the polyline, in chunks of points of about ``chunk`` point-segment pairs
    (each point's distance is computed alone, so chunking changes no bit; memory stays bounded)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    length2 = np.maximum((ab * ab).sum(-1), 1e-9)
    step = max(1, chunk // max(len(a), 1))
    out = np.empty(len(points))
    for i in range(0, len(points), step):
        p = points[i : i + step, None]
        t = np.clip(((p - a) * ab).sum(-1) / length2, 0, 1)
        out[i : i + step] = np.linalg.norm(p - (a + t[..., None] * ab), axis=-1).min(axis=1)
    return out


def _near_river(points: np.ndarray, river: tuple[np.ndarray, float] | None) -> np.ndarray:
    if river is None:
        return np.zeros(len(points), bool)
    return distance_to_polyline(points, river[0]) < river[1] / 2 + 0.75 * PITCH_M[1]


def _location_cells(centres: np.ndarray, wet: np.ndarray, need: int) -> tuple[list[tuple[int, int]], float]:
    """The ``need`` dry inner cells nearest the origin (Chebyshev distance, so the area stays square), and
    the half side of the square holding their centres."""
    inner = np.zeros(wet.shape, bool)
    inner[1:-1, 1:-1] = True
    cells = np.argwhere(inner & ~wet)
    if len(cells) < need:
        raise S.SynthError(f"the city grid holds only {len(cells)} location blocks, {need} needed")
    reach = np.abs(centres[cells[:, 0], cells[:, 1]]).max(axis=1)
    nearest = np.argsort(reach, kind="stable")[:need]
    return [(int(i), int(j)) for i, j in cells[nearest]], float(reach[nearest].max())


# --------------------------------------------------------------------------- blocks


def _block(grid: Grid, i: int, j: int) -> B.Block:
    quad = np.stack([grid.nodes[i, j], grid.nodes[i + 1, j], grid.nodes[i + 1, j + 1], grid.nodes[i, j + 1]])
    centre = quad.mean(axis=0)
    ex = np.array([math.cos(grid.angle), math.sin(grid.angle)])
    ey = np.array([-ex[1], ex[0]])
    road = [grid.width_v[j], grid.width_u[i + 1], grid.width_v[j + 1], grid.width_u[i]]
    inner = []
    for k in range(4):
        p, q = quad[k], quad[(k + 1) % 4]
        edge = (q - p) / np.linalg.norm(q - p)
        off = centre - p
        inner.append(abs(edge[0] * off[1] - edge[1] * off[0]) - road[k] / 2 - SIDEWALK_M)
    return B.Block(centre, ex, ey, min(inner[1], inner[3]), min(inner[0], inner[2]), quad)


def _blocks(
    seed: int, grid: Grid, wet: np.ndarray, chosen: list[tuple[int, int]], extent: Extent, draft: B.CityDraft
) -> list[tuple[float, float, float]]:
    """Fill every block touching the raster; location blocks get a target building at their centre."""
    targets: dict[tuple[int, int], float] = {}
    is_site = set(chosen)
    west, south, east, north = extent
    for i in range(grid.nodes.shape[0] - 1):
        for j in range(grid.nodes.shape[1] - 1):
            blk = _block(grid, i, j)
            lo, hi = blk.quad.min(axis=0), blk.quad.max(axis=0)
            if hi[0] < west or lo[0] > east or hi[1] < south or lo[1] > north:
                continue
            ctx = B.BlockContext(np.random.default_rng([seed, BLOCK, i, j]), blk, draft, B.Occupancy())
            draft.flat.areas.append((S.SIDEWALK, blk.quad))
            if (i, j) in is_site:
                targets[(i, j)] = campus(ctx)
            elif wet[i, j]:
                park(ctx)
            else:
                weights = np.array([k[0] for k in KINDS])
                KINDS[int(ctx.rng.choice(len(KINDS), p=weights / weights.sum()))][1](ctx)
            if ctx.rng.random() < 0.45:
                # with the unturned block, even where the generator took boxes in a turned one: kept so
                # that every seed still gives the same world
                street_trees(ctx)
    return [(*map(float, _block(grid, i, j).centre), targets[(i, j)]) for i, j in chosen]


def _pack_trees(trees: list[B.TreeRow], river: tuple[np.ndarray, float] | None) -> Trees:
    if not trees:
        return S.empty_trees()
    x, y, r, top, colour = zip(*trees, strict=True)
    packed = Trees(np.stack([x, y], 1), np.array(r), np.array(top), np.array(colour, np.uint8))
    if river is None:
        return packed
    keep = distance_to_polyline(packed.xy, river[0]) > river[1] / 2 + packed.radius + 1
    return Trees(packed.xy[keep], packed.radius[keep], packed.top[keep], packed.colour[keep])


# --------------------------------------------------------------------------- roads


def _roads(rng: np.random.Generator, grid: Grid, extent: Extent, draft: B.CityDraft) -> None:
    """Asphalt strokes for every grid line, then markings, crossings and traffic near the raster."""
    nu, nv = grid.nodes.shape[:2]
    lines = [(grid.nodes[i], grid.width_u[i], grid.kind_u[i], grid.width_v) for i in range(nu)]
    lines += [(grid.nodes[:, j], grid.width_v[j], grid.kind_v[j], grid.width_u) for j in range(nv)]
    for poly, width, _, _ in lines:
        draft.flat.strokes.append((S.ASPHALT, poly, width))
    west, south, east, north = extent
    for poly, width, kind, cross in lines:
        for k in range(len(poly) - 1):
            p, q = poly[k], poly[k + 1]
            mid = (p + q) / 2
            if west - 50 < mid[0] < east + 50 and south - 50 < mid[1] < north + 50:
                clear = (cross[k] / 2 + 1.5, cross[k + 1] / 2 + 1.5)
                _segment(rng, draft, p, q, width, kind, clear)


@dataclass(frozen=True)
class RoadSegment:
    """A straight piece of road between two grid nodes, in world metres: positions ``t`` along it are
    measured from ``start`` in the unit ``direction``, offsets ``off`` to the left along the unit ``left``."""

    start: np.ndarray
    direction: np.ndarray
    left: np.ndarray

    @property
    def heading(self) -> float:
        return math.atan2(self.direction[1], self.direction[0])

    def at(self, t: float, off: float) -> np.ndarray:
        return self.start + t * self.direction + off * self.left

    def pieces(self, t0: ArrayLike, t1: ArrayLike, off: ArrayLike) -> np.ndarray:
        """Pieces (k, 2, 2) from ``t0`` to ``t1`` along the road, ``off`` left of its centre line."""
        t0, t1, off = np.broadcast_arrays(np.atleast_1d(t0), np.atleast_1d(t1), np.atleast_1d(off))
        first = self.start + t0[:, None] * self.direction + off[:, None] * self.left
        return np.stack([first, first + (t1 - t0)[:, None] * self.direction], axis=1)


def _segment(
    rng: np.random.Generator,
    draft: B.CityDraft,
    p: np.ndarray,
    q: np.ndarray,
    width: float,
    kind: str,
    clear: tuple[float, float],
) -> None:
    """Markings, maybe a crosswalk, and traffic on the road from ``p`` to ``q``, ``clear`` metres short of
    the crossing roads at either end."""
    length = float(np.linalg.norm(q - p))
    d = (q - p) / length
    road = RoadSegment(p, d, np.array([-d[1], d[0]]))
    t0, t1 = clear[0], length - clear[1]
    if t1 - t0 < 5:
        return
    if kind == "arterial":
        for off in (-0.25, 0.25):
            _solid(draft, road, off, t0, t1, B.YELLOW)
        for off in (-width / 4, width / 4):
            _dashes(draft, road, off, t0, t1, 3.0, 9.0)
        for off in (-width / 2 + 0.6, width / 2 - 0.6):
            _solid(draft, road, off, t0, t1, B.WHITE)
    else:
        _dashes(draft, road, 0.0, t0, t1, 3.0, 6.0)
    if rng.random() < 0.5:
        _crosswalk(draft, road, width, t0 + 1.0)
    lanes = (
        (-3 * width / 8, -width / 8, width / 8, 3 * width / 8)
        if kind == "arterial"
        else (-width / 4, width / 4)
    )
    for off in lanes:
        t = t0 + 4 + rng.exponential(30.0)
        while t < t1 - 4:
            draft.car(rng, road.at(t, off), road.heading)
            t += 7 + rng.exponential(30.0)


def _solid(draft: B.CityDraft, road: RoadSegment, off: float, t0: float, t1: float, rgb: B.RGB) -> None:
    draft.flat.lines.append((rgb, road.pieces(t0, t1, off), 0.15))


def _dashes(
    draft: B.CityDraft, road: RoadSegment, off: float, t0: float, t1: float, dash: float, period: float
) -> None:
    t = np.arange(t0, t1 - dash, period)
    if len(t):
        draft.flat.lines.append((B.WHITE, road.pieces(t, t + dash, off), 0.15))


def _crosswalk(draft: B.CityDraft, road: RoadSegment, width: float, t: float) -> None:
    off = np.arange(-width / 2 + 0.8, width / 2 - 0.5, 1.1)
    draft.flat.lines.append((B.WHITE, road.pieces(t, t + 3.0, off), 0.5))
