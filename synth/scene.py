"""Containers shared by the world builders, the ground painter and the renderer.

Everything with a height is vector data (prisms for buildings, spheres for tree crowns) so the renderer can
extrude it for any camera; everything flat is painted once into the ground raster.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from PIL import Image

RGB = tuple[int, int, int]
# Ground materials of the painted raster (indices into paint.MATERIALS).
BASE, GRASS, LAWN, DRY, PAVING, SIDEWALK, ASPHALT, PARKING, WATER, FOOTPRINT = range(10)
SAND, TRACK, PITCH, GRAVEL, DIRT = range(10, 15)


@dataclass
class Prisms:
    """Building parts: vertical prisms from ``z0`` to ``z1`` over counter-clockwise footprints.

    Part ``p`` owns ``verts[start[p]:start[p + 1]]``; ``hidden[k]`` marks the wall from vertex ``k`` to the
    next one as internal (shared with another part of the same building), so it is never drawn. Parts of
    one building share ``group``; ``ridge`` parts are drawn with a two-tone (pitched-looking) roof.
    """

    verts: np.ndarray
    start: np.ndarray
    z0: np.ndarray
    z1: np.ndarray
    group: np.ndarray
    roof: np.ndarray
    wall: np.ndarray
    ridge: np.ndarray
    hidden: np.ndarray

    def __len__(self) -> int:
        return len(self.z1)

    def footprint(self, part: int) -> np.ndarray:
        return self.verts[self.start[part] : self.start[part + 1]]

    def with_height_scale(self, scale: float) -> Prisms:
        """The same footprints with every height multiplied by ``scale`` (0 flattens the city)."""
        return Prisms(
            self.verts,
            self.start,
            self.z0 * scale,
            self.z1 * scale,
            self.group,
            self.roof,
            self.wall,
            self.ridge,
            self.hidden,
        )

    def part_of(self) -> np.ndarray:
        """Part index of every vertex."""
        return np.repeat(np.arange(len(self)), np.diff(self.start))

    def following(self) -> np.ndarray:
        """Index of the next vertex of the same part (the other end of the wall starting at each vertex)."""
        part_of = self.part_of()
        index = np.arange(len(self.verts))
        return np.where(index + 1 == self.start[1:][part_of], self.start[:-1][part_of], index + 1)

    def centroids(self) -> np.ndarray:
        """Vertex mean of every part, (P, 2)."""
        counts = np.diff(self.start)
        sums = np.add.reduceat(self.verts, self.start[:-1], axis=0) if len(self) else np.zeros((0, 2))
        return sums / np.maximum(counts, 1)[:, None]


@dataclass
class Trees:
    """Tree crowns as spheres of ``radius`` whose top is at ``top`` metres."""

    xy: np.ndarray
    radius: np.ndarray
    top: np.ndarray
    colour: np.ndarray

    def __len__(self) -> int:
        return len(self.radius)


def empty_prisms() -> Prisms:
    f = np.zeros(0)
    c = np.zeros((0, 3), np.uint8)
    return Prisms(np.zeros((0, 2)), np.zeros(1, np.int64), f, f, np.zeros(0, np.int64), c, c, f > 0, f > 0)


def empty_trees() -> Trees:
    return Trees(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, 3), np.uint8))


@dataclass
class Flat:
    """Flat things to paint, in drawing order: material areas and strokes, then colour overlays."""

    areas: list[tuple[int, np.ndarray]] = field(default_factory=list)
    strokes: list[tuple[int, np.ndarray, float]] = field(default_factory=list)
    lines: list[tuple[RGB, np.ndarray, float]] = field(default_factory=list)  # (k, m, 2) polylines
    shapes: list[tuple[RGB, np.ndarray]] = field(default_factory=list)
    car_shapes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 2)))  # bodies, glass, roofs
    car_colours: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    car_bodies: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 2)))  # for their shadows


class PrismBuilder:
    """Accumulates building parts as Python lists; ``build()`` packs them into :class:`Prisms`."""

    def __init__(self) -> None:
        self.parts: list[np.ndarray] = []
        self.meta: list[tuple[float, float, int, RGB, RGB, bool]] = []  # z0, z1, group, roof, wall, ridge
        self.groups = 0

    def add_building(
        self,
        parts: list[np.ndarray],
        height: float,
        roof: RGB,
        wall: RGB,
        ridge: bool = False,
    ) -> int:
        """A building of ground-standing ``parts`` of one ``height``; returns its group."""
        group = self.groups
        self.groups += 1
        for poly in parts:
            self.parts.append(np.asarray(poly, dtype=np.float64))
            self.meta.append((0.0, height, group, roof, wall, ridge))
        return group

    def add_part(self, poly: np.ndarray, group: int, z0: float, z1: float, roof: RGB, wall: RGB) -> None:
        """A box standing on a roof at ``z0`` (rooftop unit, tower on a podium): drawn after its building."""
        self.parts.append(np.asarray(poly, dtype=np.float64))
        self.meta.append((z0, z1, group, roof, wall, False))

    def build(self) -> Prisms:
        if not self.parts:
            return empty_prisms()
        counts = [len(p) for p in self.parts]
        start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        z0, z1, group, roof, wall, ridge = (list(c) for c in zip(*self.meta, strict=True))
        verts = np.concatenate(self.parts)
        prisms = Prisms(
            verts,
            start,
            np.array(z0),
            np.array(z1),
            np.array(group, np.int64),
            np.array(roof, np.uint8),
            np.array(wall, np.uint8),
            np.array(ridge, bool),
            np.zeros(len(verts), bool),
        )
        prisms.hidden = _internal_walls(prisms)
        return prisms


def point_in_polygon(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd test of ``points`` (N, 2) against a closed-by-convention ring ``poly`` (K, 2)."""
    x, y = points[:, 0:1], points[:, 1:2]
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return np.count_nonzero(crosses & (x < x_at), axis=1) % 2 == 1


def _internal_walls(prisms: Prisms) -> np.ndarray:
    """Walls whose outside lies inside another ground-level part of the same building."""
    hidden = np.zeros(len(prisms.verts), bool)
    ground = prisms.z0 == 0
    groups, counts = np.unique(prisms.group[ground], return_counts=True)
    for g in groups[counts > 1]:
        parts = np.flatnonzero(ground & (prisms.group == g))
        for p in parts:
            poly = prisms.footprint(p)
            edge = np.roll(poly, -1, axis=0) - poly
            normal = np.stack([edge[:, 1], -edge[:, 0]], axis=1)
            normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
            probe = poly + 0.5 * edge + 0.05 * normal
            inside = np.zeros(len(poly), bool)
            for q in parts:
                if q != p:
                    inside |= point_in_polygon(probe, prisms.footprint(q))
            hidden[prisms.start[p] : prisms.start[p + 1]] = inside
    return hidden


# Sizes every world shares (metres).
TILE_FOOTPRINT_M = 140.0  # side of a satellite tile on the ground, like University-1652's ~120-180 m
TEXTURE_RES_M = 0.5  # ground raster resolution
VIEW_RADIUS_M = 450.0  # drone views see (and geotiff patches cover) this far around the target
STOREY_M = 3.2


class SynthError(ValueError):
    """A request the generator cannot satisfy (bad argument, unusable world raster); one-line message."""


@dataclass(frozen=True)
class Location:
    """One place of the benchmark: the target's ground position and its roof height (metres)."""

    id: str
    split: str  # train, test or distractor
    east: float
    north: float
    target_top: float


@dataclass
class GroundPatch:
    """A north-up ground raster and its pyramid: ``levels[k]`` has ``res * 2**k`` metres per pixel."""

    levels: tuple[Image.Image, ...]
    west: float
    north: float
    res: float
    fill: RGB

    @classmethod
    def from_image(
        cls,
        image: Image.Image,
        west: float,
        north: float,
        res: float,
        fill: RGB | None = None,
        depth: int = 5,
    ) -> GroundPatch:
        """The patch of ``image`` (north-west corner at ``west``, ``north``; ``res`` metres per pixel), with
        up to ``depth`` pyramid levels; ``fill`` (default: the image's mean colour) shows beyond its edge."""
        levels = [image]
        while len(levels) < depth and min(levels[-1].size) >= 8:
            levels.append(levels[-1].reduce(2))  # box filter aligned on pixel 0: level k pixel = 2**k texels
        if fill is None:
            fill = tuple(int(v) for v in np.asarray(levels[-1]).reshape(-1, 3).mean(axis=0))
        return cls(tuple(levels), west, north, res, fill)
