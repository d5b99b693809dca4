"""The states a flight is tracked over, shared by recorded flights (`locate.flight`) and live tracks
(`locate.live`): positioned items of a gallery, with their descriptors and their places in a metric plane.

Up to `MAX_STATES` positioned items, the states are all of them. A larger gallery (a province of 10M tiles)
is tracked over a sparse set that does not grow with it: the items within `WINDOW_M` of each frame's
`FRAME_CANDIDATES` best retrieval hits (an ANN search and R*Tree lookups), so that the flight's corridor
and its look-alikes are states and the rest of the gallery is not.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from index.errors import IndexConfigError
from index.gallery import GalleryIndex
from index.local_features import LocalFeatureStore
from index.records import GalleryRecord
from locate.plane import Plane

MAX_STATES = 50_000  # tracked over all its items up to this (50k x 1536-d: 300 MB); beyond: sparse
FRAME_CANDIDATES = 10  # a large gallery's states: each frame's best hits ...
WINDOW_M = 250.0  # ... and every item within this distance of each
STATE_SIGMA_M = 20.0  # a verified fix's spread over the grid filter's states (about half the tile stride)


@dataclass(frozen=True)
class GalleryStates:
    ids: np.ndarray  # [N] gallery ids of the positioned items
    latlon: np.ndarray  # [N, 2]
    vectors: np.ndarray  # [N, dim] float32 unit descriptors, C-contiguous
    records: dict[int, GalleryRecord]  # by gallery id
    local_features: dict[str, LocalFeatureStore] = field(default_factory=dict)  # the index's, by matcher
    centre: tuple[float, float] | None = None  # of the metric plane (default: the states' mean)

    @classmethod
    def of(
        cls, index: GalleryIndex, ids: np.ndarray | None = None, centre: tuple[float, float] | None = None
    ) -> GalleryStates:
        """The positioned items of an open gallery index, or of `ids` of it (IndexConfigError when there
        are too many or none), in the plane around `centre` (default: their mean position)."""
        if ids is None and len(index) > MAX_STATES:
            raise IndexConfigError(
                f"the gallery has {len(index)} items; the flight filter holds at most {MAX_STATES}"
            )
        wanted = range(len(index)) if ids is None else [int(i) for i in ids]
        records = index.table.records(list(wanted))
        ids = np.array([i for i in wanted if i in records and records[i].has_position], dtype=np.int64)
        if not len(ids):
            raise IndexConfigError("no gallery item has a position: nothing to track over")
        latlon = np.array([[records[i].lat, records[i].lon] for i in ids])
        vectors = index.vectors(ids)
        records = {int(i): records[int(i)] for i in ids}
        return cls(ids, latlon, vectors, records, index.local_features, centre)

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
        return Plane(self.latlon, self.centre)

    @cached_property
    def spacing_m(self) -> float:
        return self.plane.spacing_m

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

    def __len__(self) -> int:
        return len(self.index)

    def ids_around(self, descriptor: np.ndarray, support: np.ndarray) -> np.ndarray:
        """Sorted ids of the items within WINDOW_M of the frame's candidates and of `support` ([n, 2] lat,
        lon: where the belief holds its mass)."""
        ids = set(ids_around_candidates(self.index, descriptor).tolist())
        for lat, lon in _cell_centres(support, WINDOW_M):
            ids.update(self.index.table.ids_near(lat, lon, WINDOW_M * 1.5))
        return np.array(sorted(ids), dtype=np.int64)

    def states(self, ids: np.ndarray) -> GalleryStates:
        return GalleryStates.of(self.index, ids, self.centre)


def _cell_centres(latlon: np.ndarray, cell_m: float) -> np.ndarray:
    """One position per occupied cell of side cell_m (degrees scaled at each latitude): the places to
    look up around a belief's support without a lookup per state."""
    if not len(latlon):
        return latlon
    metres_per_degree = 111_320.0
    cells = np.floor(
        np.stack(
            [
                latlon[:, 0] * metres_per_degree / cell_m,
                latlon[:, 1] * metres_per_degree * np.cos(np.radians(latlon[:, 0])) / cell_m,
            ],
            axis=1,
        )
    )
    _, first = np.unique(cells, axis=0, return_index=True)
    return latlon[np.sort(first)]
