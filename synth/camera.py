"""Cameras: the nadir satellite tile and the orbiting, descending drone views, with per-view variation.

Pixel coordinates are continuous, pixel ``i`` spanning [i, i + 1] (PIL's transform convention).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from synth.scene import Location

# Drone rings (altitude, horizontal distance to the target) in metres, highest first as in University-1652.
RINGS = ((150.0, 150.0), (105.0, 95.0), (70.0, 55.0))
VIEWS = 301  # seed-sequence purpose
HAZE_M = 600.0  # distance scale of the aerial haze (ground and buildings alike)


@dataclass(frozen=True)
class Camera:
    """``P`` maps homogeneous world points (east, north, up, 1) to continuous pixels of a ``size`` view."""

    P: np.ndarray
    size: int
    position: np.ndarray | None = None  # None: orthographic nadir camera
    focal: float = 1.0  # pixels per metre at unit depth (orthographic: pixels per metre)

    @property
    def ortho(self) -> bool:
        return self.position is None

    def scaled(self, factor: int) -> Camera:
        P = np.diag([factor, factor, 1.0]) @ self.P
        return Camera(P, self.size * factor, self.position, self.focal * factor)

    def project(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world points -> (N, 2) pixels and (N,) depths (1 for orthographic cameras)."""
        h = pts @ self.P[:, :3].T + self.P[:, 3]
        depth = h[:, 2]
        return h[:, :2] / np.where(np.abs(depth) < 1e-9, 1e-9, depth)[:, None], depth


@dataclass(frozen=True)
class Look:
    """Per-view photometric variation (exposure, white balance, optics, sensor)."""

    gain: float = 1.0
    gamma: float = 1.0
    warmth: float = 0.0
    saturation: float = 1.0
    blur: float = 0.0
    noise: float = 0.0
    vignette: float = 0.0
    haze: float = 0.0
    haze_rgb: tuple[int, int, int] = (200, 208, 218)
    seed: tuple[int, ...] = (0,)


@dataclass(frozen=True)
class View:
    camera: Camera
    look: Look


def satellite_camera(east: float, north: float, size: int, gsd: float) -> Camera:
    """North-up nadir orthographic tile of ``size`` pixels at ``gsd`` metres per pixel centred on a point."""
    west, top = east - size * gsd / 2, north + size * gsd / 2
    P = np.array([[1 / gsd, 0, 0, -west / gsd], [0, -1 / gsd, 0, top / gsd], [0, 0, 0, 1.0]])
    return Camera(P, size, None, 1 / gsd)


def look_at(
    position: np.ndarray, target: np.ndarray, fov_deg: float, size: int, roll_deg: float = 0.0
) -> Camera:
    """Pinhole camera at ``position`` aimed at ``target``, rolled about its axis; square ``size`` pixels."""
    forward = (target - position) / np.linalg.norm(target - position)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    return _pinhole(position, forward, right, fov_deg, size, roll_deg)


def heading_camera(
    position: np.ndarray, heading_deg: float, pitch_deg: float, fov_deg: float, size: int
) -> Camera:
    """Pinhole camera looking along ``heading_deg`` (clockwise from north), tilted ``pitch_deg`` below the
    horizon (90 = nadir, the image top then pointing along the heading); square ``size`` pixels."""
    h, p = math.radians(heading_deg), math.radians(pitch_deg)
    forward = np.array([math.sin(h) * math.cos(p), math.cos(h) * math.cos(p), -math.sin(p)])
    right = np.array([math.cos(h), -math.sin(h), 0.0])  # also defined at nadir, unlike forward x up
    return _pinhole(position, forward, right, fov_deg, size)


def _pinhole(
    position: np.ndarray,
    forward: np.ndarray,
    right: np.ndarray,
    fov_deg: float,
    size: int,
    roll_deg: float = 0.0,
) -> Camera:
    down = np.cross(forward, right)
    c, s = math.cos(math.radians(roll_deg)), math.sin(math.radians(roll_deg))
    R = np.stack([c * right + s * down, -s * right + c * down, forward])
    focal = size / 2 / math.tan(math.radians(fov_deg) / 2)
    K = np.array([[focal, 0, size / 2], [0, focal, size / 2], [0, 0, 1.0]])
    P = K @ np.hstack([R, -(R @ position)[:, None]])
    return Camera(P, size, np.asarray(position, dtype=np.float64), focal)


def view_rings(views: int) -> list[int]:
    """Ring of each view, highest ring first; headings then go round the full circle within every ring."""
    return [1] if views == 1 else [0, 2] if views == 2 else [k % 3 for k in range(views)]


def drone_views(seed: int, location: Location, views: int, size: int) -> list[View]:
    """``views`` cameras orbiting and descending around the target, sorted by ring then heading."""
    rings = view_rings(views)
    start = np.random.default_rng([seed, VIEWS, int(location.id)]).uniform(0, 2 * math.pi)
    order = sorted(range(views), key=lambda k: (rings[k], k))
    return [_drone_view(seed, location, k, rings[k], start + 2 * math.pi * k / views, size) for k in order]


def _drone_view(seed: int, location: Location, k: int, ring: int, heading: float, size: int) -> View:
    rng = np.random.default_rng([seed, VIEWS, int(location.id), k + 1])
    altitude, radius = (v * rng.uniform(0.95, 1.05) for v in RINGS[ring])
    heading += rng.uniform(-0.08, 0.08)
    position = np.array(
        [location.east + radius * math.sin(heading), location.north + radius * math.cos(heading), altitude]
    )
    target = np.array(
        [location.east + rng.normal(0, 2), location.north + rng.normal(0, 2), 0.35 * location.target_top]
    )
    camera = look_at(position, target, rng.uniform(52, 58), size, rng.normal(0, 1.5))
    return View(camera, drone_look(rng, size, (seed, VIEWS, int(location.id), k + 1, 1)))


def drone_look(rng: np.random.Generator, size: int, noise_seed: tuple[int, ...]) -> Look:
    """A drone photo's photometric variation, drawn from `rng` (exposure, optics, sensor, haze)."""
    return Look(
        gain=rng.uniform(0.82, 1.15),
        gamma=rng.uniform(0.9, 1.1),
        warmth=rng.uniform(-0.06, 0.06),
        saturation=rng.uniform(0.85, 1.1),
        blur=rng.uniform(0.0, 0.8) * size / 256,
        noise=rng.uniform(0.004, 0.015),
        vignette=rng.uniform(0.0, 0.25),
        haze=rng.uniform(0.15, 0.45),
        haze_rgb=tuple(int(v) for v in rng.integers(185, 225, 3)),
        seed=noise_seed,
    )


def satellite_view(seed: int, location: Location, size: int, gsd: float) -> View:
    look = Look(noise=0.006, seed=(seed, VIEWS, int(location.id), 0, 1))
    return View(satellite_camera(location.east, location.north, size, gsd), look)
