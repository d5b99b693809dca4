"""Every positioned item of a large gallery in memory, in one metric plane, hashed by square cells: the
states of a live track over it (`locate.states.LargeGallery`) are the items of the cells around the frame's
candidates and the belief's support, found without a query to the gallery's table or a projection per
frame.

Memory: 44 bytes an item (lat, lon and plane metres as float64, the cell order as int32, about one
occupied cell for two items at a 35 m stride): 44 MB at 1M items, 440 MB at 10M; read and projected once
when the gallery is loaded (about 4 s per million items on a 2-core machine).
"""

from __future__ import annotations

import math

import numpy as np

from index.errors import IndexConfigError
from index.gallery import GalleryIndex
from locate.grid import NeighbourGrid, cell_keys, concatenated_ranges
from locate.plane import Plane

SPACING_SAMPLE = 500  # items whose nearest neighbour measures the gallery's stride
MAX_SPACING_M = 400.0  # ... looked for this far
CELL_M = 50.0  # side of the hash cells: a window of margin m is the cells within ceil(m / CELL_M) of its own


class GalleryPlaces:
    """The positions of a gallery's items by id (lat, lon and east, north metres in the plane around
    `centre`; NaN for an item without one), and the items of each cell of side `cell_m`."""

    def __init__(
        self,
        ids: np.ndarray,
        latlon: np.ndarray,
        size: int,
        centre: tuple[float, float],
        cell_m: float = CELL_M,
    ) -> None:
        """`ids` [n] (< `size`) of the positioned items, `latlon` [n, 2] their positions."""
        self.plane, self.cell_m = Plane(np.zeros((0, 2)), centre), cell_m
        self.latlon = np.full((size, 2), np.nan)
        self.metres = np.full((size, 2), np.nan)
        self.latlon[ids], self.metres[ids] = latlon, self.plane.from_latlon(latlon)
        keys = cell_keys(np.floor(self.metres[ids] / cell_m).astype(np.int64))
        order = np.argsort(keys, kind="stable")
        self.order = ids[order].astype(np.int32 if size < 2**31 else np.int64)  # ids, cell by cell
        self.keys, starts = np.unique(keys[order], return_index=True)  # occupied cells, where each starts
        self.starts = np.append(starts, len(order)).astype(np.int64)

    @classmethod
    def of(cls, index: GalleryIndex) -> GalleryPlaces:
        """The positioned items of an open index, in the plane around the middle of their extent
        (IndexConfigError when none has a position)."""
        ids, latlon = index.table.all_positions()
        if not len(ids):
            raise IndexConfigError("no gallery item has a position: nothing to track over")
        low, high = latlon.min(axis=0), latlon.max(axis=0)
        return cls(ids, latlon, len(index), (float(low[0] + high[0]) / 2, float(low[1] + high[1]) / 2))

    @property
    def centre(self) -> tuple[float, float]:
        return self.plane.centre

    def ids_near(self, points: np.ndarray, margin_m: float) -> np.ndarray:
        """Sorted ids of the items in the cells within ceil(margin_m / cell_m) cells (along each axis) of
        the cells of `points` ([n, 2] east, north metres): every item within margin_m of a point, and some
        up to (ceil(margin_m / cell_m) + 1) cells away."""
        if not len(points):
            return np.zeros(0, np.int64)
        cells = np.floor(np.asarray(points) / self.cell_m).astype(np.int64)
        _, first = np.unique(cell_keys(cells), return_index=True)
        span = np.arange(-math.ceil(margin_m / self.cell_m), math.ceil(margin_m / self.cell_m) + 1)
        offsets = np.stack(np.meshgrid(span, span, indexing="ij"), axis=-1).reshape(-1, 2)
        wanted = np.unique(cell_keys(cells[first][:, None, :] + offsets[None]).reshape(-1))
        at = np.searchsorted(self.keys, wanted)
        at = at[(at < len(self.keys)) & (self.keys[np.minimum(at, len(self.keys) - 1)] == wanted)]
        starts, counts = self.starts[at], self.starts[at + 1] - self.starts[at]
        return np.sort(self.order[concatenated_ranges(starts, counts)]).astype(np.int64)

    def spacing_m(self) -> float:
        """The gallery's stride: the median distance from SPACING_SAMPLE items spread over the ids to their
        nearest other item (MAX_SPACING_M when none has one that close)."""
        ids = self.order[
            np.linspace(0, len(self.order) - 1, min(SPACING_SAMPLE, len(self.order))).astype(int)
        ]
        sample = self.metres[ids]
        near = self.ids_near(sample, MAX_SPACING_M)
        rows, cols, d = NeighbourGrid(self.metres[near], MAX_SPACING_M).pairs(sample)
        apart = near[cols] != ids[rows]
        nearest = np.full(len(ids), np.inf)
        np.minimum.at(nearest, rows[apart], d[apart])
        found = nearest[np.isfinite(nearest)]
        return float(np.median(found)) if len(found) else MAX_SPACING_M
