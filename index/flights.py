"""UAV flight records: the photos of one flight folder, positioned from EXIF GPS and an optional pose table.

Rules:
- Images: the folder's files (not sub-folders) with an image suffix of `model.images` (.jpg/.jpeg/.png/
  .tif/.tiff/.webp/.bmp) in any case, sorted by file name; names starting with "." (macOS "._*" side
  files) are ignored. Only headers are read, never pixels; a PNG whose EXIF chunk comes after its pixel
  data counts as having no EXIF.
- Unreadable files (not an image, or a header Pillow cannot parse) are skipped and named in one
  `FlightRecordWarning`. A file whose header parses but whose pixel data is truncated is kept: that only
  shows when the describer decodes it.
- Position: EXIF GPS (degrees/minutes/seconds with N/S/E/W refs; altitude negative when GPSAltitudeRef is
  1). A GPS block with latitude and longitude both exactly 0 is a receiver without a fix: no position.
  Heading is GPSImgDirection (the camera's direction), else the camera's yaw in the XMP packet where a
  maker writes one (`photo_heading`: DJI's GimbalYawDegree, then FlightYawDegree; senseFly's Yaw), taken
  as the direction the image's top points; GPSTrack (direction of travel) only goes to
  `extra["gps_track"]`.
- Time: DateTimeOriginal (else DateTime) with its sub-seconds, as ISO 8601; with the EXIF offset
  (OffsetTimeOriginal / OffsetTime) if the camera wrote one, otherwise naive camera-local time. The GPS
  UTC time, when present, goes to `extra["gps_time_utc"]`.
- Pose table: any *.txt/*.csv in the folder whose first non-comment line is a header with fileName,
  latitude and longitude columns (case-insensitive; tab- or comma-separated; lines starting with "#" are
  comments), like senseFly's geoinfo_*.txt. Rows match images by file name (case-insensitive, directories
  in the table ignored) and override EXIF value by value: latitude, longitude, altitude, heading. Altitude
  is `altitude_wgs84` (ellipsoidal), else `altitude_amsl`, else `altitude`: the keio camera's EXIF
  altitude equals its table's altitude_wgs84, so table and EXIF-only records share a datum. Both table
  altitudes, pitch and roll are kept in `extra`. A malformed table row raises `FlightRecordError`.
- Headings are normalised to [0, 360).
"""

from __future__ import annotations

import csv
import math
import os
import re
import warnings
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path, PureWindowsPath
from typing import Any

from PIL import Image

from index.errors import FlightRecordError
from index.records import GalleryRecord
from model.images import PIL_FORMATS, is_image_name
from model.tables import optional_number

POSE_TABLE_SUFFIXES = frozenset({".txt", ".csv"})

_GPS_IFD, _EXIF_IFD = 0x8825, 0x8769
_DATETIME, _DATETIME_ORIGINAL = 0x0132, 0x9003
_OFFSET, _OFFSET_ORIGINAL = 0x9010, 0x9011
_SUBSEC, _SUBSEC_ORIGINAL = 0x9290, 0x9291
_TABLE_NUMBERS = (
    "latitude",
    "longitude",
    "altitude_wgs84",
    "altitude_amsl",
    "altitude",
    "heading",
    "pitch",
    "roll",
)


class FlightRecordWarning(UserWarning):
    """Images of a flight folder that were skipped."""


@dataclass
class _Position:
    lat: float | None = None
    lon: float | None = None
    altitude: float | None = None
    heading: float | None = None
    timestamp: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def read_flight(directory: str | os.PathLike[str]) -> list[GalleryRecord]:
    """One record per image of the flight folder, in file-name order (see the module doc for the rules)."""
    folder = Path(directory).resolve()
    if not folder.is_dir():
        raise FlightRecordError(f"{folder}: not a directory")
    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    poses = _read_pose_tables([p for p in files if p.suffix.lower() in POSE_TABLE_SUFFIXES])
    records, skipped = [], []
    for path in (p for p in files if is_image_name(p.name)):
        try:
            found = _read_exif(path)
        except Exception as e:  # whatever a broken file makes Pillow raise, one file must not stop a build
            skipped.append(f"{path.name} ({type(e).__name__}: {e})")
            continue
        records.append(_record(folder, path, found, poses.get(path.name.lower())))
    if skipped:
        warnings.warn(
            FlightRecordWarning(
                f"{folder}: skipped {len(skipped)} unreadable image(s): {'; '.join(skipped)}"
            ),
            stacklevel=2,
        )
    if unplaced := sum(not r.has_position for r in records):
        warnings.warn(
            FlightRecordWarning(
                f"{folder}: {unplaced} of {len(records)} photo(s) have no position (no EXIF GPS, no pose "
                "table with fileName, latitude, longitude): indexed, but not placed on a map or tracked over"
            ),
            stacklevel=2,
        )
    return records


def _record(folder: Path, path: Path, exif: _Position, pose: dict[str, Any] | None) -> GalleryRecord:
    extra = dict(exif.extra)
    lat, lon, altitude, heading = exif.lat, exif.lon, exif.altitude, exif.heading
    extra["position_source"] = "exif" if lat is not None else None
    extra["altitude_source"] = "exif" if altitude is not None else None
    if pose is not None:
        extra["pose_table"] = pose["table"]
        if pose["latitude"] is not None and pose["longitude"] is not None:
            lat, lon, extra["position_source"] = pose["latitude"], pose["longitude"], "pose_table"
        for column in ("altitude_wgs84", "altitude_amsl", "altitude"):
            if pose[column] is not None:
                altitude, extra["altitude_source"] = pose[column], f"pose_table:{column}"
                break
        for column in ("altitude_wgs84", "altitude_amsl", "pitch", "roll"):
            if pose[column] is not None:
                extra[column] = pose[column]
        if pose["heading"] is not None:
            heading = pose["heading"] % 360.0
    return GalleryRecord(
        name=path.name,
        source="flight",
        path=str(folder / path.name),
        lat=lat,
        lon=lon,
        altitude=altitude,
        heading=heading,
        timestamp=exif.timestamp,
        flight=folder.name,
        extra={k: v for k, v in extra.items() if v is not None},
    )


# --- EXIF -------------------------------------------------------------------------------------------


def _read_exif(path: Path) -> _Position:
    """GPS position, heading and capture time from the header (Image.open is lazy: no pixels decoded)."""
    with Image.open(path, formats=PIL_FORMATS) as image:
        found = _Position(extra={"width": image.width, "height": image.height})
        if image.format == "PNG" and "exif" not in image.info:
            return found  # Pillow would decode the pixels to look for a late eXIf chunk
        exif = image.getexif()
        gps, sub = exif.get_ifd(_GPS_IFD), exif.get_ifd(_EXIF_IFD)
        found.heading = photo_heading(image)
    _read_gps(gps, found)
    found.timestamp = _capture_time(sub, exif)
    return found


# XMP yaw tags, most specific first, as attribute (tag="12.5") or element (<tag>12.5</tag>)
_XMP_YAW = ("drone-dji:GimbalYawDegree", "drone-dji:FlightYawDegree", "sensefly:Yaw")


def photo_heading(image: Image.Image) -> float | None:
    """The camera's heading (degrees clockwise from north, [0, 360)) from an opened image's header:
    EXIF GPSImgDirection, else an XMP yaw (`_XMP_YAW`); None when it writes neither."""
    direction = _number(image.getexif().get_ifd(_GPS_IFD).get(17))
    if direction is None:
        direction = _xmp_yaw(image.info.get("xmp"))
    return None if direction is None else direction % 360.0


def _xmp_yaw(xmp: Any) -> float | None:
    if isinstance(xmp, bytes):
        xmp = xmp.decode("utf-8", "replace")
    if not isinstance(xmp, str):
        return None
    for tag in _XMP_YAW:
        found = re.search(rf'{tag}\s*=\s*"([^"]*)"|<{tag}>([^<]*)</{tag}>', xmp)
        if found and (value := _number((found.group(1) or found.group(2) or "").strip())) is not None:
            return value
    return None


def _read_gps(gps: dict[int, Any], out: _Position) -> None:
    lat = _coordinate(gps.get(2), gps.get(1), "N", "S", 90)
    lon = _coordinate(gps.get(4), gps.get(3), "E", "W", 180)
    if lat is not None and lon is not None and not (lat == 0 and lon == 0):
        out.lat, out.lon = lat, lon
    if (altitude := _number(gps.get(6))) is not None:
        out.altitude = -altitude if _byte(gps.get(5)) == 1 else altitude
    if _number(gps.get(17)) is not None and _text(gps.get(16)) == "M":  # the heading: `photo_heading`
        out.extra["heading_ref"] = "magnetic"
    if (track := _number(gps.get(15))) is not None:
        out.extra["gps_track"] = track % 360.0
    if (utc := _gps_time(gps.get(29), gps.get(7))) is not None:
        out.extra["gps_time_utc"] = utc


def _number(value: Any) -> float | None:
    try:
        x = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return x if math.isfinite(x) else None


def _text(value: Any) -> str:
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    return value.strip("\x00 ").upper() if isinstance(value, str) else ""


def _byte(value: Any) -> int | None:
    if isinstance(value, bytes):
        return value[0] if value else None
    return value if isinstance(value, int) else None


def _coordinate(value: Any, ref: Any, positive: str, negative: str, limit: float) -> float | None:
    """Degrees from EXIF (degrees, minutes, seconds) rationals and a hemisphere ref."""
    parts = value if isinstance(value, tuple | list) else (value,)
    numbers = [_number(v) for v in parts[:3]]
    if not numbers or None in numbers:
        return None
    degrees = sum(x / 60**i for i, x in enumerate(numbers))
    hemisphere = _text(ref)
    if hemisphere not in ("", positive, negative) or abs(degrees) > limit:
        return None
    return -degrees if hemisphere == negative else degrees


def _gps_time(date: Any, time: Any) -> str | None:
    if not isinstance(date, str) or not isinstance(time, tuple) or len(time) != 3:
        return None
    hms = [_number(v) for v in time]
    if None in hms:
        return None
    try:
        day = datetime.strptime(date.strip("\x00 "), "%Y:%m:%d").replace(tzinfo=UTC)
    except ValueError:
        return None
    return (day + timedelta(hours=hms[0], minutes=hms[1], seconds=hms[2])).isoformat()


def _capture_time(sub: dict[int, Any], ifd0: Any) -> str | None:
    for stamp, subsec, offset in (
        (sub.get(_DATETIME_ORIGINAL), sub.get(_SUBSEC_ORIGINAL), sub.get(_OFFSET_ORIGINAL)),
        (ifd0.get(_DATETIME), sub.get(_SUBSEC), sub.get(_OFFSET)),
    ):
        if (parsed := _exif_datetime(stamp, subsec, offset)) is not None:
            return parsed
    return None


def _exif_datetime(stamp: Any, subsec: Any, offset: Any) -> str | None:
    """'YYYY:MM:DD HH:MM:SS' plus optional sub-seconds and '+HH:MM' offset as ISO 8601; None if blank."""
    if not isinstance(stamp, str):
        return None
    try:
        moment = datetime.strptime(stamp.strip("\x00 "), "%Y:%m:%d %H:%M:%S")
    except ValueError:  # blank ("    :  :     :  :  ") or zero dates
        return None
    digits = subsec.strip("\x00 ") if isinstance(subsec, str) else ""
    if digits.isdigit():
        moment = moment.replace(microsecond=int(digits[:6].ljust(6, "0")))
    zone = offset.strip("\x00 ") if isinstance(offset, str) else ""
    if match := re.fullmatch(r"([+-])(\d\d):(\d\d)", zone):
        delta = timedelta(hours=int(match[2]), minutes=int(match[3]))
        moment = moment.replace(tzinfo=timezone(delta if match[1] == "+" else -delta))
    return moment.isoformat()


# --- pose tables ------------------------------------------------------------------------------------


def _read_pose_tables(paths: list[Path]) -> dict[str, dict[str, Any]]:
    """Rows of every pose table among `paths`, keyed by lower-case file name; other text files are ignored."""
    poses: dict[str, dict[str, Any]] = {}
    for path in paths:
        for key, row in _read_pose_table(path):
            if key in poses:
                raise FlightRecordError(f"{path}: {key} is also in {poses[key]['table']}")
            poses[key] = row
    return poses


def _read_pose_table(path: Path) -> list[tuple[str, dict[str, Any]]]:
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError):
        return []  # not a text table
    content = [
        (n, line) for n, line in enumerate(lines, 1) if line.strip() and not line.lstrip().startswith("#")
    ]
    if not content:
        return []
    delimiter = "\t" if "\t" in content[0][1] else ","
    header = [h.strip().lower() for h in next(csv.reader([content[0][1]], delimiter=delimiter))]
    if not {"filename", "latitude", "longitude"} <= set(header):
        return []
    rows = []
    for n, line in content[1:]:
        cells = dict(zip(header, next(csv.reader([line], delimiter=delimiter)), strict=False))
        name = PureWindowsPath(cells.get("filename", "").strip()).name  # also splits "/" paths
        if not name:
            raise FlightRecordError(f"{path}:{n}: no fileName")
        row: dict[str, Any] = {"table": path.name}
        for column in _TABLE_NUMBERS:
            row[column] = optional_number(cells.get(column), f"{path}:{n}", column, FlightRecordError)
        for column, limit in (("latitude", 90), ("longitude", 180)):
            if row[column] is not None and abs(row[column]) > limit:
                raise FlightRecordError(f"{path}:{n}: {column} {row[column]} out of range")
        rows.append((name.lower(), row))
    return rows
