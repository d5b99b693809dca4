"""Synthetic UAV flights over a world (`asa-synth --flights N`): smooth paths with turns, and frames along
them that look ahead along the path (not at a target, unlike the benchmark's orbiting views), with the
ground truth a tracker is measured against.

A path is integrated in 5 m steps: straight legs and turns of 150-400 m radius alternate, and a path that
leaves its box turns back towards the box's centre at the tightest radius. Frames are taken every
`spacing_m` along the path at a constant altitude, speed and pitch. Everything is seeded per flight.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from model.poses import POSES_FILE, Pose, write_poses
from synth.camera import View, drone_look, heading_camera
from synth.scene import SynthError

if TYPE_CHECKING:
    from synth.world import World

FLIGHTS = 303  # seed-sequence purpose
STEP_M = 5.0  # integration step of a path
TURN_RADIUS_M = (150.0, 400.0)  # tightest and widest turn
LEG_M = (100.0, 300.0)  # length of a straight leg or a turn
FOV_DEG = 55.0
EDGE_MARGIN_M = 60.0  # painted ground kept beyond the farthest ground a frame sees
FAR_ELEVATION_DEG = 10.0  # the far reach of an oblique frame is taken at no flatter a ray than this


@dataclass(frozen=True)
class FlightSpec:
    """How many flights to render and how (pitch: degrees below the horizon, 90 = nadir)."""

    count: int = 0
    length_m: float = 1000.0
    spacing_m: float = 30.0
    altitude_m: float = 120.0
    pitch_deg: float = 45.0
    speed_m_s: float = 10.0
    size_px: int = 0  # frame side; 0: the set's --size (a real camera's frames are larger than its tiles)

    def validate(self) -> None:
        if self.count < 0:
            raise SynthError(f"--flights must be >= 0, got {self.count}")
        if not self.count:
            return
        checks = {  # flag: (value, within its range, the range in words)
            "--flight-length-m": (self.length_m, self.length_m >= 50, ">= 50"),
            "--frame-spacing-m": (
                self.spacing_m,
                1 <= self.spacing_m <= self.length_m,
                "in [1, flight length]",
            ),
            "--altitude-m": (self.altitude_m, 10 <= self.altitude_m <= 1000, "in [10, 1000]"),
            "--pitch-deg": (self.pitch_deg, 20 <= self.pitch_deg <= 90, "in [20, 90] (90 = nadir)"),
            "--speed-m-s": (self.speed_m_s, 0 < self.speed_m_s <= 100, "in (0, 100]"),
            "--flight-size": (self.size_px, self.size_px == 0 or 32 <= self.size_px <= 2048, "in [32, 2048]"),
        }
        for flag, (value, ok, limit) in checks.items():
            if not ok:
                raise SynthError(f"{flag} must be {limit}, got {value:g}")

    @property
    def look_ahead_m(self) -> float:
        """Horizontal distance from the camera to the ground point at the image centre."""
        return self.altitude_m / math.tan(math.radians(self.pitch_deg))

    @property
    def box_half_m(self) -> float:
        """Half side of the square (centred on the world's origin) that the paths stay in."""
        return max(self.length_m / 4, 200.0)

    @property
    def reach_m(self) -> float:
        """Horizontal distance from the camera to the farthest ground its frame shows: the top edge's ray
        (pitch - FOV / 2 below the horizon, at least `FAR_ELEVATION_DEG`), or the half footprint of a
        nadir frame's corner, whichever is farther."""
        top = math.radians(max(self.pitch_deg - FOV_DEG / 2, FAR_ELEVATION_DEG))
        corner = self.altitude_m * math.tan(math.radians(FOV_DEG / 2)) * math.sqrt(2)
        return max(self.altitude_m / math.tan(top), corner)

    def world_half_m(self) -> float:
        """Half side the world needs so that all the ground every frame shows is painted (a frame that sees
        past the world's edge is one no real flight has)."""
        return self.box_half_m + self.reach_m + EDGE_MARGIN_M if self.count else 0.0


@dataclass(frozen=True)
class Frame:
    file: str
    time_s: float
    east: float
    north: float
    altitude_m: float
    heading_deg: float
    pitch_deg: float

    def centre_ground(self, look_ahead_m: float) -> tuple[float, float]:
        """(east, north) of the flat-ground point at the image centre."""
        h = math.radians(self.heading_deg)
        return self.east + look_ahead_m * math.sin(h), self.north + look_ahead_m * math.cos(h)


def flight_path(seed: int, flight: int, spec: FlightSpec, box_half: float) -> np.ndarray:
    """[n, 3] (east, north, heading in degrees) every STEP_M metres over `spec.length_m`."""
    rng = np.random.default_rng([seed, FLIGHTS, flight])
    east, north = rng.uniform(-0.5 * box_half, 0.5 * box_half, 2)
    heading = rng.uniform(0, 2 * math.pi)
    leg_left, turn = 0.0, 0.0  # metres left in the current leg; turn rate in rad per metre
    samples = [(east, north, heading)]
    for _ in range(round(spec.length_m / STEP_M)):
        if leg_left <= 0:
            leg_left = rng.uniform(*LEG_M)
            turn = 0.0 if rng.random() < 0.4 else rng.choice([-1, 1]) / rng.uniform(*TURN_RADIUS_M)
        if max(abs(east), abs(north)) > box_half:  # steer home at the tightest radius
            bearing = math.atan2(-east, -north)
            off = (bearing - heading + math.pi) % (2 * math.pi) - math.pi
            turn, leg_left = math.copysign(1 / TURN_RADIUS_M[0], off), STEP_M
        heading = (heading + turn * STEP_M) % (2 * math.pi)
        east, north = east + STEP_M * math.sin(heading), north + STEP_M * math.cos(heading)
        leg_left -= STEP_M
        samples.append((east, north, heading))
    path = np.array(samples)
    path[:, 2] = np.degrees(path[:, 2])
    return path


def flight_frames(seed: int, flight: int, spec: FlightSpec, box_half: float) -> list[Frame]:
    """The frames of one flight: every `spacing_m` along its path (interpolated), first at the start."""
    path = flight_path(seed, flight, spec, box_half)
    count = int(spec.length_m // spec.spacing_m) + 1
    frames = []
    for k in range(count):
        at = k * spec.spacing_m / STEP_M
        i = min(int(at), len(path) - 2)
        east, north = path[i, :2] + (at - i) * (path[i + 1, :2] - path[i, :2])
        heading = math.degrees(math.atan2(*(path[i + 1, :2] - path[i, :2]))) % 360  # the chord's direction
        frames.append(
            Frame(f"frame-{k + 1:04d}.jpeg", round(k * spec.spacing_m / spec.speed_m_s, 3), float(east),
                  float(north), spec.altitude_m, heading, spec.pitch_deg)
        )  # fmt: skip
    return frames


def frame_view(seed: int, flight: int, index: int, frame: Frame, size: int) -> View:
    """The camera of a frame and a photometric look: one per flight, with per-frame sensor noise."""
    rng = np.random.default_rng([seed, FLIGHTS, flight, 0])
    position = np.array([frame.east, frame.north, frame.altitude_m])
    camera = heading_camera(position, frame.heading_deg, frame.pitch_deg, FOV_DEG, size)
    return View(camera, drone_look(rng, size, (seed, FLIGHTS, flight, index + 1)))


def paths_box(world: World, spec: FlightSpec) -> float:
    """The half side of the paths' box in this world: the spec's, or less when the world is smaller."""
    west, south, east, north = world.info["extent_m"]
    edge = min(-west, -south, east, north)
    box = min(spec.box_half_m, edge - spec.reach_m - EDGE_MARGIN_M)
    if box < 50:
        raise SynthError(f"the world ({2 * edge:.0f} m across) is too small for these flights")
    return box


def write_flights(world: World, seed: int, spec: FlightSpec, size: int, out: Path, progress: bool) -> None:
    """Render every flight into OUT/flights/flight-NN/ (frames and poses.csv); frames are `spec.size_px`
    square, or `size` (the set's) when that is 0."""
    from tqdm import tqdm

    from synth.render import jpeg_bytes, render_view

    box = paths_box(world, spec)
    size = spec.size_px or size
    plans = [(k, flight_frames(seed, k, spec, box)) for k in range(spec.count)]
    bar = tqdm(total=sum(len(f) for _, f in plans), desc="flights", unit="frame", disable=not progress)
    for k, frames in plans:
        folder = out / "flights" / f"flight-{k + 1:02d}"
        folder.mkdir(parents=True, exist_ok=True)
        rows = []
        for index, frame in enumerate(frames):
            view = frame_view(seed, k, index, frame, size)
            (folder / frame.file).write_bytes(jpeg_bytes(render_view(world, world.ground, view)))
            rows.append(_pose(world, frame, spec.look_ahead_m))
            bar.update()
        write_poses(folder / POSES_FILE, rows)
    bar.close()


def _pose(world: World, frame: Frame, look_ahead_m: float) -> Pose:
    centre = frame.centre_ground(look_ahead_m)
    lon, lat = world.frame.to_lonlat(np.array([frame.east, centre[0]]), np.array([frame.north, centre[1]]))
    return Pose(
        frame.file, frame.time_s, float(lat[0]), float(lon[0]), frame.altitude_m, frame.heading_deg,
        frame.pitch_deg, float(lat[1]), float(lon[1]),
    )  # fmt: skip


def flights_metadata(spec: FlightSpec) -> dict:
    """The `flights` entry of synth.json."""
    return asdict(spec) | {"fov_deg": FOV_DEG, "look_ahead_m": round(spec.look_ahead_m, 3)}
