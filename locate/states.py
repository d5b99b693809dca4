"""The states a flight is tracked over, shared by recorded flights (`locate.flight`) and live tracks
(`locate.live`): every positioned item of a gallery, with its descriptor and its place in a metric plane.

The grid filter (`locate.grid`) holds a belief over all of them, so the gallery is bounded (`MAX_STATES`).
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

MAX_STATES = 50_000  # the filter holds every positioned gallery vector in memory (50k x 1536-d: 300 MB)
STATE_SIGMA_M = 20.0  # a verified fix's spread over the grid filter's states (about half the tile stride)


@dataclass(frozen=True)
class GalleryStates:
    ids: np.ndarray  # [N] gallery ids of the positioned items
    latlon: np.ndarray  # [N, 2]
    vectors: np.ndarray  # [N, dim] float32 unit descriptors, C-contiguous
    records: dict[int, GalleryRecord]  # by gallery id
    local_features: dict[str, LocalFeatureStore] = field(default_factory=dict)  # the index's, by matcher

    @classmethod
    def of(cls, index: GalleryIndex) -> GalleryStates:
        """The positioned items of an open gallery index (IndexConfigError when there are too many or
        none)."""
        if len(index) > MAX_STATES:
            raise IndexConfigError(
                f"the gallery has {len(index)} items; the flight filter holds at most {MAX_STATES}"
            )
        records = index.table.records(list(range(len(index))))
        ids = np.array([i for i, r in records.items() if r.has_position], dtype=np.int64)
        if not len(ids):
            raise IndexConfigError("no gallery item has a position: nothing to track over")
        latlon = np.array([[records[i].lat, records[i].lon] for i in ids])
        vectors = index.vectors(ids)
        return cls(ids, latlon, vectors, {int(i): records[int(i)] for i in ids}, index.local_features)

    def __len__(self) -> int:
        return len(self.ids)

    @cached_property
    def plane(self) -> Plane:
        """The local metric plane of the states (`plane.states`: their east, north metres)."""
        return Plane(self.latlon)

    @cached_property
    def spacing_m(self) -> float:
        return self.plane.spacing_m

    def scores(self, descriptors: np.ndarray) -> np.ndarray:
        """Cosine scores [frames, N] (or [N] for one descriptor) of unit descriptors against every state."""
        descriptors = np.asarray(descriptors, dtype=np.float32)
        return self.vectors @ descriptors if descriptors.ndim == 1 else descriptors @ self.vectors.T
