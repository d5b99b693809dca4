"""Write a world's locations as a University-1652 tree, with geotags.csv and synth.json.

Every location is rendered independently (its randomness is keyed by seed, id and view index), so the
files are the same bytes whichever worker renders which location.
"""

from __future__ import annotations

import csv
import json
import multiprocessing
import os
import shutil
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from model.geotags import COLUMNS as GEOTAG_COLUMNS
from synth import scene as S
from synth.camera import RINGS, drone_views, satellite_view
from synth.export import check_export, export_world  # rasterio is imported only when exporting
from synth.flight import FlightSpec, flights_metadata
from synth.geo import footprint_geojson
from synth.render import JPEG_QUALITY, SUPERSAMPLE, jpeg_bytes, render_view
from synth.scene import Location, SynthError
from synth.world import World, build_world

VERSION = 1
OUTPUTS = ("train", "test", "flights", "geotags.csv", "synth.json")
MIN_SIZE = 32


@dataclass(frozen=True)
class SynthConfig:
    """What to generate; ``world`` is an optional GeoTIFF path (default: a procedural city)."""

    out: Path
    seed: int
    train_locations: int = 160
    test_locations: int = 60
    distractors: int = 20
    views: int = 12
    size: int = 256
    world: str | None = None
    workers: int = 1
    overwrite: bool = False
    export_world: Path | None = None  # also write the whole world as a GeoTIFF orthomosaic here
    flights: FlightSpec = field(default_factory=FlightSpec)  # UAV flights over the world (count 0: none)

    @property
    def ground_resolution_m(self) -> float:
        return S.TILE_FOOTPRINT_M / self.size

    def validate(self) -> None:
        counts = {"--train-locations": self.train_locations, "--test-locations": self.test_locations}
        counts["--distractors"] = self.distractors
        for flag, value in counts.items():
            if value < 0:
                raise SynthError(f"{flag} must be >= 0, got {value}")
        if sum(counts.values()) == 0 and not self.flights.count:
            raise SynthError("nothing to generate: all location counts are 0 and no --flights")
        if self.views < 1:
            raise SynthError(f"--views must be >= 1, got {self.views}")
        if self.size < MIN_SIZE:
            raise SynthError(f"--size must be >= {MIN_SIZE} pixels, got {self.size}")
        if self.workers < 1:
            raise SynthError(f"--workers must be >= 1, got {self.workers}")
        self.flights.validate()
        if self.flights.count and self.world is not None:
            raise SynthError("--flights: flights over a --world GeoTIFF are not supported yet")
        if self.export_world is not None:
            check_export(self.export_world, from_raster=self.world is not None)


def load_world(config: SynthConfig) -> World:
    """The procedural world of the seed, or the ``--world`` raster's."""
    counts = (config.train_locations, config.test_locations, config.distractors)
    if config.world is None:
        return build_world(config.seed, *counts, min_half_m=config.flights.world_half_m())
    from synth.raster import raster_world  # rasterio only when asked for

    return raster_world(config.world, config.seed, *counts)


def generate(config: SynthConfig, progress: bool = True) -> dict[str, Any]:
    """Render and write the whole set; returns the synth.json content."""
    config.validate()
    out = Path(config.out)
    _check_out(out, config.overwrite)
    world = load_world(config)  # fails on a bad --world before anything is written
    _clear_out(out)
    meta = metadata(world, config)
    # written first: it marks the folder as ours, so an interrupted run can be redone with --overwrite
    (out / "synth.json").write_text(json.dumps(meta, indent=2) + "\n")
    _render_all(world, config, out, progress)
    _write_geotags(world, out / "geotags.csv")
    if config.flights.count:
        from synth.flight import write_flights

        write_flights(world, config.seed, config.flights, config.size, out, progress)
    if config.export_world is not None:
        export_world(world, config.export_world, config.ground_resolution_m, progress)
    return meta


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise SynthError(f"--out {out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise SynthError(
                f"--out {out}: exists and is not empty (pass --overwrite to replace a generated set)"
            )
        if not (out / "synth.json").is_file():
            raise SynthError(
                f"--out {out}: refusing to overwrite a folder without synth.json (not an asa-synth set)"
            )


def _clear_out(out: Path) -> None:
    """Remove only what a previous run wrote (other files in the folder stay), then make sure it exists."""
    for name in OUTPUTS:
        path = out / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
    out.mkdir(parents=True, exist_ok=True)


def metadata(world: World, config: SynthConfig) -> dict[str, Any]:
    """The content of synth.json: the generator, its parameters, sizes and the world's metadata."""
    params = asdict(config)
    for key in ("out", "workers", "overwrite", "world", "export_world", "flights"):
        params.pop(key)
    return {
        "generator": "asa-synth",
        "version": VERSION,
        **params,
        "ground_resolution_m": config.ground_resolution_m,
        "tile_footprint_m": S.TILE_FOOTPRINT_M,
        "jpeg_quality": JPEG_QUALITY,
        "drone": {"rings_altitude_radius_m": [list(r) for r in RINGS], "supersample": SUPERSAMPLE},
        "world": world.metadata(),
    } | ({"flights": flights_metadata(config.flights)} if config.flights.count else {})


# --------------------------------------------------------------------------- rendering and files


def location_files(world: World, location: Location, config: SynthConfig) -> dict[str, bytes]:
    """Relative path -> JPEG bytes of every file of one location."""
    patch = world.patch(location)
    sat_view = satellite_view(config.seed, location, config.size, config.ground_resolution_m)
    satellite = jpeg_bytes(render_view(world, patch, sat_view))
    views = drone_views(config.seed, location, config.views, config.size)
    drones = [jpeg_bytes(render_view(world, patch, v)) for v in views]
    i = location.id
    sat_dirs = {"train": ["train/satellite"], "test": ["test/query_satellite", "test/gallery_satellite"]}
    drone_dirs = {"train": ["train/drone"], "test": ["test/query_drone", "test/gallery_drone"]}
    sat_dirs["distractor"], drone_dirs["distractor"] = ["test/gallery_satellite"], ["test/gallery_drone"]
    files = {f"{d}/{i}/{i}.jpg": satellite for d in sat_dirs[location.split]}
    for d in drone_dirs[location.split]:
        files.update({f"{d}/{i}/image-{k + 1:02d}.jpeg": data for k, data in enumerate(drones)})
    return files


_STATE: dict[str, Any] = {}  # each render process's world and config (set once by _init_worker)


def _init_worker(world: World, config: SynthConfig) -> None:
    _STATE["world"], _STATE["config"] = world, config


def _write_location(index: int) -> str:
    world, config = _STATE["world"], _STATE["config"]
    location = world.locations[index]
    out = Path(config.out)
    for relative, data in location_files(world, location, config).items():
        path = out / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    return location.id


def _render_all(world: World, config: SynthConfig, out: Path, progress: bool) -> None:
    config = SynthConfig(**{**asdict(config), "out": out})
    indices = range(len(world.locations))
    workers = min(config.workers, len(indices))

    def bar() -> tqdm:
        return tqdm(total=len(indices), desc="asa-synth", unit="loc", file=sys.stderr, disable=not progress)

    if workers <= 1:
        _init_worker(world, config)
        with bar() as b:
            for _ in map(_write_location, indices):
                b.update()
        return
    # fork shares the painted world with the workers instead of pickling it to each of them
    methods = multiprocessing.get_all_start_methods()
    context = multiprocessing.get_context("fork" if "fork" in methods else None)
    with ProcessPoolExecutor(workers, context, _init_worker, (world, config)) as pool:
        done = pool.map(_write_location, indices)  # submits all: workers exist before tqdm's thread
        with bar() as b:
            for _ in done:
                b.update()


def _write_geotags(world: World, path: Path) -> None:
    half = S.TILE_FOOTPRINT_M / 2
    with path.open("w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(GEOTAG_COLUMNS)
        for loc in sorted(world.locations, key=lambda loc: loc.id):
            lon, lat = world.frame.to_lonlat(loc.east, loc.north)
            fp = footprint_geojson(world.frame, loc.east, loc.north, half)
            writer.writerow([loc.id, loc.split, f"{float(lat):.8f}", f"{float(lon):.8f}", fp])


def default_workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))
