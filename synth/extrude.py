"""Painter's-algorithm drawing of extruded buildings and tree crowns over an already rendered ground.

Far things are drawn first: buildings by the distance of their centroid (parts of one building together,
lower parts before the boxes standing on them), trees by their crown's distance. Orthographic (satellite)
views draw no walls and order by height instead. Walls facing away from the camera are culled, the rest
are shaded by their orientation to the sun; storeys get window bands when they are big enough to see.

A view only looks at the parts and trees of the grid cells its frustum may reach (:class:`CellIndex`, built
once per world), so its cost does not grow with the size of the world; the exact visibility tests then run
on that subset in the world's order, so the image is the same as testing everything.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image, ImageDraw

from synth import scene as S
from synth.camera import HAZE_M, Camera, Look
from synth.scene import RGB

if TYPE_CHECKING:
    from synth.world import World

NEAR_M = 1.0
FAR_M = 800.0  # beyond the farthest ground a drone view sees
CELL_M = 64.0  # side of the grid cells that views cull buildings and trees by
BLOCK_CELLS = 8  # cells a side per block, the coarse level of the culling
CULL_MARGIN_M = 0.05  # a cell is culled only when all of it is this far outside a view plane
GLASS = np.array([38, 48, 64], np.float32)
# One draw call: a flat xy list (polygon, or an ellipse's bounding box) and its colour.
DrawCall = tuple[list[float], RGB]
# One wall: its quad, its colour, the window quads on it and their glass colour.
WallCall = tuple[list[float], RGB, list[list[float]], RGB]


@dataclass
class Geometry:
    """Per-world arrays derived once from the prisms (cached on the world object)."""

    part_of: np.ndarray  # vertex -> part
    following: np.ndarray  # vertex -> next vertex of its part
    normals: np.ndarray  # outward unit normal of the wall starting at each vertex
    centre: np.ndarray  # (P, 3) part centres
    group_centre: np.ndarray  # (G, 3)
    group_top: np.ndarray  # (G,)


def geometry(world: World) -> Geometry:
    cached = getattr(world, "_geometry", None)
    if cached is None:
        cached = _geometry(world.prisms)
        world._geometry = cached
    return cached


@dataclass(frozen=True)
class CellIndex:
    """Items (building parts or tree crowns) bucketed by the ``CELL_M`` grid cell of a key point, cells
    grouped in blocks of ``BLOCK_CELLS`` x ``BLOCK_CELLS``; every cell and block keeps the 3-D bounding box of
    all its items, so a view rejects whole blocks first, then cells, and never looks at the rest."""

    members: np.ndarray  # item indices grouped by cell, cells grouped by block
    cell_offsets: np.ndarray  # (C + 1,) cell c owns members[cell_offsets[c]:cell_offsets[c + 1]]
    cell_box: np.ndarray  # (C, 2, 3) low and high corner of the cell's items
    block_offsets: np.ndarray  # (K + 1,) block b owns cells block_offsets[b]:block_offsets[b + 1]
    block_box: np.ndarray  # (K, 2, 3)

    @classmethod
    def build(cls, key: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> CellIndex:
        """Index items with (N, 2) key points and (N, 3) bounding boxes ``lo``..``hi``."""
        cell = np.floor(key / CELL_M).astype(np.int64).reshape(-1, 2)
        block = np.floor_divide(cell, BLOCK_CELLS)
        order = np.lexsort((cell[:, 1], cell[:, 0], block[:, 1], block[:, 0]))  # stable: items ascend
        members = order.astype(np.int64)
        cell_start = _run_starts(cell[members])
        cell_box = _boxes(lo[members], hi[members], cell_start)
        block_start = _run_starts(block[members][cell_start])
        block_box = (
            np.stack(
                [
                    np.minimum.reduceat(cell_box[:, 0], block_start),
                    np.maximum.reduceat(cell_box[:, 1], block_start),
                ],
                axis=1,
            )
            if len(cell_start)
            else np.zeros((0, 2, 3))
        )
        return cls(
            members,
            np.append(cell_start, len(members)),
            cell_box,
            np.append(block_start, len(cell_start)),
            block_box,
        )

    def select(self, planes: np.ndarray) -> np.ndarray:
        """Ascending indices of the items in cells not wholly outside one of ``planes``: rows (a, d) with
        a point X outside where a . X + d > 0 (a margin keeps rounding from rejecting a touching box)."""
        blocks = np.flatnonzero(_inside(self.block_box, planes))
        cells = _ranges(self.block_offsets, blocks)
        cells = cells[_inside(self.cell_box[cells], planes)]
        return np.sort(self.members[_ranges(self.cell_offsets, cells)])


def _run_starts(keys: np.ndarray) -> np.ndarray:
    """Where each run of equal rows of sorted (N, 2) ``keys`` starts."""
    if not len(keys):
        return np.zeros(0, np.int64)
    return np.flatnonzero(np.concatenate([[True], (keys[1:] != keys[:-1]).any(axis=1)]))


def _boxes(lo: np.ndarray, hi: np.ndarray, starts: np.ndarray) -> np.ndarray:
    if not len(starts):
        return np.zeros((0, 2, 3))
    return np.stack([np.minimum.reduceat(lo, starts), np.maximum.reduceat(hi, starts)], axis=1)


def _inside(box: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """Boxes (B, 2, 3) not wholly outside any of ``planes``."""
    centre, half = (box[:, 0] + box[:, 1]) / 2, (box[:, 1] - box[:, 0]) / 2
    normal = planes[:, :3]
    nearest = centre @ normal.T + planes[:, 3] - half @ np.abs(normal).T  # each box's lowest plane value
    return ~(nearest > CULL_MARGIN_M * np.linalg.norm(normal, axis=1)).any(axis=1)


def _ranges(offsets: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """The concatenated index ranges offsets[c]:offsets[c + 1] of the ``chosen`` c."""
    counts = offsets[chosen + 1] - offsets[chosen]
    first = np.repeat(offsets[chosen] - np.cumsum(counts) + counts, counts)
    return first + np.arange(int(counts.sum()))


@dataclass(frozen=True)
class Cells:
    parts: CellIndex
    trees: CellIndex


def cells(world: World) -> Cells:
    """The world's cell indices of building parts and tree crowns (built on first use, then cached)."""
    cached = getattr(world, "_cells", None)
    if cached is None:
        cached = Cells(_part_cells(world.prisms), _tree_cells(world.trees))
        world._cells = cached
    return cached


def _part_cells(prisms: S.Prisms) -> CellIndex:
    if not len(prisms):
        return CellIndex.build(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros((0, 3)))
    starts = prisms.start[:-1]
    lo = np.column_stack([np.minimum.reduceat(prisms.verts, starts, axis=0), prisms.z0])
    hi = np.column_stack([np.maximum.reduceat(prisms.verts, starts, axis=0), prisms.z1])
    return CellIndex.build(prisms.verts[starts], lo, hi)


def _tree_cells(trees: S.Trees) -> CellIndex:
    centre = np.column_stack([trees.xy, trees.top - trees.radius])
    r = trees.radius[:, None]
    return CellIndex.build(trees.xy, centre - r, centre + r)


def view_planes(camera: Camera) -> np.ndarray:
    """(k, 4) planes bounding what the exact tests can keep: beyond each image edge (a part there has all
    its vertices, a crown all of its sphere, past it) and, for perspective views, nearer than ``NEAR_M``
    or farther than ``FAR_M``. Pixel u = h0 / h2 with h = P X, so u >= size is h0 - size * h2 >= 0."""
    r0, r1, r2 = camera.P
    n = camera.size
    planes = [r0 - n * r2, -r0, r1 - n * r2, -r1]
    if not camera.ortho:
        unit = np.array([0.0, 0.0, 0.0, 1.0])
        planes += [r2 - FAR_M * unit, NEAR_M * unit - r2]
    return np.array(planes)


def _part_subset(prisms: S.Prisms, geo: Geometry, parts: np.ndarray) -> tuple[S.Prisms, Geometry]:
    """The prisms ``parts`` (ascending) as a world of their own; groups keep their world-wide numbers."""
    counts = np.diff(prisms.start)[parts]
    start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    part_of = np.repeat(np.arange(len(parts)), counts)
    shift = (prisms.start[parts] - start[:-1])[part_of]
    v = np.arange(int(start[-1])) + shift  # world vertex of every local vertex
    sub = S.Prisms(
        prisms.verts[v],
        start,
        prisms.z0[parts],
        prisms.z1[parts],
        prisms.group[parts],
        prisms.roof[parts],
        prisms.wall[parts],
        prisms.ridge[parts],
        prisms.hidden[v],
    )
    local = Geometry(
        part_of, geo.following[v] - shift, geo.normals[v], geo.centre[parts], geo.group_centre, geo.group_top
    )
    return sub, local


def _tree_subset(trees: S.Trees, index: np.ndarray) -> S.Trees:
    return S.Trees(trees.xy[index], trees.radius[index], trees.top[index], trees.colour[index])


def _geometry(prisms: S.Prisms) -> Geometry:
    part_of, following = prisms.part_of(), prisms.following()
    edge = prisms.verts[following] - prisms.verts
    normals = np.stack([edge[:, 1], -edge[:, 0]], axis=1)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-9)
    centre = np.column_stack([prisms.centroids(), (prisms.z0 + prisms.z1) / 2])
    groups = int(prisms.group.max()) + 1 if len(prisms) else 0
    weight = np.bincount(prisms.group, minlength=groups).astype(np.float64)
    group_centre = (
        np.stack([np.bincount(prisms.group, centre[:, k], minlength=groups) for k in range(3)], axis=1)
        / np.maximum(weight, 1)[:, None]
    )
    group_top = np.zeros(groups)
    np.maximum.at(group_top, prisms.group, prisms.z1)
    return Geometry(part_of, following, normals, centre, group_centre, group_top)


def sun_vector(sun: tuple[float, float]) -> np.ndarray:
    azimuth, elevation = (math.radians(v) for v in sun)
    return np.array(
        [
            math.sin(azimuth) * math.cos(elevation),
            math.cos(azimuth) * math.cos(elevation),
            math.sin(elevation),
        ]
    )


class _Painter:
    """Where one view's polygons go: the image, and the building cover mask when one is asked for."""

    def __init__(self, image: Image.Image, cover: Image.Image | None) -> None:
        self.draw = ImageDraw.Draw(image)
        self.cover = ImageDraw.Draw(cover) if cover is not None else None

    def polygon(self, xy: list[float], fill: RGB, solid: bool = True) -> None:
        self.draw.polygon(xy, fill=fill)
        if self.cover is not None and solid:
            self.cover.polygon(xy, fill=255)

    def disc(self, box: list[float], fill: RGB) -> None:
        self.draw.ellipse(box, fill=fill)
        if self.cover is not None:
            self.cover.ellipse(box, fill=0)  # crowns hide the buildings behind them


class _Shading:
    """Sun shading (Lambert plus ambient, normalised so a flat roof keeps its colour) and haze, vectorised."""

    def __init__(self, world: World, camera: Camera, look: Look) -> None:
        self.sun = sun_vector(world.sun)
        self.flat = 0.6 + 0.5 * max(float(self.sun[2]), 0.0)
        self.haze = np.array(look.haze_rgb, np.float64)
        self.strength = 0.0 if camera.ortho else look.haze
        self.position = camera.position

    def fog(self, points: np.ndarray) -> np.ndarray:
        if self.strength <= 0:
            return np.zeros(len(points))
        return self.strength * (1 - np.exp(-np.linalg.norm(points - self.position, axis=1) / HAZE_M))

    def shade(self, normals: np.ndarray) -> np.ndarray:
        dot = normals @ self.sun[: normals.shape[1]]
        return (0.6 + 0.5 * np.maximum(dot, 0.0)) / self.flat

    def colours(self, rgb: np.ndarray, shade: np.ndarray, fog: np.ndarray) -> list[RGB]:
        c = rgb * (shade * (1 - fog))[:, None] + self.haze * fog[:, None]
        return [tuple(v) for v in np.clip(c, 0, 255).astype(int).tolist()]


def draw_objects(
    world: World, camera: Camera, look: Look, image: Image.Image, cover: Image.Image | None
) -> None:
    """Draw the world's prisms and trees seen by ``camera`` into ``image`` (and the building ``cover``).

    Everything a view needs is computed for all visible parts, walls, windows and trees at once; the
    painter's loop then only issues the draw calls.
    """
    if not len(world.prisms) and not len(world.trees):
        return
    planes, grid = view_planes(camera), cells(world)
    prisms, geo = _part_subset(world.prisms, geometry(world), grid.parts.select(planes))
    trees = _tree_subset(world.trees, grid.trees.select(planes))
    painter, shading = _Painter(image, cover), _Shading(world, camera, look)
    seen = _SeenPrisms.project(prisms, geo, camera, shading)
    walls = {} if camera.ortho else _wall_calls(seen)
    roofs = _roof_calls(seen)
    crowns, crown_uv, crown_r = _visible_trees(trees, camera)
    discs = _tree_calls(trees, camera, shading, crowns, crown_uv, crown_r)
    for kind, index in _order(prisms, trees, seen.geo, camera, seen.parts, crowns):
        if kind == 0:
            for quad, colour, windows, glass in walls.get(index, ()):
                painter.polygon(quad, colour)
                for xy in windows:
                    painter.polygon(xy, glass, solid=False)
            for xy, colour in roofs.get(index, ()):
                painter.polygon(xy, colour)
        else:
            for box, colour in discs[index]:
                painter.disc(box, colour)


@dataclass(frozen=True)
class _SeenPrisms:
    """The world's prisms as one view sees them, what its wall, window and roof calls are made from:
    ``base`` and ``top`` are the pixels of every vertex at its part's bottom and top, ``parts`` the parts in
    view and ``fog`` the haze of every part (0 out of view)."""

    prisms: S.Prisms
    geo: Geometry
    camera: Camera
    shading: _Shading
    base: np.ndarray
    top: np.ndarray
    parts: np.ndarray
    fog: np.ndarray

    @classmethod
    def project(cls, prisms: S.Prisms, geo: Geometry, camera: Camera, shading: _Shading) -> _SeenPrisms:
        base, base_depth = camera.project(np.column_stack([prisms.verts, prisms.z0[geo.part_of]]))
        top, top_depth = camera.project(np.column_stack([prisms.verts, prisms.z1[geo.part_of]]))
        parts = _visible_parts(prisms, camera, base, top, np.minimum(base_depth, top_depth))
        fog = np.zeros(len(prisms))
        fog[parts] = shading.fog(geo.centre[parts])
        return cls(prisms, geo, camera, shading, base, top, parts, fog)


def _visible_parts(
    prisms: S.Prisms, camera: Camera, base: np.ndarray, top: np.ndarray, depth: np.ndarray
) -> np.ndarray:
    """Parts whose projection (``base`` and ``top`` pixels of every vertex) overlaps the view."""
    if not len(prisms):
        return np.zeros(0, np.int64)
    starts = prisms.start[:-1]
    both = np.concatenate([base, top], axis=1)  # u0 v0 u1 v1
    u = np.minimum(both[:, 0], both[:, 2]), np.maximum(both[:, 0], both[:, 2])
    v = np.minimum(both[:, 1], both[:, 3]), np.maximum(both[:, 1], both[:, 3])
    n = camera.size
    ok = np.minimum.reduceat(u[0], starts) < n
    ok &= np.maximum.reduceat(u[1], starts) > 0
    ok &= np.minimum.reduceat(v[0], starts) < n
    ok &= np.maximum.reduceat(v[1], starts) > 0
    if not camera.ortho:
        ok &= np.minimum.reduceat(depth, starts) > NEAR_M
        ok &= np.minimum.reduceat(depth, starts) < FAR_M
    return np.flatnonzero(ok)


def _visible_trees(trees: S.Trees, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Trees whose crown is in view: their indices, crown centre pixels and radii in pixels."""
    if not len(trees):
        return np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0)
    centre = np.column_stack([trees.xy, trees.top - trees.radius])
    uv, depth = camera.project(centre)
    radius = camera.focal * trees.radius / np.maximum(depth, NEAR_M)
    n = camera.size
    ok = (uv[:, 0] + radius > 0) & (uv[:, 0] - radius < n) & (uv[:, 1] + radius > 0) & (uv[:, 1] - radius < n)
    ok &= radius > 0.35
    if not camera.ortho:
        ok &= (depth > NEAR_M) & (depth < FAR_M)
    index = np.flatnonzero(ok)
    return index, uv[index], radius[index]


def _order(
    prisms: S.Prisms, trees: S.Trees, geo: Geometry, camera: Camera, parts: np.ndarray, crowns: np.ndarray
) -> Iterator[tuple[int, int]]:
    """(kind, index) pairs far to near: kind 0 = building part, 1 = tree."""
    group = prisms.group[parts]
    tree_centre = np.column_stack([trees.xy[crowns], trees.top[crowns] - trees.radius[crowns]])
    if camera.ortho:
        first = np.concatenate([geo.group_top[group], trees.top[crowns]])
        last = np.concatenate([prisms.z1[parts], np.zeros(len(crowns))])
    else:
        C = camera.position
        first = -np.concatenate(
            [np.linalg.norm(geo.group_centre[group] - C, axis=1), np.linalg.norm(tree_centre - C, axis=1)]
        )
        last = -np.concatenate([np.linalg.norm(geo.centre[parts] - C, axis=1), np.zeros(len(crowns))])
    uid = np.concatenate([group, len(geo.group_top) + crowns])
    z0 = np.concatenate([prisms.z0[parts], np.zeros(len(crowns))])
    order = np.lexsort((last, z0, uid, first))
    kinds = np.concatenate([np.zeros(len(parts), np.int64), np.ones(len(crowns), np.int64)])
    return zip(kinds[order], np.concatenate([parts, crowns])[order], strict=True)


def _wall_calls(seen: _SeenPrisms) -> dict[int, list[WallCall]]:
    """part -> [(wall quad, colour, window quads, glass colour)], camera-facing walls far to near."""
    prisms, geo, shading, base, top, fog = seen.prisms, seen.geo, seen.shading, seen.base, seen.top, seen.fog
    C = seen.camera.position
    visible = np.zeros(len(prisms), bool)
    visible[seen.parts] = True
    v = np.flatnonzero(visible[geo.part_of])
    v = v[(((C[:2] - prisms.verts[v]) * geo.normals[v]).sum(axis=1) > 0) & ~prisms.hidden[v]]
    if not len(v):
        return {}
    w, p = geo.following[v], geo.part_of[v]
    order = np.lexsort((-np.linalg.norm((prisms.verts[v] + prisms.verts[w]) / 2 - C[:2], axis=1), p))
    v, w, p = v[order], w[order], p[order]
    shade = shading.shade(geo.normals[v])
    colours = shading.colours(prisms.wall[p], shade, fog[p])
    glass = shading.colours(GLASS + 0.25 * prisms.wall[p], shade, fog[p])
    quads = (np.stack([base[v], base[w], top[w], top[v]], axis=1) - 0.5).reshape(len(v), 8).tolist()
    windows = _window_quads(seen, v, w, p)
    calls: dict[int, list[WallCall]] = {}
    for k, part in enumerate(p.tolist()):
        calls.setdefault(part, []).append((quads[k], colours[k], windows[k], glass[k]))
    return calls


def _window_quads(seen: _SeenPrisms, v: np.ndarray, w: np.ndarray, p: np.ndarray) -> list[list[list[float]]]:
    """Per wall (from vertex ``v`` to ``w`` of part ``p``), one glass band per storey, when a storey is at
    least 5 (supersampled) pixels tall."""
    prisms, base, top = seen.prisms, seen.base, seen.top
    storeys = ((prisms.z1[p] - prisms.z0[p] + 0.3) // S.STOREY_M).astype(int)
    tall = np.linalg.norm(top[v] - base[v], axis=1)
    counts = np.where((storeys >= 1) & ~prisms.ridge[p] & (tall >= 5 * storeys), storeys, 0)
    total = int(counts.sum())
    if not total:
        return [[] for _ in range(len(v))]
    wall = np.repeat(np.arange(len(v)), counts)
    storey = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    lo = prisms.z0[p][wall] + storey * S.STOREY_M + 1.0
    hi = np.minimum(lo + 1.3, prisms.z1[p][wall] - 0.3)
    p0 = prisms.verts[v][wall]
    along = prisms.verts[w][wall] - p0
    corners = np.empty((total, 4, 3))
    for c, (t, z) in enumerate(((0.07, lo), (0.93, lo), (0.93, hi), (0.07, hi))):
        corners[:, c, :2] = p0 + t * along
        corners[:, c, 2] = z
    uv, _ = seen.camera.project(corners.reshape(-1, 3))
    flat = (uv - 0.5).reshape(total, 8).tolist()
    ends = np.cumsum(counts).tolist()
    return [flat[e - n : e] for e, n in zip(ends, counts.tolist(), strict=True)]


def _roof_calls(seen: _SeenPrisms) -> dict[int, list[DrawCall]]:
    """part -> [(roof polygon, colour)]: flat roofs whole, pitched-looking ones as two lit halves."""
    prisms, camera, parts, fog = seen.prisms, seen.camera, seen.parts, seen.fog
    if not camera.ortho:
        parts = parts[camera.position[2] > prisms.z1[parts]]  # a roof above the camera is not seen
    colours = seen.shading.colours(prisms.roof[parts].astype(np.float64), np.ones(len(parts)), fog[parts])
    xy = seen.top - 0.5
    calls = {}
    for part, colour in zip(parts.tolist(), colours, strict=True):
        s, e = prisms.start[part], prisms.start[part + 1]
        if prisms.ridge[part] and e - s == 4:
            calls[part] = _ridge_roof(seen, part)
        else:
            calls[part] = [(xy[s:e].ravel().tolist(), colour)]
    return calls


def _ridge_roof(seen: _SeenPrisms, p: int) -> list[DrawCall]:
    """Part ``p``'s roof as two halves either side of its long axis, each lit as a 30° slope facing out."""
    prisms, shading, fog = seen.prisms, seen.shading, seen.fog[p]
    v = prisms.verts[prisms.start[p] : prisms.start[p] + 4]
    if np.linalg.norm(v[1] - v[0]) < np.linalg.norm(v[2] - v[1]):
        v = np.roll(v, -1, axis=0)  # v0 -> v1 is now a long side
    m12, m30 = (v[1] + v[2]) / 2, (v[3] + v[0]) / 2
    halves = np.stack([np.stack([v[0], v[1], m12, m30]), np.stack([m30, m12, v[2], v[3]])])
    out = halves.mean(axis=1) - (m12 + m30) / 2
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-9)
    normals = np.column_stack([0.5 * out, np.full(2, 0.866)])
    colours = shading.colours(
        np.tile(prisms.roof[p].astype(np.float64), (2, 1)), shading.shade(normals), np.full(2, fog)
    )
    corners = np.concatenate([halves.reshape(8, 2), np.full((8, 1), prisms.z1[p])], axis=1)
    uv, _ = seen.camera.project(corners)
    return list(zip((uv - 0.5).reshape(2, 8).tolist(), colours, strict=True))


def _tree_calls(
    trees: S.Trees, camera: Camera, shading: _Shading, crowns: np.ndarray, uv: np.ndarray, radius: np.ndarray
) -> dict[int, list[DrawCall]]:
    """tree -> [(ellipse box, colour)]: the crown, and a lit cap towards the sun on crowns big enough."""
    centre = np.column_stack([trees.xy[crowns], trees.top[crowns] - trees.radius[crowns]])
    lit_uv, _ = camera.project(centre + 0.35 * trees.radius[crowns, None] * shading.sun)
    fog = shading.fog(centre)
    rgb = trees.colour[crowns].astype(np.float64)
    dark = shading.colours(rgb, np.full(len(crowns), 0.82), fog)
    lit = shading.colours(rgb, np.full(len(crowns), 1.12), fog)
    r = radius[:, None]
    boxes = np.concatenate([uv - 0.5 - r, uv - 0.5 + r], axis=1).tolist()
    caps = np.concatenate([lit_uv - 0.5 - 0.6 * r, lit_uv - 0.5 + 0.6 * r], axis=1).tolist()
    calls = {}
    for k, t in enumerate(crowns.tolist()):
        calls[t] = [(boxes[k], dark[k]), (caps[k], lit[k])] if radius[k] >= 2.0 else [(boxes[k], dark[k])]
    return calls
