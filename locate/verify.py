"""Geometric verification of a candidate: local features of the query matched to the candidate's orthophoto
and a RANSAC homography between them.

One interface, `Matcher`, for every matcher: `SiftMatcher` here (OpenCV: SIFT, Lowe's ratio test) and the
learned ones in `locate.learned` (torch); `locate.matchers` names and loads them.

The inlier count says how well the query's layout agrees with the candidate (it re-ranks candidates), and the
homography maps the query's image centre into the orthophoto, hence to a ground position. A homography
counts only when it is one a camera over flat ground can produce: the whole query in front of its horizon
(the projective denominator keeps one sign over the image), orientation kept (a photo is not a mirror
image) and a local stretch at the centre below `MAX_STRETCH` (a view no flatter than ~10 deg above the
ground). RANSAC fits on look-alike texture fail these far more often than the inlier count alone shows.

Orientation: references are north-up. SIFT is rotation invariant; the learned features are not, so a query
is turned north-up by its heading when it is known, and otherwise tried at the matcher's
`search_rotations`, the best kept (`query_features`).

OpenCV is an optional dependency (`pip install "asa-geoloc[refine]"`); without it, verification reports
that it is missing. This module is torch-free.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from index.errors import IndexConfigError

MIN_INLIERS = 12  # SIFT: fewer RANSAC inliers than this is no verification (a homography needs 4; noise ~8)
RATIO = 0.8  # Lowe's ratio test
RANSAC_PX = 5.0  # reprojection threshold in reference pixels
MAX_FEATURES = 2000
MAX_STRETCH = 6.0  # ratio of the centre Jacobian's singular values (1 / sin(elevation) for a tilted view)
CONFIDENCE_SCALE = 0.25  # the logistic's width, as a share of the matcher's threshold
# A verification this confident ends an ordered search (`candidate_order`): 1.55 x the threshold's inliers
# (ALIKED: 39; its true SUES-200 pairs give 55-144, its false ones at most 15).
STOP_CONFIDENCE = 0.9


@dataclass(frozen=True)
class Verification:
    inliers: int
    matches: int  # matches the homography was fitted to
    homography: np.ndarray | None  # [3, 3] query pixels -> reference pixels; None when it failed
    width: int = 0  # the query's size, for the plausibility check
    height: int = 0
    min_inliers: int = MIN_INLIERS  # the matcher's threshold
    matcher: str = "sift"
    rotation_deg: float = 0.0  # the query orientation that matched (clockwise turn applied before extraction)

    @property
    def succeeded(self) -> bool:
        return self.homography is not None and self.inliers >= self.min_inliers and self.plausible

    @property
    def confidence(self) -> float:
        """A logistic of the inlier count, 0.5 at the matcher's threshold, 0 for an implausible homography.
        It orders verifications and reads as "how far past the threshold"; it is not a calibrated
        probability (docs/real-imagery.md has the inlier counts of true and false pairs)."""
        if not self.plausible:
            return 0.0
        z = (self.inliers - self.min_inliers) / (CONFIDENCE_SCALE * self.min_inliers)
        return float(1.0 / (1.0 + math.exp(-max(-50.0, min(50.0, z)))))

    @property
    def plausible(self) -> bool:
        """Whether a camera over flat ground could give this homography (see the module docstring)."""
        if self.homography is None:
            return False
        right, bottom = self.width - 1, self.height - 1
        corners = np.array([[0, 0, 1], [right, 0, 1], [0, bottom, 1], [right, bottom, 1]], np.float64)
        w = corners @ self.homography[2]
        if not (np.all(w > 0) or np.all(w < 0)):
            return False
        jacobian = self.jacobian()
        singular = np.linalg.svd(jacobian, compute_uv=False)
        return bool(np.linalg.det(jacobian) > 0 and singular[1] > singular[0] / MAX_STRETCH)

    def jacobian(self) -> np.ndarray:
        """d(reference pixel) / d(query pixel) at the query's centre, [2, 2]."""
        if self.homography is None:
            raise ValueError("no homography to differentiate")
        x, y = (self.width - 1) / 2, (self.height - 1) / 2
        h = self.homography
        w = h[2] @ np.array([x, y, 1.0])
        u, v = (h[:2] @ np.array([x, y, 1.0])) / w
        return (h[:2, :2] - np.outer([u, v], h[2, :2])) / w

    def map(self, x: float, y: float) -> tuple[float, float]:
        """A query pixel (x right, y down; OpenCV's convention: pixel centres at integers, so the centre of
        a W x H image is ((W - 1) / 2, (H - 1) / 2)) in reference pixels."""
        if self.homography is None:
            raise ValueError("no homography to map with")
        u, v, w = self.homography @ np.array([x, y, 1.0])
        return float(u / w), float(v / w)

    def outline(self) -> list[tuple[float, float]]:
        """The query's corners (top left, top right, bottom right, bottom left) in reference pixels."""
        right, bottom = self.width - 1, self.height - 1
        return [self.map(x, y) for x, y in ((0, 0), (right, 0), (right, bottom), (0, bottom))]


@dataclass(frozen=True)
class LocalFeatures:
    """An image's keypoints and descriptors from one matcher, computed once and matched against many.

    `points` are in the image's own pixels (what the homography relates); `frame_points` are the same
    keypoints where the matcher saw them, in the resized and turned frame it extracted from
    (`frame_size`, width and height), which is what a learned matcher's positional encoding wants."""

    points: np.ndarray  # [n, 2] float32
    descriptors: np.ndarray | None  # [n, d]
    width: int
    height: int
    matcher: str = "sift"
    rotation_deg: float = 0.0
    frame_points: np.ndarray | None = None  # None: the same as points
    frame_size: tuple[int, int] | None = None  # None: (width, height)

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class QueryFeatures:
    """A query's features at each orientation tried (one when the heading is known or the matcher is
    rotation invariant); their points all in the query's own pixels."""

    views: tuple[LocalFeatures, ...] = field()

    @property
    def width(self) -> int:
        return self.views[0].width

    @property
    def height(self) -> int:
        return self.views[0].height

    @property
    def matcher(self) -> str:
        return self.views[0].matcher

    @property
    def nbytes(self) -> int:
        return sum(
            v.points.nbytes + (0 if v.descriptors is None else v.descriptors.nbytes) for v in self.views
        )


class Matcher(Protocol):
    name: str
    min_inliers: int  # RANSAC inliers a verification needs (measured per matcher: docs/real-imagery.md)
    search_rotations: tuple[float, ...]  # tried when the heading is unknown; (0.0,) if rotation invariant
    rotation_invariant: bool
    # Whether the full matches cost enough that several references are verified in the order of their quick
    # matches, stopping at the first confident verification (`candidate_order`, `STOP_CONFIDENCE`).
    ordered_search: bool

    @property
    def reference_settings(self) -> dict[str, object]:
        """What decides a reference's features (stored ones stand in only when these are the same)."""
        ...

    def features(self, image: np.ndarray, rotation_deg: float = 0.0) -> LocalFeatures:
        """Features of an RGB (or grey) uint8 image turned clockwise by `rotation_deg` before extraction."""
        ...

    def reference(self, image: np.ndarray) -> LocalFeatures:
        """Features of a north-up reference (a learned matcher keeps more keypoints for it)."""
        ...

    def pairs(self, query: LocalFeatures, reference: LocalFeatures) -> np.ndarray:
        """[m, 2] indices (query keypoint, reference keypoint) of the putative matches."""
        ...

    def quick_pairs(self, query: LocalFeatures, reference: LocalFeatures) -> np.ndarray:
        """Cheaper putative matches, only to choose the query's orientation (see `verify`)."""
        ...


class SiftMatcher:
    """OpenCV SIFT, brute-force nearest neighbours and Lowe's ratio test."""

    name = "sift"
    min_inliers = MIN_INLIERS
    search_rotations = (0.0,)
    rotation_invariant = True
    ordered_search = False  # its matching is the quick one: every candidate is verified

    @property
    def reference_settings(self) -> dict[str, object]:
        return {"max_features": MAX_FEATURES}

    def features(self, image: np.ndarray, rotation_deg: float = 0.0) -> LocalFeatures:
        cv2 = _cv2()
        image = np.asarray(image)
        keypoints, descriptors = cv2.SIFT_create(nfeatures=MAX_FEATURES).detectAndCompute(grey(image), None)
        points = np.float32([k.pt for k in keypoints]).reshape(-1, 2)
        return LocalFeatures(points, descriptors, image.shape[1], image.shape[0], self.name)

    def reference(self, image: np.ndarray) -> LocalFeatures:
        return self.features(image)

    def pairs(self, query: LocalFeatures, reference: LocalFeatures) -> np.ndarray:
        cv2 = _cv2()
        if query.descriptors is None or reference.descriptors is None or min(len(query), len(reference)) < 2:
            return np.zeros((0, 2), np.int64)
        knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(query.descriptors, reference.descriptors, k=2)
        good = [p[0] for p in knn if len(p) == 2 and p[0].distance < RATIO * p[1].distance]
        return np.array([(m.queryIdx, m.trainIdx) for m in good], np.int64).reshape(-1, 2)

    def quick_pairs(self, query: LocalFeatures, reference: LocalFeatures) -> np.ndarray:
        return self.pairs(query, reference)


def mutual_nearest(query: LocalFeatures, reference: LocalFeatures) -> np.ndarray:
    """[m, 2] pairs of keypoints whose (L2-normalised) descriptors are each other's nearest."""
    if query.descriptors is None or reference.descriptors is None or min(len(query), len(reference)) < 1:
        return np.zeros((0, 2), np.int64)
    similarity = query.descriptors @ reference.descriptors.T
    forward, backward = similarity.argmax(axis=1), similarity.argmax(axis=0)
    mutual = np.flatnonzero(backward[forward] == np.arange(len(forward)))
    return np.stack([mutual, forward[mutual]], axis=1).astype(np.int64)


def require_opencv() -> None:
    """Raise the user-facing error up front when the optional extra is missing."""
    _cv2()


def _cv2():
    try:
        import cv2
    except ImportError as exc:  # the optional extra is not installed
        raise IndexConfigError(
            'geometric verification needs OpenCV: pip install "asa-geoloc[refine]" (opencv-python-headless)'
        ) from exc
    return cv2


def grey(image: np.ndarray) -> np.ndarray:
    """An RGB (or grey) image as one uint8 channel."""
    image = np.asarray(image)
    if image.ndim == 3:
        image = (image[..., :3].astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)).round()
    return np.clip(image, 0, 255).astype(np.uint8)


def north_up_turn(heading_deg: float) -> float:
    """The clockwise turn that brings a frame looking along `heading_deg` (clockwise from north; the
    image's top points that way) north-up."""
    return float(heading_deg) % 360.0


def query_features(
    image: np.ndarray | QueryFeatures, matcher: Matcher, heading_deg: float | None = None
) -> QueryFeatures:
    """A query's features for `matcher`: north-up by its heading when known, else at each of the
    matcher's search rotations (a `QueryFeatures` passes through)."""
    if isinstance(image, QueryFeatures):
        return image
    if matcher.rotation_invariant:
        turns: tuple[float, ...] = (0.0,)
    elif heading_deg is not None:
        turns = (north_up_turn(heading_deg),)
    else:
        turns = matcher.search_rotations
    return QueryFeatures(tuple(matcher.features(image, turn) for turn in turns))


def reference_features(image: np.ndarray | LocalFeatures, matcher: Matcher) -> LocalFeatures:
    """A north-up reference's features (a `LocalFeatures` of the same matcher passes through)."""
    if isinstance(image, LocalFeatures):
        if image.matcher != matcher.name:
            raise ValueError(f"reference features are {image.matcher}'s, not {matcher.name}'s")
        return image
    return matcher.reference(image)


def verify(
    query: np.ndarray | QueryFeatures,
    reference: np.ndarray | LocalFeatures,
    matcher: Matcher,
    heading_deg: float | None = None,
) -> Verification:
    """Match a query (an RGB or grey uint8 image, or its `query_features`) against a reference orthophoto
    (an image or its `reference_features`), at the query's best orientation (`best_view`)."""
    q = query_features(query, matcher, heading_deg)
    if q.matcher != matcher.name:
        raise ValueError(f"query features are {q.matcher}'s, not {matcher.name}'s")
    r = reference_features(reference, matcher)
    return homography_of(view := best_view(q, r, matcher), r, matcher.pairs(view, r), matcher)


def candidate_order(query: QueryFeatures, references: Sequence[LocalFeatures], matcher: Matcher) -> list[int]:
    """The order to verify references in (indices): for an `ordered_search` matcher, the most RANSAC
    inliers of quick matches at the best orientation first (ties: the earlier, i.e. the better-ranked,
    first); otherwise as given."""
    if not matcher.ordered_search or len(references) < 2:
        return list(range(len(references)))
    quick = [
        homography_of(view, r, matcher.quick_pairs(view, r), matcher).inliers
        for r in references
        for view in [best_view(query, r, matcher)]
    ]
    return sorted(range(len(references)), key=lambda i: (-quick[i], i))


def verify_in_order(
    query: QueryFeatures,
    references: Sequence[LocalFeatures],
    matcher: Matcher,
    quick_order: bool = True,
    stop_early: bool | None = None,
    usable: Callable[[int, Verification], bool] | None = None,
) -> dict[int, Verification]:
    """The verifications of a query against several references, by index, in `candidate_order`
    (`quick_order`) or as given, up to the first that succeeds with at least `STOP_CONFIDENCE` (and that
    `usable` accepts: e.g. the query's centre on the reference) when `stop_early` (default: for an
    `ordered_search` matcher; others verify them all, to re-rank)."""
    stop_early = matcher.ordered_search if stop_early is None else stop_early
    order = candidate_order(query, references, matcher) if quick_order else range(len(references))
    results = {}
    for k in order:
        results[k] = result = verify(query, references[k], matcher)
        confident = result.succeeded and result.confidence >= STOP_CONFIDENCE
        if stop_early and confident and (usable is None or usable(k, result)):
            break
    return results


def best_view(query: QueryFeatures, reference: LocalFeatures, matcher: Matcher) -> LocalFeatures:
    """The query orientation to match: with several, the one whose quick matches (for a learned matcher:
    mutual nearest descriptors, milliseconds) give the most RANSAC inliers. On SUES-200 it picks the
    orientation the full search picks for every photo that verifies (docs/real-imagery.md), at one
    LightGlue run instead of one per orientation."""
    if len(query.views) == 1:
        return query.views[0]
    inliers = [
        homography_of(v, reference, matcher.quick_pairs(v, reference), matcher).inliers for v in query.views
    ]
    return query.views[int(np.argmax(inliers))]


def homography_of(q: LocalFeatures, r: LocalFeatures, pairs: np.ndarray, matcher: Matcher) -> Verification:
    """The RANSAC homography of matched keypoints, query pixels -> reference pixels."""
    cv2 = _cv2()
    homography, inliers = None, 0
    if len(pairs) >= 4:
        src = q.points[pairs[:, 0]].reshape(-1, 1, 2).astype(np.float32)
        dst = r.points[pairs[:, 1]].reshape(-1, 1, 2).astype(np.float32)
        homography, mask = cv2.findHomography(src, dst, cv2.RANSAC, RANSAC_PX)
        inliers = int(mask.sum()) if homography is not None else 0
    return Verification(
        inliers, len(pairs), homography, q.width, q.height, matcher.min_inliers, matcher.name, q.rotation_deg
    )
