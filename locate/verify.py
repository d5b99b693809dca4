"""Geometric verification of a candidate: local features of the query matched to the candidate's orthophoto
and a RANSAC homography between them (OpenCV: SIFT, Lowe's ratio test, `findHomography`).

The inlier count says how well the query's layout agrees with the candidate (it re-ranks candidates), and the
homography maps the query's image centre into the orthophoto, hence to a ground position. A homography
counts only when it is one a camera over flat ground can produce: the whole query in front of its horizon
(the projective denominator keeps one sign over the image), orientation kept (a photo is not a mirror
image) and a local stretch at the centre below `MAX_STRETCH` (a view no flatter than ~10 deg above the
ground). RANSAC fits on look-alike texture fail these far more often than the inlier count alone shows.
OpenCV is an optional dependency (`pip install "asa-geoloc[refine]"`); without it, verification reports
that it is missing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from index.errors import IndexConfigError

MIN_INLIERS = 12  # fewer RANSAC inliers than this is no verification (a homography needs 4; noise finds ~8)
RATIO = 0.8  # Lowe's ratio test
RANSAC_PX = 5.0  # reprojection threshold in reference pixels
MAX_FEATURES = 2000
MAX_STRETCH = 6.0  # ratio of the centre Jacobian's singular values (1 / sin(elevation) for a tilted view)


@dataclass(frozen=True)
class Verification:
    inliers: int
    matches: int  # ratio-test survivors the homography was fitted to
    homography: np.ndarray | None  # [3, 3] query pixels -> reference pixels; None when it failed
    width: int = 0  # the query's size, for the plausibility check
    height: int = 0

    @property
    def succeeded(self) -> bool:
        return self.homography is not None and self.inliers >= MIN_INLIERS and self.plausible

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


def _grey(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3:
        image = (image[..., :3].astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)).round()
    return np.clip(image, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class LocalFeatures:
    """An image's SIFT keypoints ([n, 2] pixel positions) and descriptors ([n, 128]), and its size:
    computed once for a query verified against several references."""

    points: np.ndarray
    descriptors: np.ndarray | None
    width: int
    height: int


def local_features(image: np.ndarray | LocalFeatures) -> LocalFeatures:
    """SIFT features of an RGB (or grey) uint8 image (a `LocalFeatures` passes through)."""
    if isinstance(image, LocalFeatures):
        return image
    cv2 = _cv2()
    image = np.asarray(image)
    keypoints, descriptors = cv2.SIFT_create(nfeatures=MAX_FEATURES).detectAndCompute(_grey(image), None)
    points = np.float32([k.pt for k in keypoints]).reshape(-1, 2)
    return LocalFeatures(points, descriptors, image.shape[1], image.shape[0])


def verify(query: np.ndarray | LocalFeatures, reference: np.ndarray | LocalFeatures) -> Verification:
    """Match a query (an RGB or grey uint8 image, or its `features`) against a reference orthophoto."""
    cv2 = _cv2()
    q, r = local_features(query), local_features(reference)
    if q.descriptors is None or r.descriptors is None or len(q.points) < 4 or len(r.points) < 4:
        return Verification(0, 0, None, q.width, q.height)
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(q.descriptors, r.descriptors, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < RATIO * p[1].distance]
    if len(good) < 4:
        return Verification(0, len(good), None, q.width, q.height)
    src = q.points[[m.queryIdx for m in good]].reshape(-1, 1, 2)
    dst = r.points[[m.trainIdx for m in good]].reshape(-1, 1, 2)
    homography, mask = cv2.findHomography(src, dst, cv2.RANSAC, RANSAC_PX)
    if homography is None:
        return Verification(0, len(good), None, q.width, q.height)
    return Verification(int(mask.sum()), len(good), homography, q.width, q.height)
