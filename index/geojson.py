"""Ranked hits as GeoJSON (RFC 7946): the answers of `asa-index query --json`, `asa-edge` and the service.
Torch-free."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from index.gallery import SearchHit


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


def print_results(queries: Sequence[str | Path], results: list[list[SearchHit]], as_json: bool) -> None:
    """A command's answer per query: one GeoJSON FeatureCollection per line, or a ranked table."""
    for query, hits in zip(queries, results, strict=True):
        if as_json:
            print(json.dumps(feature_collection(hits, query=str(query))))
            continue
        print(f"{query}:")
        for hit in hits:
            r = hit.record
            where = f"{r.lat:.6f}, {r.lon:.6f}" if r.has_position else "no position"
            print(f"  {hit.rank:>3}  {r.name:<32} score {hit.score:.4f}  ({where})")
        if not hits:
            print("  no gallery item matches (is --near too tight?)")
