"""From a query image to ranked GeoJSON features: the path shared by `asa-index query` and the service."""

from __future__ import annotations

from typing import Any

import numpy as np

from index.embed import Embedder
from index.gallery import GalleryIndex, Near, SearchHit
from index.sources import SourceError
from model.images import DECODE_ERRORS, open_rgb


def describe_files(embedder: Embedder, paths: list[str]) -> np.ndarray:
    """Descriptors of image files, decoded as the service decodes uploads."""
    size = embedder.config.img_size
    images = []
    for path in paths:
        try:
            images.append(open_rgb(path, size))
        except DECODE_ERRORS as exc:
            raise SourceError(f"{path}: not a readable image ({exc})") from exc
    return embedder.describe_images(images)


def hit_feature(hit: SearchHit) -> dict[str, Any]:
    """A GeoJSON Feature for a hit: geometry = footprint if known, else the point, else null (RFC 7946)."""
    r = hit.record
    if r.footprint is not None:
        geometry: dict[str, Any] | None = r.footprint
    elif r.has_position:
        geometry = {"type": "Point", "coordinates": [r.lon, r.lat]}
    else:
        geometry = None
    properties = {
        "rank": hit.rank,
        "id": hit.id,
        "name": r.name,
        "score": round(hit.score, 6),
        "distance": round(hit.distance, 6),
        "source": r.source,
        "center": [r.lon, r.lat] if r.has_position else None,
        "altitude": r.altitude,
        "heading": r.heading,
        "timestamp": r.timestamp,
        "flight": r.flight,
        "extra": r.extra,
    }
    return {"type": "Feature", "id": hit.id, "geometry": geometry, "properties": properties}


def feature_collection(hits: list[SearchHit], **members: Any) -> dict[str, Any]:
    """A FeatureCollection of ranked hits; `best` is the top-1 centre as a GeoJSON Point (or null)."""
    best = hits[0].record if hits else None
    return {
        "type": "FeatureCollection",
        "best": {"type": "Point", "coordinates": [best.lon, best.lat]}
        if best and best.has_position
        else None,
        **members,
        "features": [hit_feature(h) for h in hits],
    }


def localize_files(
    embedder: Embedder, index: GalleryIndex, paths: list[str], k: int, near: Near | None = None
) -> list[list[SearchHit]]:
    return index.search(describe_files(embedder, paths), k, near=near)
