"""The pose table of a flight folder (`poses.csv`): per frame its time, the camera's position and attitude,
and the ground point at the image centre. The one writer (`asa-synth --flights`) and reader (`asa-track`,
its `--truth`, the benches) of it; torch-free.

Columns (`COLUMNS`, in this order when written): `file` (the frame's file name in the folder), `time_s`
(seconds, any origin), `lat`, `lon`, `altitude_m` (the camera above the ground), `heading_deg` (clockwise
from north), `pitch_deg` (below the horizon; 90 = nadir), `centre_lat`, `centre_lon` (the flat-ground
point at the image centre: what a tracker is measured against). Optional columns `east_m`, `north_m`: the
autopilot's displacement since the previous frame. Every column but `file` may be absent or empty.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable
from dataclasses import dataclass, fields
from pathlib import Path

from model.errors import PosesError
from model.tables import optional_number

POSES_FILE = "poses.csv"
COLUMNS = (
    "file", "time_s", "lat", "lon", "altitude_m", "heading_deg", "pitch_deg", "centre_lat", "centre_lon",
)  # fmt: skip
MOVE_COLUMNS = ("east_m", "north_m")
# Decimals written per column: 1e-8 degrees is ~1 mm on the ground.
DECIMALS = {"time_s": 3, "lat": 8, "lon": 8, "altitude_m": 2, "heading_deg": 3, "pitch_deg": 3}
DECIMALS |= {"centre_lat": 8, "centre_lon": 8, "east_m": 3, "north_m": 3}


@dataclass(frozen=True)
class Pose:
    file: str
    time_s: float | None = None
    lat: float | None = None
    lon: float | None = None
    altitude_m: float | None = None
    heading_deg: float | None = None
    pitch_deg: float | None = None
    centre_lat: float | None = None
    centre_lon: float | None = None
    east_m: float | None = None
    north_m: float | None = None

    @property
    def centre(self) -> tuple[float, float] | None:
        """(lat, lon) of the ground point at the image centre, when the table gives it."""
        if self.centre_lat is None or self.centre_lon is None:
            return None
        return self.centre_lat, self.centre_lon

    @property
    def move(self) -> tuple[float, float] | None:
        """(east, north) metres since the previous frame, when the table gives them."""
        if self.east_m is None or self.north_m is None:
            return None
        return self.east_m, self.north_m


def write_poses(path: str | Path, poses: Iterable[Pose]) -> None:
    """Write `COLUMNS` (and the move columns when any pose has a move) for `poses`, in their order."""
    poses = list(poses)
    columns = COLUMNS + (MOVE_COLUMNS if any(p.move for p in poses) else ())
    with Path(path).open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        writer.writerows([_cell(getattr(p, c), c) for c in columns] for p in poses)


def read_poses(path: str | Path) -> dict[str, Pose]:
    """The table's poses keyed by file name, in row order (PosesError names the file, row and problem)."""
    path = Path(path)
    if not path.is_file():
        raise PosesError(f"pose table not found: {path}")
    with path.open(newline="", encoding="utf-8-sig") as f:
        reader = csv.DictReader(f)
        if "file" not in (reader.fieldnames or ()):
            raise PosesError(f"{path}: no 'file' column (poses.csv columns: {', '.join(COLUMNS)})")
        return {pose.file: pose for pose in (_pose(path, n, row) for n, row in enumerate(reader, 2))}


def _pose(path: Path, line: int, row: dict[str, str | None]) -> Pose:
    file = (row.get("file") or "").strip()
    if not file:
        raise PosesError(f"{path}:{line}: no file name")
    where = f"{path}:{line}"
    numbers = {f.name: optional_number(row.get(f.name), where, f.name, PosesError) for f in fields(Pose)[1:]}
    return Pose(file, **numbers)


def _cell(value: str | float | None, column: str) -> str:
    if value is None:
        return ""
    return value if column == "file" else f"{value:.{DECIMALS[column]}f}"
