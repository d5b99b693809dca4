"""The learned matchers of `locate.verify`: ALIKED or DISK keypoints matched by LightGlue (kornia's networks,
weights read from local files; nothing is downloaded).

A feature extraction resizes the image so its long side is at most `QUERY_SIDE` pixels (a query, extracted
per request) or `REFERENCE_SIDE` (a reference, extracted offline or once per candidate), turns it clockwise
by the rotation asked for (on a canvas cut to that long side), and keeps the strongest `QUERY_KEYPOINTS`
keypoints (`REFERENCE_KEYPOINTS` for a reference); their positions are mapped back to the image's own
pixels for the homography, and kept as seen for LightGlue, whose positional encoding wants the frame it
matched in.

`locate.matchers` finds the weight files and builds these.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import torch

from index.errors import IndexConfigError
from locate.verify import LocalFeatures, mutual_nearest

# Pixels: the long side features are extracted at. A query's extraction is paid per frame (ALIKED on 2
# cores: 0.80 s at 640, 0.45 s at 448) and the SUES-200 own-tile inliers hold at 448 (docs/real-imagery.md).
QUERY_SIDE = 448
REFERENCE_SIDE = 640
QUERY_KEYPOINTS = 512  # LightGlue's cost grows with both sides' counts; the reference's count helps more
REFERENCE_KEYPOINTS = 2048  # (SUES-200, 150 m photos: 14-21 inliers at 1024 / 1024, 36-68 at 1024 / 2048)
# Putative matches below this LightGlue score are dropped (LightGlue's own default).
FILTER_THRESHOLD = 0.1
# LightGlue's point pruning: a keypoint is dropped once it is this confidently unmatchable (0.99 by default);
# 0.95 cuts a SUES-200 pair from 0.9 to 0.7 s and keeps its inliers within ~10% (docs/real-imagery.md).
WIDTH_CONFIDENCE = 0.95
# RANSAC inliers a verification needs: the true SUES-200 pairs that verify give 55-144 with ALIKED, no
# distractor of 320 pairs more than 15 (docs/real-imagery.md).
MIN_INLIERS = 25
SEARCH_ROTATIONS = tuple(float(a) for a in range(0, 360, 45))  # the heading unknown: every 45 deg


class LearnedMatcher:
    """ALIKED or DISK with LightGlue, on CPU, in inference mode."""

    rotation_invariant = False
    search_rotations = SEARCH_ROTATIONS
    min_inliers = MIN_INLIERS
    # LightGlue costs ~0.7 s a pair: candidates in the order of their mutual-nearest matches, stopping at the
    # first confident one. Not a shortlist: on generated worlds the quick score ranked low candidates that
    # verify (10 mutual-nearest inliers on a pair LightGlue gives 51), so the others stay in the search.
    ordered_search = True

    def __init__(
        self,
        name: str,
        extractor_file: Path,
        glue_file: Path,
        query_side: int = QUERY_SIDE,
        reference_side: int = REFERENCE_SIDE,
        query_keypoints: int = QUERY_KEYPOINTS,
        reference_keypoints: int = REFERENCE_KEYPOINTS,
    ) -> None:
        if name not in ("aliked", "disk"):
            raise ValueError(f"no learned matcher {name!r}")
        self.name, self.query_side, self.reference_side = name, query_side, reference_side
        self.query_keypoints, self.reference_keypoints = query_keypoints, reference_keypoints
        self.extractor = _extractor(name, extractor_file, max(query_keypoints, reference_keypoints))
        self.extractor_file = extractor_file
        self.glue = _lightglue(glue_file)

    @property
    def reference_settings(self) -> dict[str, object]:
        return {
            "max_side": self.reference_side,
            "keypoints": self.reference_keypoints,
            "weights": self.extractor_file.name,
        }

    def features(self, image: np.ndarray, rotation_deg: float = 0.0) -> LocalFeatures:
        return self._features(image, rotation_deg, self.query_side, self.query_keypoints)

    def reference(self, image: np.ndarray) -> LocalFeatures:
        return self._features(image, 0.0, self.reference_side, self.reference_keypoints)

    @torch.inference_mode()
    def _features(self, image: np.ndarray, rotation_deg: float, side: int, budget: int) -> LocalFeatures:
        image = np.asarray(image)
        height, width = image.shape[:2]
        frame, to_frame = _turned_frame(image, side, rotation_deg)
        keypoints, descriptors = self._extract(frame, budget)
        back = np.linalg.inv(to_frame)
        points = keypoints @ back[:2, :2].T + back[:2, 2]
        inside = (points >= 0).all(axis=1) & (points[:, 0] <= width - 1) & (points[:, 1] <= height - 1)
        return LocalFeatures(
            points[inside].astype(np.float32), descriptors[inside], width, height, self.name,
            float(rotation_deg), keypoints[inside].astype(np.float32), (frame.shape[-1], frame.shape[-2]),
        )  # fmt: skip

    @torch.inference_mode()
    def pairs(self, query: LocalFeatures, reference: LocalFeatures) -> np.ndarray:
        if min(len(query), len(reference)) < 2:
            return np.zeros((0, 2), np.int64)
        result = self.glue({"image0": _glue_input(query), "image1": _glue_input(reference)})
        return result["matches"][0].numpy().astype(np.int64).reshape(-1, 2)

    def quick_pairs(self, query: LocalFeatures, reference: LocalFeatures) -> np.ndarray:
        return mutual_nearest(query, reference)

    def _extract(self, frame: torch.Tensor, budget: int) -> tuple[np.ndarray, np.ndarray]:
        """The `budget` strongest keypoints [n, 2] (frame pixels) and their descriptors [n, d] of one
        [3, H, W] image in [0, 1]."""
        if self.name == "disk":
            found = self.extractor(frame[None], n=budget, pad_if_not_divisible=True)[0]
            scores = found.detection_scores
        else:  # top-k mode at the larger budget: its strongest `budget` are top-k at `budget`
            found = self.extractor(frame[None])[0]
            scores = found.keypoint_scores
        keep = torch.argsort(scores, descending=True)[:budget]
        keypoints, descriptors = found.keypoints[keep], found.descriptors[keep]
        return keypoints.numpy().astype(np.float64), descriptors.numpy().astype(np.float32)


def _glue_input(features: LocalFeatures) -> dict[str, torch.Tensor]:
    points = features.frame_points if features.frame_points is not None else features.points
    size = features.frame_size or (features.width, features.height)
    return {
        "keypoints": torch.from_numpy(np.ascontiguousarray(points, np.float32))[None],
        "descriptors": torch.from_numpy(np.ascontiguousarray(features.descriptors, np.float32))[None],
        "image_size": torch.tensor([size], dtype=torch.float32),
    }


def _turned_frame(image: np.ndarray, max_side: int, rotation_deg: float) -> tuple[torch.Tensor, np.ndarray]:
    """The image as a [3, H, W] float tensor in [0, 1], scaled to `max_side` and turned clockwise by
    `rotation_deg` on a canvas no longer than that (black outside), and the 3 x 3 map image -> frame."""
    height, width = image.shape[:2]
    scale = min(1.0, max_side / max(height, width))
    pixels = torch.from_numpy(np.array(_rgb(image))).permute(2, 0, 1).float() / 255.0
    theta = math.radians(rotation_deg)
    cos, sin = math.cos(theta), math.sin(theta)
    # The turned image's bounding box, cut to the long side: a 45 deg turn loses the corners (~1/5 of the
    # area) rather than paying twice the pixels.
    side = scale * max(width, height)
    out_w = max(1, round(min(side, scale * (abs(width * cos) + abs(height * sin)))))
    out_h = max(1, round(min(side, scale * (abs(width * sin) + abs(height * cos)))))
    # y points down, so this matrix turns clockwise on screen; about the image's centre to the canvas's.
    turn = np.array([[cos, -sin], [sin, cos]]) * scale
    centre_in, centre_out = (
        np.array([(width - 1) / 2, (height - 1) / 2]),
        np.array([(out_w - 1) / 2, (out_h - 1) / 2]),
    )
    to_frame = np.eye(3)
    to_frame[:2, :2], to_frame[:2, 2] = turn, centre_out - turn @ centre_in
    if rotation_deg % 360 == 0 and scale == 1.0:
        return pixels, to_frame
    return _warp(pixels, to_frame, out_w, out_h), to_frame


def _warp(pixels: torch.Tensor, to_frame: np.ndarray, out_w: int, out_h: int) -> torch.Tensor:
    """Resample [3, H, W] into an (out_h, out_w) frame: frame pixel p reads the image at to_frame^-1 p
    (bilinear; antialiased first when shrinking, so small features are not aliased away)."""
    scale = float(np.sqrt(abs(np.linalg.det(to_frame[:2, :2]))))
    if scale < 0.99:  # shrink with area averaging first, then turn at the frame's scale
        height, width = pixels.shape[-2:]
        size = (max(1, round(height * scale)), max(1, round(width * scale)))
        pixels = torch.nn.functional.interpolate(pixels[None], size=size, mode="area")[0]
        sx, sy = size[1] / width, size[0] / height  # area pixels: centres at (i + 0.5) / s - 0.5
        shrink = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
        to_frame = to_frame @ np.linalg.inv(shrink)
    height, width = pixels.shape[-2:]
    back = np.linalg.inv(to_frame)
    xs, ys = np.meshgrid(np.arange(out_w, dtype=np.float64), np.arange(out_h, dtype=np.float64))
    source = np.stack([xs, ys], -1) @ back[:2, :2].T + back[:2, 2]
    grid = torch.from_numpy(source).float()
    grid[..., 0] = grid[..., 0] * 2 / max(width - 1, 1) - 1  # align_corners=True: pixel centres at +-1
    grid[..., 1] = grid[..., 1] * 2 / max(height - 1, 1) - 1
    return torch.nn.functional.grid_sample(
        pixels[None], grid[None], align_corners=True, padding_mode="zeros"
    )[0]


def _rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 2:
        return np.repeat(image[..., None], 3, axis=2)
    return image[..., :3]


def _extractor(name: str, path: Path, max_keypoints: int) -> torch.nn.Module:
    from kornia.feature import ALIKED, DISK

    state = torch.load(path, map_location="cpu", weights_only=True)
    if name == "disk":
        model = DISK(desc_dim=128)
        model.load_state_dict(state["extractor"])
    else:
        # top-k mode: the `max_keypoints` strongest maxima, whatever the image's contrast
        model = ALIKED(model_name="aliked-n16", max_num_keypoints=max_keypoints, detection_threshold=0.0)
        model.load_state_dict(state)
    return model.eval()


def _lightglue(path: Path) -> torch.nn.Module:
    from kornia.feature import LightGlue

    glue = LightGlue(
        features=None, input_dim=128, filter_threshold=FILTER_THRESHOLD, width_confidence=WIDTH_CONFIDENCE
    )
    state = torch.load(path, map_location="cpu", weights_only=True)
    # the released checkpoints' key names (kornia's loader renames them too)
    for i in range(glue.conf.n_layers):
        state = {
            k.replace(f"self_attn.{i}.", f"transformers.{i}.self_attn.").replace(
                f"cross_attn.{i}.", f"transformers.{i}.cross_attn."
            ): v
            for k, v in state.items()
        }
    missing, unexpected = glue.load_state_dict(state, strict=False)
    # The DISK checkpoint also holds an unused `log_assignment.N.r` per layer (kornia's loader ignores it).
    unexpected = [k for k in unexpected if not re.fullmatch(r"log_assignment\.\d+\.r", k)]
    if unexpected or set(missing) - {"confidence_thresholds"}:
        raise IndexConfigError(f"{path} is not a LightGlue checkpoint for 128-d features")
    return glue.eval()
