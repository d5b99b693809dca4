"""A position inside the retrieved tiles: geometric verification (`locate.verify`) of the query against the
gallery's own pixels, and the answer it gives in metres.

References (`GroundPatch`: pixels and where each lies):
- a GeoTIFF item: its window of the orthomosaic grown by `MARGIN` of the tile on each side (the query's
  centre may lie near the tile's edge), or any square of the orthomosaic around a point (`reference_around`,
  for the frames of a flight around their fused estimate);
- a tile image with a footprint (asa-synth, University-1652-style folders): the image, assumed north-up, on
  the footprint's bounding box in a local plane around the tile's centre.
Items with neither (no footprint, flight records) cannot be verified; they keep their retrieval rank.

`refine_candidates` verifies the top candidates, ranks the verified ones first (most inliers first), and
gives the position where the homography maps the query's centre. When nothing verifies, the position is
the top-1 item's (never worse than retrieval alone), with the posterior's radius.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from rasterio.transform import Affine

from index.geotiff import GroundPatch, read_ground
from index.records import GalleryRecord
from locate.matchers import matcher_named
from locate.plane import local_plane
from locate.posterior import R95, posterior, weighted_position
from locate.states import GalleryStates
from locate.verify import (
    LocalFeatures,
    Matcher,
    QueryFeatures,
    query_features,
    reference_features,
    shortlist,
    verify,
)
from model.images import open_rgb

MARGIN = 0.5  # share of a tile's side added on each side of a GeoTIFF candidate's window
VERIFIED_SIGMA_M = 4.0  # per-axis spread of a verified fix (measured: median 0.5 m, 95% within ~6 m)
VERIFY_TOP = 5  # candidates verified per query
VERIFY_HALF_M = 150.0  # half side of the orthophoto square a frame is verified against, around a position


@dataclass(frozen=True)
class VerifiedFix:
    lat: float
    lon: float
    inliers: int
    confidence: float  # the verification's (`locate.verify.Verification.confidence`)
    footprint: tuple[tuple[float, float], ...]  # the query's corners on the ground, (lon, lat), clockwise


@dataclass(frozen=True)
class Refinement:
    lat: float
    lon: float
    radius_m: float  # ~95% within this distance
    verified: bool  # whether a homography placed the query (else: the top-1 item's position)
    inliers: int  # of the verified candidate; 0 when none verified
    order: tuple[int, ...]  # the candidates re-ranked: indices into the list given, verified ones first
    matcher: str  # the matcher that verified (or tried to)
    confidence: float = 0.0  # of the verified candidate's verification; 0 when none verified
    footprint: tuple[tuple[float, float], ...] | None = None  # the verified query's corners, (lon, lat)


def reference_of(record: GalleryRecord) -> GroundPatch | None:
    """A candidate's pixels and their ground positions, or None when the item cannot be verified."""
    if record.source == "geotiff" and record.has_position and "tile_size_m" in record.extra:
        return _geotiff_window(record)
    if record.source == "images" and record.footprint is not None and record.has_position:
        return _north_up_tile(record)
    return None


def reference_around(record: GalleryRecord, lat: float, lon: float, half_m: float) -> GroundPatch | None:
    """The orthomosaic of a GeoTIFF item within `half_m` of (lat, lon); other items: their own pixels."""
    if record.source == "geotiff":
        return read_ground(record.path, lat, lon, half_m)
    return reference_of(record)


def verified_fix(
    query: QueryFeatures, reference: GroundPatch, matcher: Matcher, features: LocalFeatures | None = None
) -> VerifiedFix | None:
    """Where the query's image centre lies, when its homography to the reference verifies and the centre
    falls on the reference. `query`: its `locate.verify.query_features` for `matcher`; `features`: the
    reference's, when already computed."""
    result = verify(query, reference.image if features is None else features, matcher)
    if not result.succeeded:
        return None
    x, y = result.map((query.width - 1) / 2, (query.height - 1) / 2)
    rows, cols = reference.image.shape[:2]
    if not (0 <= x <= cols - 1 and 0 <= y <= rows - 1):
        return None
    lon, lat = reference.lonlat(x, y)
    footprint = tuple(reference.lonlat(u, v) for u, v in result.outline())
    return VerifiedFix(lat, lon, result.inliers, result.confidence, footprint)


def refine_candidates(
    query: np.ndarray | QueryFeatures,
    records: Sequence[GalleryRecord],
    scores: Sequence[float],
    temperature: float,
    verify_top: int = VERIFY_TOP,
    matcher: Matcher | None = None,
    heading_deg: float | None = None,
) -> Refinement:
    """Verify the first `verify_top` of the retrieved candidates (in rank order, positioned ones) against
    their own pixels with `matcher` (default `locate.matchers.matcher_named()`; a learned one runs
    LightGlue on the `full_matches` of them whose quick matches look best, `locate.verify.shortlist`);
    `heading_deg` (clockwise from north), when known, spares a learned matcher its rotation search."""
    if not records or len(records) != len(scores):
        raise ValueError("need as many candidates as scores, at least one")
    matcher = matcher or matcher_named()
    fixes: dict[int, VerifiedFix] = {}
    patches = {i: p for i, r in enumerate(records[:verify_top]) if (p := reference_of(r)) is not None}
    if patches:
        features = query_features(query, matcher, heading_deg)  # once, for every candidate
        ranked = list(patches)
        references = [reference_features(patches[i].image, matcher) for i in ranked]
        for k in shortlist(features, references, matcher):
            if (found := verified_fix(features, patches[ranked[k]], matcher, references[k])) is not None:
                fixes[ranked[k]] = found
    verified = sorted(fixes, key=lambda i: (-fixes[i].inliers, i))
    order = (*verified, *(i for i in range(len(records)) if i not in fixes))
    if verified:
        best = fixes[verified[0]]
        radius = R95 * np.sqrt(2) * VERIFIED_SIGMA_M
        return Refinement(
            best.lat, best.lon, radius, True, best.inliers, order, matcher.name,
            confidence=best.confidence, footprint=best.footprint,
        )  # fmt: skip
    placed = [i for i, r in enumerate(records) if r.has_position]
    if not placed:
        raise ValueError("no candidate has a position")
    weights = posterior(np.asarray([scores[i] for i in placed]), temperature)
    spread = weighted_position(
        np.array([records[i].lat for i in placed]), np.array([records[i].lon for i in placed]), weights
    )
    top = records[placed[0]]
    return Refinement(float(top.lat), float(top.lon), spread.radius_m, False, 0, order, matcher.name)


class GalleryVerifier:
    """Verification against a gallery's pixels: a query's ranked candidates, or the orthophoto around a
    position (a flight's frame around where its track puts it). Counts attempts and time spent."""

    def __init__(self, states: GalleryStates, matcher: Matcher | None = None) -> None:
        self.records, self.ids, self.latlon = states.records, states.ids, states.latlon
        self.matcher = matcher or matcher_named()
        self.attempts = 0  # verifications around a position, and how many placed the query
        self.successes = 0
        self.seconds = 0.0  # spent verifying (candidates and around positions)

    def features(self, image: np.ndarray | QueryFeatures, heading_deg: float | None = None) -> QueryFeatures:
        """A query's features for this verifier's matcher: computed once, verified against many."""
        return query_features(image, self.matcher, heading_deg)

    def candidates(
        self, image: np.ndarray | QueryFeatures, order: Sequence[int], scores: np.ndarray, temperature: float
    ) -> Refinement:
        """`refine_candidates` over the items at positions `order` of `ids` (ranked) and their scores."""
        started = time.perf_counter()
        records = [self.records[int(self.ids[i])] for i in order]
        result = refine_candidates(
            image, records, [float(scores[i]) for i in order], temperature, matcher=self.matcher
        )
        self.seconds += time.perf_counter() - started
        return result

    def around(self, image: np.ndarray | QueryFeatures, lat: float, lon: float) -> VerifiedFix | None:
        """The query verified against the gallery's pixels within `VERIFY_HALF_M` of (lat, lon)."""
        started = time.perf_counter()
        nearest = int(np.argmin(np.sum((self.latlon - (lat, lon)) ** 2, axis=1)))  # degrees: only nearby
        reference = reference_around(self.records[int(self.ids[nearest])], lat, lon, VERIFY_HALF_M)
        self.attempts += 1
        found = None
        if reference is not None:
            found = verified_fix(self.features(image), reference, self.matcher)
        self.successes += found is not None
        self.seconds += time.perf_counter() - started
        return found


def _geotiff_window(record: GalleryRecord) -> GroundPatch:
    """The tile's window of the orthomosaic and `MARGIN` of its side around it (clipped to the raster)."""
    half_m = (1 + 2 * MARGIN) * float(record.extra["tile_size_m"]) / 2
    return read_ground(record.path, float(record.lat), float(record.lon), half_m)


def _north_up_tile(record: GalleryRecord) -> GroundPatch:
    image = np.asarray(open_rgb(record.path))
    forward, inverse = local_plane(float(record.lat), float(record.lon))
    ring = np.asarray(record.footprint["coordinates"][0], dtype=np.float64)
    x, y = forward.transform(ring[:, 0], ring[:, 1])
    rows, cols = image.shape[:2]
    west, east, south, north = float(np.min(x)), float(np.max(x)), float(np.min(y)), float(np.max(y))
    transform = Affine((east - west) / cols, 0.0, west, 0.0, -(north - south) / rows, north)
    return GroundPatch(image, transform, inverse)
