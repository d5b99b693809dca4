"""The states a flight is tracked over, shared by recorded flights (`locate.flight`) and live tracks
(`locate.live`): positioned items of a gallery, with their descriptors and their places in a metric plane.

Up to `MAX_STATES` positioned items, the states are all of them. A larger gallery (a province of 10M tiles)
is tracked over a sparse set that does not grow with it: the items within `WINDOW_M` of each frame's
`FRAME_CANDIDATES` best retrieval hits (an ANN search and R*Tree lookups), so that the flight's corridor
and its look-alikes are states and the rest of the gallery is not.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from index.errors import IndexConfigError
from index.gallery import GalleryIndex
from index.local_features import LocalFeatureStore
from index.records import GalleryRecord
from index.store import near_in_rows
from locate.plane import Plane

MAX_STATES = 50_000  # tracked over all its items up to this (50k x 1536-d: 300 MB); beyond: sparse
FRAME_CANDIDATES = 10  # a large gallery's states: each frame's best hits ...
WINDOW_M = 150.0  # ... and every item within this distance of each
WINDOW_CACHE = 4096  # windows a large gallery keeps (a few hundred ids each)
CELL_BLOCK = 4  # a belief's cell windows are answered from R*Tree rows read a block of 4 x 4 cells at a time
BLOCK_CACHE = 512  # blocks a large gallery keeps (the rows of a 600 m square and its margin: ~1,000 each)
METRES_PER_DEGREE = 111_320.0
STATE_SIGMA_M = 20.0  # a verified fix's spread over the grid filter's states (about half the tile stride)


class LazyRecords(Mapping[int, GalleryRecord]):
    """The records of a large gallery's states, read from its table when first asked for (verification
    asks for a few per frame; decoding every state's footprint each frame cost more than the filter)."""

    def __init__(self, index: GalleryIndex, ids: np.ndarray) -> None:
        self.index, self.ids = index, ids
        self._read: dict[int, GalleryRecord] = {}

    def __getitem__(self, item: int) -> GalleryRecord:
        if item not in self._read:
            at = np.searchsorted(self.ids, item)
            if at >= len(self.ids) or self.ids[at] != item:
                raise KeyError(item)
            self._read.update(self.index.table.records([int(item)]))
        return self._read[item]

    def __iter__(self) -> Iterator[int]:
        return (int(i) for i in self.ids)

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True)
class GalleryStates:
    ids: np.ndarray  # [N] sorted gallery ids of the positioned items
    latlon: np.ndarray  # [N, 2]
    vectors: np.ndarray  # [N, dim] float32 unit descriptors, C-contiguous
    records: Mapping[int, GalleryRecord]  # by gallery id
    local_features: dict[str, LocalFeatureStore] = field(default_factory=dict)  # the index's, by matcher
    centre: tuple[float, float] | None = None  # of the metric plane (default: the states' mean)
    known_spacing_m: float | None = None  # the gallery's stride when known (else measured on the states)
    known_plane: Plane | None = None  # the plane with the states in it, when carried from earlier states

    @classmethod
    def of(
        cls, index: GalleryIndex, ids: np.ndarray | None = None, centre: tuple[float, float] | None = None
    ) -> GalleryStates:
        """The positioned items of an open gallery index, or of `ids` of it (IndexConfigError when there
        are too many or none), in the plane around `centre` (default: their mean position)."""
        if ids is not None:
            return cls.following(None, index, ids, centre)
        if len(index) > MAX_STATES:
            raise IndexConfigError(
                f"the gallery has {len(index)} items; the flight filter holds at most {MAX_STATES}"
            )
        records = index.table.records(list(range(len(index))))
        ids = np.array([i for i in range(len(index)) if i in records and records[i].has_position], np.int64)
        if not len(ids):
            raise IndexConfigError("no gallery item has a position: nothing to track over")
        latlon = np.array([[records[i].lat, records[i].lon] for i in ids])
        records = {int(i): records[int(i)] for i in ids}
        return cls(ids, latlon, index.vectors(ids), records, index.local_features, centre)

    @classmethod
    def following(
        cls,
        previous: GalleryStates | None,
        index: GalleryIndex,
        ids: np.ndarray,
        centre: tuple[float, float] | None = None,
        spacing_m: float | None = None,
    ) -> GalleryStates:
        """The positioned items among `ids`, their positions and descriptors taken from `previous` where
        it holds them and read for the others only (a live track's states move a little each frame); in
        the same plane as `previous` (the same `centre`), so are their metres."""
        ids = np.unique(np.asarray(ids, dtype=np.int64))
        held = previous.rows_of(ids) if previous is not None else np.full(len(ids), -1)
        fresh_ids, fresh_latlon = index.table.positions(ids[held < 0])
        kept = ids[held >= 0]
        all_ids = np.union1d(kept, fresh_ids)  # sorted: the positioned among ids
        if not len(all_ids):
            raise IndexConfigError("no gallery item has a position: nothing to track over")
        at_fresh = np.searchsorted(all_ids, fresh_ids)
        source = np.zeros(len(all_ids), dtype=np.int64)  # the row in `previous` of each held state
        source[np.searchsorted(all_ids, kept)] = held[held >= 0]
        if len(kept):  # one gather of the held rows (the fresh ones' places filled after): one pass
            latlon, vectors = previous.latlon[source], previous.vectors.take(source, axis=0)
        else:
            latlon = np.empty((len(all_ids), 2))
            vectors = np.empty((len(all_ids), index.dim), dtype=np.float32)
        latlon[at_fresh], vectors[at_fresh] = fresh_latlon, index.vectors(fresh_ids)
        plane = None
        if len(kept) and centre is not None and previous.centre == centre:  # the held states' metres kept
            metres = previous.plane.states[source]
            plane = Plane(latlon, centre, metres)
            metres[at_fresh] = plane.from_latlon(fresh_latlon)
        records = LazyRecords(index, all_ids)
        return cls(all_ids, latlon, vectors, records, index.local_features, centre, spacing_m, plane)

    @classmethod
    def for_frames(cls, index: GalleryIndex, descriptors: np.ndarray) -> GalleryStates:
        """The states a recorded flight of these frames' descriptors is tracked over: every positioned
        item of a gallery up to MAX_STATES, else the sparse set around the frames' candidates."""
        if len(index) <= MAX_STATES:
            return cls.of(index)
        return cls.of(index, ids_around_candidates(index, descriptors))

    def __len__(self) -> int:
        return len(self.ids)

    @cached_property
    def plane(self) -> Plane:
        """The local metric plane of the states (`plane.states`: their east, north metres)."""
        return self.known_plane if self.known_plane is not None else Plane(self.latlon, self.centre)

    @cached_property
    def spacing_m(self) -> float:
        return self.known_spacing_m if self.known_spacing_m is not None else self.plane.spacing_m

    def rows_of(self, ids: np.ndarray) -> np.ndarray:
        """The row of each of `ids` among the states, -1 where it is not one."""
        if not len(self.ids):
            return np.full(len(ids), -1)
        at = np.minimum(np.searchsorted(self.ids, ids), len(self.ids) - 1)
        return np.where(self.ids[at] == ids, at, -1)

    def scores(self, descriptors: np.ndarray) -> np.ndarray:
        """Cosine scores [frames, N] (or [N] for one descriptor) of unit descriptors against every state."""
        descriptors = np.asarray(descriptors, dtype=np.float32)
        return self.vectors @ descriptors if descriptors.ndim == 1 else descriptors @ self.vectors.T


def ids_around_candidates(
    index: GalleryIndex, descriptors: np.ndarray, k: int = FRAME_CANDIDATES, window_m: float = WINDOW_M
) -> np.ndarray:
    """Sorted ids of the items within `window_m` of any of the frames' top-k hits (each looked up once)."""
    hits = index.search(np.atleast_2d(descriptors), k)
    centres = {h.id: h.record for frame in hits for h in frame if h.record.has_position}
    found: set[int] = set()
    for record in centres.values():
        found.update(index.table.ids_near(record.lat, record.lon, window_m))
    return np.array(sorted(found), dtype=np.int64)


class LargeGallery:
    """A gallery too large to hold as states (more than MAX_STATES positioned items), as live tracks
    use it: each frame's states are looked up around its candidates and the track's belief
    (`ids_around`), in one plane centred on the gallery, so coordinates do not move with the states."""

    def __init__(self, index: GalleryIndex) -> None:
        bounds = index.table.bounds()
        if bounds is None:
            raise IndexConfigError("no gallery item has a position: nothing to track over")
        west, south, east, north = bounds
        self.index, self.centre = index, ((south + north) / 2, (west + east) / 2)
        self._spacing_m: float | None = None
        self._windows: dict[tuple, np.ndarray] = {}  # ids near a hit or a belief cell, by key
        self._blocks: dict[tuple[int, int], np.ndarray | None] = {}  # R*Tree rows of a block of cells
        self._lock = threading.Lock()  # the tracks of a server share the windows

    def __len__(self) -> int:
        return len(self.index)

    def ids_around(self, descriptor: np.ndarray, support: np.ndarray) -> np.ndarray:
        """Sorted ids of the items within WINDOW_M of the frame's candidates and within 1.5 WINDOW_M of
        the centres of the WINDOW_M cells that `support` ([n, 2] lat, lon: where the belief holds its
        mass) occupies. Each window is looked up once and kept (the same hits and cells come back frame
        after frame); the windows of cells are answered from the R*Tree rows of their block of
        CELL_BLOCK x CELL_BLOCK cells, read once (the windows overlap: each item is read once, not once
        per window, and the support's next cells mostly fall in blocks already read)."""
        hits = self.index.search(np.atleast_2d(descriptor), FRAME_CANDIDATES)[0]
        windows = [
            self._window(("hit", h.id), h.record.lat, h.record.lon, WINDOW_M)
            for h in hits
            if h.record.has_position
        ]
        cells, centres = _cells(support, WINDOW_M)
        with self._lock:
            known = [self._windows.get(("cell", *cell)) for cell in cells]
        for i in (i for i, found in enumerate(known) if found is None):
            rows = self._block_rows((cells[i][0] // CELL_BLOCK, cells[i][1] // CELL_BLOCK))
            lat, lon = centres[i]
            if rows is None:  # across the antimeridian or around a pole
                ids = np.array(self.index.table.ids_near(lat, lon, 1.5 * WINDOW_M), np.int64)
            else:
                ids = near_in_rows(rows, float(lat), float(lon), 1.5 * WINDOW_M)
            known[i] = self._keep(("cell", *cells[i]), ids)
        return np.unique(np.concatenate([np.zeros(0, np.int64), *windows, *known]))

    def _block_rows(self, block: tuple[int, int]) -> np.ndarray | None:
        """The R*Tree rows that answer the window of any cell of a block of CELL_BLOCK x CELL_BLOCK cells,
        read once and kept (a belief's support moves a few cells a frame: its new cells fall in the blocks
        it was in); None where a window's box is split (`GalleryTable.rows_around`)."""
        with self._lock:
            if block in self._blocks:
                return self._blocks[block]
        span = np.arange(CELL_BLOCK)
        cells = np.stack(np.meshgrid(block[0] * CELL_BLOCK + span, block[1] * CELL_BLOCK + span), -1)
        rows = self.index.table.rows_around(_cell_centres(cells.reshape(-1, 2), WINDOW_M), 1.5 * WINDOW_M)
        with self._lock:
            if len(self._blocks) >= BLOCK_CACHE:
                self._blocks.pop(next(iter(self._blocks)))
            self._blocks[block] = rows
        return rows

    def _window(self, key: tuple, lat: float, lon: float, radius_m: float) -> np.ndarray:
        with self._lock:
            found = self._windows.get(key)
        if found is None:
            found = self._keep(key, np.array(self.index.table.ids_near(lat, lon, radius_m), dtype=np.int64))
        return found

    def _keep(self, key: tuple, ids: np.ndarray) -> np.ndarray:
        with self._lock:
            if len(self._windows) >= WINDOW_CACHE:
                self._windows.pop(next(iter(self._windows)))
            self._windows[key] = ids
        return ids

    def states(self, ids: np.ndarray, previous: GalleryStates | None = None) -> GalleryStates:
        """The states `ids` in the gallery's plane, reusing what `previous` holds of them; the gallery's
        stride is measured once, on the first states."""
        states = GalleryStates.following(previous, self.index, ids, self.centre, self._spacing_m)
        if self._spacing_m is None:
            self._spacing_m = states.spacing_m  # the same for every track: a race only repeats it
        return states


def _cells(latlon: np.ndarray, cell_m: float) -> tuple[list[tuple[int, int]], np.ndarray]:
    """The cells of side cell_m (degrees scaled at each latitude) that positions [n, 2] (lat, lon) occupy,
    and their centres: the places to look up around a belief's support without a lookup per state."""
    if not len(latlon):
        return [], np.zeros((0, 2))
    per_degree = METRES_PER_DEGREE / cell_m
    rows = np.floor(latlon[:, 0] * per_degree)
    cols = np.floor(latlon[:, 1] * per_degree * np.cos(np.radians(latlon[:, 0])))
    cells = np.unique(np.stack([rows, cols], axis=1), axis=0)
    return [(int(r), int(c)) for r, c in cells], _cell_centres(cells, cell_m)


def _cell_centres(cells: np.ndarray, cell_m: float) -> np.ndarray:
    """[n, 2] (lat, lon) of the centres of `_cells`' cells [n, 2] (row, column)."""
    per_degree = METRES_PER_DEGREE / cell_m
    lat = (cells[:, 0] + 0.5) / per_degree
    lon = (cells[:, 1] + 0.5) / (per_degree * np.cos(np.radians(lat)))
    return np.stack([lat, lon], axis=1)
