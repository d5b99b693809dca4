"""Response models: what `/openapi.json` says the service returns.

The GeoJSON answers are built as plain dicts by `index.query.feature_collection` (shared with `asa-index
query`) and sent as they are; these models describe that shape for the schema and for tests that validate
real answers against it, so a change on either side shows up as a failing test.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from index.records import SourceKind
from model.config import ModelConfig

Position = Annotated[list[float], Field(min_length=2, max_length=3, description="[lon, lat] (RFC 7946)")]


class Point(BaseModel):
    type: Literal["Point"]
    coordinates: Position


class Polygon(BaseModel):
    """A footprint as stored in the index: outer ring first, closed, `[lon, lat]` positions."""

    model_config = ConfigDict(extra="allow")  # GeoJSON allows foreign members such as `bbox`

    type: Literal["Polygon"]
    coordinates: list[list[Position]]


Geometry = Annotated[Polygon | Point, Field(discriminator="type")]


class HitProperties(BaseModel):
    rank: int = Field(ge=1, description="1 is the best match")
    id: int = Field(ge=0, description="gallery item id: /tiles/{id} or /flight-images/{id}")
    name: str
    score: float = Field(description="cosine similarity of the unit descriptors (higher is better)")
    distance: float = Field(description="squared L2 distance (= 2 - 2 score)")
    source: SourceKind
    center: Position | None = Field(description="the item's position; null where unknown")
    altitude: float | None
    heading: float | None
    timestamp: str | None
    flight: str | None
    extra: dict[str, Any]


class Feature(BaseModel):
    type: Literal["Feature"]
    id: int
    geometry: Geometry | None = Field(description="footprint, else the position as a Point, else null")
    properties: HitProperties


class ModelInfo(ModelConfig):
    """The checkpoint's model configuration and the checkpoint's SHA-256 (with --runtime onnxruntime: those
    of the checkpoint the served model was exported from)."""

    checkpoint_sha256: str
    runtime: Literal["torch", "onnxruntime"]


class IndexInfo(BaseModel):
    view: str
    count: int
    factory: str
    built_at: str
    format_version: int


class RefinedPosition(BaseModel):
    """`/localize?refine=true`: where the image centre is on the ground, from the top candidates' pixels."""

    ground: Point = Field(description="the image centre's ground point (verified, else the top-1 centre)")
    radius_m: float = Field(ge=0, description="~95 % of the position's probability within this distance")
    verified: bool = Field(description="whether a homography to a candidate's pixels placed the image")
    inliers: int = Field(ge=0, description="RANSAC inliers of the verified candidate; 0 when none verified")
    confidence: float = Field(
        ge=0, le=1, description="the verification's confidence (0.5 at the matcher's threshold); 0 when none"
    )
    matcher: str = Field(description="the matcher that verified (or tried to): sift, aliked or disk")
    tried: int = Field(
        ge=0, description="verifications run (a learned matcher stops at the first confident one)"
    )
    footprint: Polygon | None = Field(
        description="the verified image's outline on the ground (its corners through the homography)"
    )
    reranked: list[int] = Field(description="the candidates' ids, verified ones first (most inliers first)")
    camera: Point | None = Field(
        description="the camera's own position, given altitude_m, heading_deg, pitch_deg"
    )


class FeatureCollection(BaseModel):
    """A `/localize` or `/navigate` answer: the ranked gallery items as GeoJSON (RFC 7946)."""

    type: Literal["FeatureCollection"]
    best: Point | None = Field(description="the top-1 item's position; null without hits or position")
    model: ModelInfo
    index: IndexInfo
    timing_ms: dict[str, float] = Field(
        description="receive, decode, preprocess, queue, inference, search, total"
    )
    batch_size: int = Field(ge=1, description="images in the micro-batch this query ran in")
    position: RefinedPosition | None = Field(
        None, description="/localize?refine=true: the refined position (null when no candidate has one)"
    )
    note: str | None = Field(
        None, description="why `features` is empty, when it is (e.g. a prior with no item)"
    )
    query_footprint: Polygon | None = Field(
        None, description="/navigate: the query tile's footprint when it was a georeferenced GeoTIFF"
    )
    features: list[Feature]


class Liveness(BaseModel):
    status: Literal["alive"]


class IndexVersionInfo(BaseModel):
    """The index build a view serves."""

    version: str = Field(description="the first 12 hex digits of the SHA-256 of the build's manifest.json")
    built_at: str
    count: int = Field(ge=0, description="vectors")


class Readiness(BaseModel):
    status: Literal["ready"]
    satellite_vectors: int
    drone_vectors: int | None = Field(description="null without a drone index")
    indexes: dict[str, IndexVersionInfo] = Field(description="by view: the index builds in use")
    worker: int = Field(
        description="the server process that answered (its pid): each of --workers N answers for itself"
    )


class ReloadedIndex(IndexVersionInfo):
    status: Literal["reloaded", "unchanged"]
    previous_version: str | None = Field(description="the build it replaced; null when unchanged")


class ReloadAnswer(BaseModel):
    """A `POST /admin/reload` that succeeded: every configured view, swapped in or left as it was."""

    reloaded: list[str] = Field(description="views now serving a new build")
    unchanged: list[str] = Field(description="views whose directory still holds the build in use")
    indexes: dict[str, ReloadedIndex]


class GalleryExtent(BaseModel):
    count: int
    bbox: list[float] | None = Field(description="[west, south, east, north] of the positions (RFC 7946)")
