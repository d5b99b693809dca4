"""Argument types shared by the index's command lines (`asa-index`, `asa-edge`): one message per mistake."""

from __future__ import annotations

import argparse

NEAR_HELP = "lat,lon,radius_m: search only items within the radius"


def near_argument(text: str) -> tuple[float, float, float]:
    """`--near lat,lon,radius_m` (range checks are `index.gallery.Near`'s)."""
    try:
        lat, lon, radius = (float(x) for x in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"expected lat,lon,radius_m (e.g. 47.37,8.54,500), got {text!r}"
        ) from exc
    return lat, lon, radius


def positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value
