"""What a query is verified against: a gallery item's pixels, or their local features, and where they lie.

References:
- a GeoTIFF item: its window of the orthomosaic grown by `MARGIN` of the tile on each side (the query's
  centre may lie near the tile's edge), or any square of the orthomosaic around a point (`reference_around`,
  for the frames of a flight around their fused estimate);
- a tile image with a footprint (asa-synth, University-1652-style folders): the image, assumed north-up, on
  the footprint's bounding box in a local plane around the tile's centre.
Items with neither (no footprint, flight records) cannot be verified.

`References` gives a matcher's features of a reference: read from the index's stored set
(`asa-features`, `index.local_features`) when it has one made with the same settings, else the pixels read
and extracted now. With stored features, the reference around a position is the nearest item's window
(what was stored), not a fresh square.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from rasterio.transform import Affine

from index.geotiff import GroundFrame, GroundPatch, ground_window, read_ground
from index.local_features import ItemFeatures, LocalFeatureStore
from index.records import GalleryRecord
from index.vlad import VladCodebook, search_vlad
from locate.plane import local_plane
from locate.verify import LocalFeatures, Matcher, QueryFeatures
from model.images import open_rgb

MARGIN = 0.5  # share of a tile's side added on each side of a GeoTIFF candidate's window


@dataclass(frozen=True)
class Reference:
    features: LocalFeatures  # in the reference's pixels
    frame: GroundFrame  # where those pixels lie


def reference_of(record: GalleryRecord) -> GroundPatch | None:
    """A candidate's pixels and their ground positions, or None when the item cannot be verified."""
    if _geotiff_item(record):
        return read_ground(record.path, float(record.lat), float(record.lon), _half_window_m(record))
    if _tile_item(record):
        image = np.asarray(open_rgb(record.path))
        frame = _north_up_frame(record, image.shape[1], image.shape[0])
        return GroundPatch(image, frame.transform, frame.to_wgs84)
    return None


def frame_of(record: GalleryRecord, size: tuple[int, int]) -> GroundFrame | None:
    """Where the pixels of `reference_of(record)` lie, given their (width, height), without reading them."""
    if _geotiff_item(record):
        return ground_window(record.path, float(record.lat), float(record.lon), _half_window_m(record))[1]
    if _tile_item(record):
        return _north_up_frame(record, *size)
    return None


def reference_around(record: GalleryRecord, lat: float, lon: float, half_m: float) -> GroundPatch | None:
    """The orthomosaic of a GeoTIFF item within `half_m` of (lat, lon); other items: their own pixels."""
    if record.source == "geotiff":
        return read_ground(record.path, lat, lon, half_m)
    return reference_of(record)


def stored_settings(matcher: Matcher) -> dict[str, Any]:
    """What a stored feature set must have been made with to stand in for extracting now."""
    return {"matcher": matcher.name, **matcher.reference_settings, "margin": MARGIN}


def item_features(features: LocalFeatures) -> ItemFeatures:
    """A reference's features as `index.local_features` stores them."""
    frame_points = features.points if features.frame_points is None else features.frame_points
    descriptors = np.zeros((len(features), 0)) if features.descriptors is None else features.descriptors
    return ItemFeatures(
        features.points, frame_points, descriptors.astype(np.float16),
        (features.width, features.height), features.frame_size or (features.width, features.height),
    )  # fmt: skip


class References:
    """One matcher's references of a gallery: stored features where `store` has them (and was made with
    this matcher's settings: `stored_settings`), else pixels read and extracted on the call."""

    def __init__(self, matcher: Matcher, store: LocalFeatureStore | None = None) -> None:
        self.matcher = matcher
        self.mismatch = None  # why a given store is not used
        if store is not None and store.entry.settings != stored_settings(matcher):
            self.mismatch = f"stored {store.name!r} features were made with {store.entry.settings}"
            store = None
        self.store = store

    @property
    def stored(self) -> bool:
        return self.store is not None

    @property
    def has_vlad(self) -> bool:
        """Whether the stored set carries the items' VLADs (`vlad_candidates` can rank the gallery)."""
        return self.store is not None and self.store.vlad is not None

    def vlad_candidates(
        self, query: QueryFeatures, k: int, allowed: Sequence[int] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The `k` gallery ids (best first) whose stored VLAD is closest to the query's at any orientation
        it was extracted at (`index.vlad.search_vlad`), and their cosines; only `allowed` ids when given."""
        if not self.has_vlad:
            raise ValueError("no stored VLAD vectors for this matcher (run asa-features)")
        return search_vlad(
            self.store, self._codebook.describe_many([v.descriptors for v in query.views]), k, allowed
        )

    @cached_property
    def _codebook(self) -> VladCodebook:
        return VladCodebook(np.asarray(self.store.vlad_codebook, np.float32))

    def of(self, record: GalleryRecord, item_id: int | None = None) -> Reference | None:
        """The item's reference (`reference_of`); `item_id` (its gallery id) finds stored features."""
        if self.store is not None and item_id is not None:
            found = self.store.get(item_id)
            if found is None:
                return None
            frame = frame_of(record, found.size)
            return None if frame is None else Reference(self._local(found), frame)
        patch = reference_of(record)
        return None if patch is None else Reference(self.matcher.reference(patch.image), patch.frame)

    def around(
        self, record: GalleryRecord, lat: float, lon: float, half_m: float, item_id: int | None = None
    ) -> Reference | None:
        """The reference around (lat, lon) of the item `record` (the one nearest it): stored features
        give the item's own window, else the orthomosaic's square of `half_m` (`reference_around`)."""
        if self.store is not None and item_id is not None:
            return self.of(record, item_id)
        patch = reference_around(record, lat, lon, half_m)
        return None if patch is None else Reference(self.matcher.reference(patch.image), patch.frame)

    def _local(self, found: ItemFeatures) -> LocalFeatures:
        """Stored rows as the matcher's features: writable float32 copies, not views of the mapped files."""
        return LocalFeatures(
            np.array(found.points, np.float32), found.descriptors.astype(np.float32), *found.size,
            self.matcher.name, 0.0, np.array(found.frame_points, np.float32), found.frame_size,
        )  # fmt: skip


def _geotiff_item(record: GalleryRecord) -> bool:
    return record.source == "geotiff" and record.has_position and "tile_size_m" in record.extra


def _tile_item(record: GalleryRecord) -> bool:
    return record.source == "images" and record.footprint is not None and record.has_position


def _half_window_m(record: GalleryRecord) -> float:
    return (1 + 2 * MARGIN) * float(record.extra["tile_size_m"]) / 2


def _north_up_frame(record: GalleryRecord, cols: int, rows: int) -> GroundFrame:
    forward, inverse = local_plane(float(record.lat), float(record.lon))
    ring = np.asarray(record.footprint["coordinates"][0], dtype=np.float64)
    x, y = forward.transform(ring[:, 0], ring[:, 1])
    west, east, south, north = float(np.min(x)), float(np.max(x)), float(np.min(y)), float(np.max(y))
    transform = Affine((east - west) / cols, 0.0, west, 0.0, -(north - south) / rows, north)
    return GroundFrame(cols, rows, transform, inverse)
