"""A position inside the retrieved tiles: geometric verification (`locate.verify`) of the query against the
gallery's own pixels or their stored features (`locate.references`), and the answer it gives in metres.

`refine_candidates` verifies the top candidates, ranks the verified ones first (most inliers first), and
gives the position where the homography maps the query's centre. When nothing verifies, the position is
the top-1 item's (never worse than retrieval alone), with the posterior's radius. Items that cannot be
verified (no footprint, flight records) keep their retrieval rank.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from index.geotiff import GroundFrame
from index.records import GalleryRecord
from locate.matchers import matcher_named
from locate.posterior import R95, posterior, weighted_position
from locate.references import Reference, References
from locate.states import GalleryStates
from locate.verify import Matcher, QueryFeatures, Verification, query_features, verify, verify_in_order

VERIFIED_SIGMA_M = 4.0  # per-axis spread of a verified fix (measured: median 0.5 m, 95% within ~6 m)
VERIFY_TOP = 5  # candidates verified per query
Order = Literal["quick", "retrieval"]  # the order an ordered search verifies candidates in
# A track's prediction or estimate this sure (95% radius) is verified around, then searched inside: the
# `PRIOR_CANDIDATES` best-scoring items of its disc (at least `VERIFY_HALF_M` in radius) verified to the
# first confident one. Off (0): measured with 6 on the generated flights (docs/real-imagery.md), it changed
# no recorded track and no clean live one, but on the flight with strangers' frames the live track verified
# look-alikes inside its prediction (p95 338 m against 23 m without the search).
SURE_RADIUS_M = 300.0
PRIOR_CANDIDATES = 0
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
    tried: int = 0  # verifications run (an ordered search stops at the first confident one)


def verified_fix(query: QueryFeatures, reference: Reference, matcher: Matcher) -> VerifiedFix | None:
    """Where the query's image centre lies, when its homography to the reference verifies and the centre
    falls on the reference. `query`: its `locate.verify.query_features` for `matcher`."""
    return fix_of(verify(query, reference.features, matcher), query, reference.frame)


def fix_of(result: Verification, query: QueryFeatures, frame: GroundFrame) -> VerifiedFix | None:
    """A verification's fix: None unless it succeeded and the query's centre falls on the reference."""
    if not result.succeeded:
        return None
    x, y = result.map((query.width - 1) / 2, (query.height - 1) / 2)
    if not (0 <= x <= frame.width - 1 and 0 <= y <= frame.height - 1):
        return None
    lon, lat = frame.lonlat(x, y)
    footprint = tuple(frame.lonlat(u, v) for u, v in result.outline())
    return VerifiedFix(lat, lon, result.inliers, result.confidence, footprint)


def refine_candidates(
    query: np.ndarray | QueryFeatures,
    records: Sequence[GalleryRecord],
    scores: Sequence[float],
    temperature: float,
    verify_top: int = VERIFY_TOP,
    matcher: Matcher | None = None,
    heading_deg: float | None = None,
    references: References | None = None,
    ids: Sequence[int] | None = None,
    order: Order = "quick",
    stop_early: bool | None = None,
) -> Refinement:
    """Verify the first `verify_top` of the retrieved candidates (positioned ones) against their references
    with `matcher` (default: `references`'s, else `locate.matchers.matcher_named()`). A matcher with an
    `ordered_search` (the learned ones) verifies them in the order of their quick matches (`order="quick"`)
    or in rank order (`"retrieval"`) and stops at the first confident verification
    (`locate.verify.verify_in_order`); SIFT verifies them all unless `stop_early`. `references` with the
    candidates' gallery `ids` reads stored features; `heading_deg` (clockwise from north), when known, spares
    a learned matcher its rotation search."""
    if not records or len(records) != len(scores):
        raise ValueError("need as many candidates as scores, at least one")
    if ids is not None and len(ids) != len(records):
        raise ValueError("need as many ids as candidates")
    matcher = matcher or (references.matcher if references is not None else matcher_named())
    if references is None or references.matcher is not matcher:
        references = References(matcher)
    fixes: dict[int, VerifiedFix] = {}
    found = {
        i: ref
        for i, r in enumerate(records[:verify_top])
        if (ref := references.of(r, None if ids is None else int(ids[i]))) is not None
    }
    tried = 0
    if found:
        features = query_features(query, matcher, heading_deg)  # once, for every candidate
        ranked = list(found)
        placed: dict[int, VerifiedFix | None] = {}  # by position in `ranked`: each result's fix, once

        def fix_at(k: int, result: Verification) -> VerifiedFix | None:
            if k not in placed:
                placed[k] = fix_of(result, features, found[ranked[k]].frame)
            return placed[k]

        results = verify_in_order(
            features, [found[i].features for i in ranked], matcher, order == "quick", stop_early,
            lambda k, result: fix_at(k, result) is not None,
        )  # fmt: skip
        tried = len(results)
        fixes = {ranked[k]: fix for k, result in results.items() if (fix := fix_at(k, result)) is not None}
    verified = sorted(fixes, key=lambda i: (-fixes[i].inliers, i))
    ranking = (*verified, *(i for i in range(len(records)) if i not in fixes))
    if verified:
        best = fixes[verified[0]]
        radius = R95 * np.sqrt(2) * VERIFIED_SIGMA_M
        return Refinement(
            best.lat, best.lon, radius, True, best.inliers, ranking, matcher.name,
            confidence=best.confidence, footprint=best.footprint, tried=tried,
        )  # fmt: skip
    placed = [i for i, r in enumerate(records) if r.has_position]
    if not placed:
        raise ValueError("no candidate has a position")
    weights = posterior(np.asarray([scores[i] for i in placed]), temperature)
    spread = weighted_position(
        np.array([records[i].lat for i in placed]), np.array([records[i].lon for i in placed]), weights
    )
    top = records[placed[0]]
    return Refinement(
        float(top.lat), float(top.lon), spread.radius_m, False, 0, ranking, matcher.name, tried=tried
    )


class GalleryVerifier:
    """Verification against a gallery's references (stored features where the index has them for this
    matcher): a query's ranked candidates, or the orthophoto around a position (a flight's frame around where
    its track puts it). Counts attempts and time spent."""

    def __init__(self, states: GalleryStates | None, matcher: Matcher | None = None) -> None:
        """`states`: what it verifies against (None: given later by `use`, before the first query)."""
        self.matcher = matcher or matcher_named()
        self.references: References | None = None
        if states is not None:
            self.use(states)
        self.attempts = 0  # verifications around a position, and how many placed the query
        self.successes = 0
        self.seconds = 0.0  # spent verifying (candidates and around positions)

    def use(self, states: GalleryStates) -> None:
        """Verify against these states from now on (a live track over a large gallery moves them)."""
        self.records, self.ids, self.latlon, self.plane = (
            states.records,
            states.ids,
            states.latlon,
            states.plane,
        )
        if self.references is None:  # the same gallery's stored features, whatever the states
            self.references = References(self.matcher, states.local_features.get(self.matcher.name))

    def features(self, image: np.ndarray | QueryFeatures, heading_deg: float | None = None) -> QueryFeatures:
        """A query's features for this verifier's matcher: computed once, verified against many."""
        return query_features(image, self.matcher, heading_deg)

    def candidates(
        self,
        image: np.ndarray | QueryFeatures,
        order: Sequence[int],
        scores: np.ndarray,
        temperature: float,
        search: bool = False,
    ) -> Refinement:
        """`refine_candidates` over the items at positions `order` of `ids` (ranked) and their scores; with
        `search`, all of them in that order up to the first confident verification (a prior's search)."""
        started = time.perf_counter()
        ids = [int(self.ids[i]) for i in order]
        records = [self.records[i] for i in ids]
        result = refine_candidates(
            image, records, [float(scores[i]) for i in order], temperature,
            len(ids) if search else VERIFY_TOP, references=self.references, ids=ids,
            order="retrieval" if search else "quick", stop_early=True if search else None,
        )  # fmt: skip
        self.seconds += time.perf_counter() - started
        return result

    def inside(
        self,
        image: np.ndarray | QueryFeatures,
        point: np.ndarray,
        radius_m: float,
        scores: np.ndarray,
        temperature: float,
        budget: int = PRIOR_CANDIDATES,
    ) -> Refinement | None:
        """A prior's search: the `budget` best-scoring items within `radius_m` (at least `VERIFY_HALF_M`)
        of `point` (east, north in the states' plane), verified in score order to the first confident one;
        None when none lies there."""
        distance = np.linalg.norm(self.plane.states - np.asarray(point, np.float64), axis=1)
        within = np.flatnonzero(distance <= max(radius_m, VERIFY_HALF_M))
        if not len(within) or budget < 1:
            return None
        ranked = within[np.argsort(-scores[within], kind="stable")][:budget]
        return self.candidates(image, ranked, scores, temperature, search=True)

    def around(self, image: np.ndarray | QueryFeatures, lat: float, lon: float) -> VerifiedFix | None:
        """The query verified against the gallery's pixels within `VERIFY_HALF_M` of (lat, lon) (with
        stored features: the nearest item's, `locate.references.References.around`)."""
        started = time.perf_counter()
        nearest = int(self.ids[np.argmin(np.sum((self.latlon - (lat, lon)) ** 2, axis=1))])  # degrees: nearby
        reference = self.references.around(self.records[nearest], lat, lon, VERIFY_HALF_M, nearest)
        self.attempts += 1
        found = None
        if reference is not None:
            found = verified_fix(self.features(image), reference, self.matcher)
        self.successes += found is not None
        self.seconds += time.perf_counter() - started
        return found
