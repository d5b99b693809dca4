"""Gallery sources: an image folder with a geotag table, GeoTIFF orthomosaics, UAV flight records; and the
one function that loads an item's pixels at the model's input size (the build)."""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from PIL import Image

from index.errors import SourceError
from index.records import GalleryRecord
from model.geotags import Geotag, read_geotag_table
from model.images import DECODE_ERRORS, IMAGE_SUFFIXES, is_image_name, open_rgb


def open_queries(paths: Sequence[str | Path], size: int) -> list[Image.Image]:
    """Query image files decoded as the service decodes uploads (upright RGB at the model's input size);
    SourceError names the first unreadable one."""
    images = []
    for path in paths:
        try:
            images.append(open_rgb(path, size))
        except DECODE_ERRORS as exc:
            raise SourceError(f"{path}: not a readable image ({exc})") from exc
    return images


def image_files(directory: Path) -> list[Path]:
    """Image files under `directory` (recursive, following symlinked folders), sorted by relative path;
    hidden files and folders skipped."""
    found = []
    for folder, subfolders, names in os.walk(directory, followlinks=True):
        subfolders[:] = [d for d in subfolders if not d.startswith(".")]
        found += [Path(folder, n) for n in names if is_image_name(n)]
    return sorted(found, key=lambda p: p.relative_to(directory).as_posix())


def image_folder_records(directory: str | Path, geotags: str | Path) -> list[GalleryRecord]:
    """One record per image under `directory`, positioned by the geotag table (`read_geotag_table`: keys
    are matched against an image's relative path, file name, stem and parent folder name; University-1652
    layout: the folder is the location id); unmatched images are kept with no position
    (extra['location'] is None).

    `name` is the matched location id when that location has a single image (a satellite gallery), else
    the image's relative path (a drone gallery, many views per location).
    """
    directory = Path(directory).resolve()
    if not directory.is_dir():
        raise SourceError(f"image folder not found: {directory}")
    table = read_geotag_table(geotags)
    files = image_files(directory)
    if not files:
        raise SourceError(f"{directory}: no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
    matches = [_match(f.relative_to(directory), table) for f in files]
    per_location: dict[str, int] = {}
    for key in matches:
        if key is not None:
            per_location[key] = per_location.get(key, 0) + 1
    records = []
    for file, key in zip(files, matches, strict=True):
        relative = file.relative_to(directory).as_posix()
        location = table.get(key) if key is not None else None
        records.append(
            GalleryRecord(
                name=key if key is not None and per_location[key] == 1 else relative,
                source="images",
                path=str(file),
                lat=location.lat if location else None,
                lon=location.lon if location else None,
                footprint=location.footprint if location else None,
                extra={"location": key, "relative_path": relative},
            )
        )
    return records


def _match(relative: Path, table: dict[str, Geotag]) -> str | None:
    candidates = [relative.as_posix(), relative.name, relative.stem]
    if len(relative.parts) > 1:
        candidates.append(relative.parts[-2])
    return next((c for c in candidates if c in table), None)


@dataclass(frozen=True)
class GeoTiffOptions:
    tile_size_m: float
    stride_m: float
    scales: Sequence[float] = (1.0,)
    max_nodata: float = 0.5


class RecordSource(Protocol):
    """What a build indexes: its records in order, and a line per source for the manifest."""

    def iter_records(self) -> Iterator[GalleryRecord]: ...

    def describe(self) -> list[str]: ...


@dataclass
class Sources:
    """What `asa-index build` was asked to index, in order: image folders, GeoTIFFs, flight folders."""

    images: list[tuple[Path, Path]] = field(default_factory=list)  # (folder, geotag table)
    geotiffs: list[Path] = field(default_factory=list)
    geotiff_options: GeoTiffOptions | None = None
    flights: list[Path] = field(default_factory=list)

    def describe(self) -> list[str]:
        return (
            [f"images:{folder} geotags:{table}" for folder, table in self.images]
            + [f"geotiff:{path}" for path in self.geotiffs]
            + [f"flights:{path}" for path in self.flights]
        )

    def iter_records(self) -> Iterator[GalleryRecord]:
        """The records of every source in order, produced as they are read (a raster's tiles by the
        chunk), so that a build never holds them all."""
        for folder, table in self.images:
            yield from image_folder_records(folder, table)
        if self.geotiffs:
            if self.geotiff_options is None:
                raise SourceError("GeoTIFF sources need --tile-size-m (and --stride-m)")
            from index.geotiff import plan_tiles

            o = self.geotiff_options
            for path in self.geotiffs:
                yield from plan_tiles(path, o.tile_size_m, o.stride_m, o.scales, o.max_nodata)
        if self.flights:
            from index.flights import read_flight

            for folder in self.flights:
                yield from read_flight(folder)


def load_item_image(record: GalleryRecord, size: int | None = None) -> Image.Image:
    """The item's pixels as RGB; with `size`, resized to size x size (see `model.images.open_rgb`)."""
    if record.source == "geotiff":
        from index import geotiff

        return geotiff.read_tile(record.path, record.window, size)
    return open_rgb(record.path, size)
