"""Query parameters shared by the upload endpoints: the camera's pose from the autopilot."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Query

from locate.plane import camera_position
from service.problems import Problem

Altitude = Annotated[
    float | None, Query(ge=0, le=20_000, description="camera height above the ground (m), from the autopilot")
]
Heading = Annotated[
    float | None, Query(ge=0, lt=360, description="camera heading (degrees clockwise from north)")
]
Pitch = Annotated[
    float | None, Query(gt=0, le=90, description="camera pitch below the horizon (degrees; 90 = nadir)")
]


@dataclass(frozen=True)
class CameraPose:
    """altitude_m, heading_deg and pitch_deg: all three (the camera's own position is returned), or none."""

    altitude_m: float | None
    heading_deg: float | None
    pitch_deg: float | None

    def given(self) -> bool:
        values = (self.altitude_m, self.heading_deg, self.pitch_deg)
        if all(v is None for v in values):
            return False
        if any(v is None for v in values):
            raise Problem(
                422, "Invalid request", "a camera pose needs all of altitude_m, heading_deg and pitch_deg"
            )
        return True

    def camera_point(self, lat: float, lon: float) -> dict | None:
        """The camera's position as a GeoJSON Point when the pose is given (it sees (lat, lon) at its image
        centre), else None."""
        if not self.given():
            return None
        cam_lat, cam_lon = camera_position(lat, lon, self.altitude_m, self.heading_deg, self.pitch_deg)
        return {"type": "Point", "coordinates": [cam_lon, cam_lat]}
