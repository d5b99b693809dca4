"""A live track's latest fix as NMEA 0183 sentences (GGA and RMC), so an autopilot or a ground station can
take it in place of a GPS receiver.

- Time and date: when the server received the frame (UTC), not the frame's own `time_s`, whose origin is
  the client's.
- GGA fix quality 1 (a fix) when the frame was verified (a homography placed it), else 6 (estimated:
  retrieval and the motion model only); RMC status A with mode indicator A or E correspondingly.
- Satellites in use: 00 (there are none). HDOP: the 95% radius over 5 m (a rough GPS-like scale), at
  most 99.9. Altitude: the frame's `altitude_m` when the client gave it (height above the ground, not
  above mean sea level), else empty; geoid separation empty.
- RMC speed (knots) and course (true) from the last two fixes, empty for the first.
Each sentence ends with `*hh`, the XOR of the characters between `$` and `*`, and CR LF.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import UTC, datetime

from pyproj import Geod

GEOD = Geod(ellps="WGS84")
HDOP_SCALE_M = 5.0
KNOTS_PER_M_S = 3600 / 1852


@dataclass(frozen=True)
class NmeaFix:
    received: datetime  # UTC
    lat: float
    lon: float
    radius_m: float
    verified: bool
    altitude_m: float | None = None


def checksum(body: str) -> str:
    """Two hex digits: the XOR of the sentence's characters between '$' and '*'."""
    value = 0
    for char in body:
        value ^= ord(char)
    return f"{value:02X}"


def sentence(body: str) -> str:
    return f"${body}*{checksum(body)}\r\n"


def _angle(value: float, degree_digits: int, hemispheres: str) -> tuple[str, str]:
    """ddmm.mmmmm (or dddmm.mmmmm) and its hemisphere letter."""
    hemisphere = hemispheres[0] if value >= 0 else hemispheres[1]
    value = abs(value)
    degrees = int(value)
    minutes = (value - degrees) * 60
    if round(minutes, 5) >= 60:  # 59.999999 rounds up to the next degree
        degrees, minutes = degrees + 1, 0.0
    return f"{degrees:0{degree_digits}d}{minutes:08.5f}", hemisphere


def gga(fix: NmeaFix) -> str:
    lat, ns = _angle(fix.lat, 2, "NS")
    lon, ew = _angle(fix.lon, 3, "EW")
    hdop = min(max(fix.radius_m / HDOP_SCALE_M, 0.1), 99.9)
    altitude = f"{fix.altitude_m:.1f},M" if fix.altitude_m is not None else ","
    quality = 1 if fix.verified else 6
    when = fix.received.astimezone(UTC).strftime("%H%M%S.%f")[:9]
    return sentence(f"GPGGA,{when},{lat},{ns},{lon},{ew},{quality},00,{hdop:.1f},{altitude},,,,")


def rmc(fix: NmeaFix, previous: NmeaFix | None = None) -> str:
    lat, ns = _angle(fix.lat, 2, "NS")
    lon, ew = _angle(fix.lon, 3, "EW")
    speed = course = ""
    if previous is not None:
        seconds = (fix.received - previous.received).total_seconds()
        azimuth, _, metres = GEOD.inv(previous.lon, previous.lat, fix.lon, fix.lat)
        if seconds > 0:
            speed = f"{metres / seconds * KNOTS_PER_M_S:.2f}"
            course = f"{azimuth % 360:.1f}" if metres > 0 else ""
    received = fix.received.astimezone(UTC)
    when, date = received.strftime("%H%M%S.%f")[:9], received.strftime("%d%m%y")
    mode = "A" if fix.verified else "E"
    return sentence(f"GPRMC,{when},A,{lat},{ns},{lon},{ew},{speed},{course},{date},,,{mode}")


def sentences(fix: NmeaFix, previous: NmeaFix | None = None) -> str:
    """GGA then RMC of the latest fix."""
    if not (math.isfinite(fix.lat) and math.isfinite(fix.lon)):
        raise ValueError("a fix needs a finite position")
    return gga(fix) + rmc(fix, previous)
