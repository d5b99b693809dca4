"""The states a flight is tracked over, shared by recorded flights (`locate.flight`) and live tracks
(`locate.live`): positioned items of a gallery, with their descriptors and their places in a metric plane.

Up to `MAX_STATES` positioned items, the states are all of them. A larger gallery (a province of 10M tiles)
is tracked over a sparse set that does not grow with it: the items within `WINDOW_M` of each frame's
`FRAME_CANDIDATES` best retrieval hits (an ANN search and R*Tree lookups), so that the flight's corridor
and its look-alikes are states and the rest of the gallery is not. A live track's states over such a
gallery (`LargeGallery`) follow it frame by frame: the items around the frame's hits and the belief's
support, found in memory (`locate.places`).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from index.errors import IndexConfigError
from index.gallery import GalleryIndex
from index.local_features import LocalFeatureStore
from index.records import GalleryRecord
from locate.places import GalleryPlaces
from locate.plane import Plane

MAX_STATES = 50_000  # tracked over all its items up to this (50k x 1536-d: 300 MB); beyond: sparse
FRAME_CANDIDATES = 10  # a large gallery's states: each frame's best hits ...
WINDOW_M = 150.0  # ... and every item within this distance of each
WINDOW_STRIDES = 3  # ... and (live tracks) at least this many of the gallery's strides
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
    known_plane: Plane | None = None  # the plane with the states in it, when already known

    @classmethod
    def of(
        cls, index: GalleryIndex, ids: np.ndarray | None = None, centre: tuple[float, float] | None = None
    ) -> GalleryStates:
        """The positioned items of an open gallery index, or of `ids` of it (IndexConfigError when there
        are too many or none), in the plane around `centre` (default: their mean position)."""
        if ids is not None:
            ids, latlon = index.table.positions(ids)
            if not len(ids):
                raise IndexConfigError("no gallery item has a position: nothing to track over")
            return cls(ids, latlon, index.vectors(ids), LazyRecords(index, ids), index.local_features, centre)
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
    use it: each frame's states are the items around its candidates and the track's belief (`ids_around`),
    found in memory (`locate.places`, read once) in one plane centred on the gallery, so coordinates do not
    move with the states."""

    def __init__(self, index: GalleryIndex) -> None:
        self.index, self.places = index, GalleryPlaces.of(index)
        self.centre, self.spacing_m = self.places.centre, self.places.spacing_m()
        self.window_m = max(WINDOW_M, WINDOW_STRIDES * self.spacing_m)

    def __len__(self) -> int:
        return len(self.index)

    def ids_around(self, descriptor: np.ndarray, support: np.ndarray, margin_m: float) -> np.ndarray:
        """Sorted ids of the items within (at least) `window_m` of the frame's FRAME_CANDIDATES best hits
        and within `margin_m` of `support` ([n, 2] east, north metres in the gallery's plane: the states
        where the belief holds its mass; the margin: as far as it can move in the step): the cells of side
        `locate.places.CELL_M` around them."""
        hits = self.index.search(np.atleast_2d(descriptor), FRAME_CANDIDATES)[0]
        places = self.places.metres[[h.id for h in hits]].reshape(-1, 2)
        around_hits = self.places.ids_near(places[~np.isnan(places[:, 0])], self.window_m)
        return np.union1d(around_hits, self.places.ids_near(support, margin_m))

    def states(self, ids: np.ndarray, previous: GalleryStates | None = None) -> GalleryStates:
        """The states `ids` (sorted, positioned: `ids_around`'s), their descriptors taken from `previous`
        where it holds them and read for the others only (a live track's states move a little each
        frame), their positions from memory. IndexConfigError for no ids (no hit has a position)."""
        if not len(ids):
            raise IndexConfigError("no gallery item near the frame's candidates has a position")
        held = previous.rows_of(ids) if previous is not None else np.full(len(ids), -1)
        fresh = held < 0
        if fresh.all():
            vectors = self.index.vectors(ids)
        else:
            vectors = previous.vectors.take(np.maximum(held, 0), axis=0)
            vectors[fresh] = self.index.vectors(ids[fresh])
        latlon = self.places.latlon[ids]
        plane = Plane(latlon, self.centre, self.places.metres[ids])
        records = LazyRecords(self.index, ids)
        local = self.index.local_features
        return GalleryStates(ids, latlon, vectors, records, local, self.centre, self.spacing_m, plane)
