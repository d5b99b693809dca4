"""The OpenAPI description (service/schemas.py, service/uploads.py): typed answers that real answers
validate against, unchanged by the round trip, and the upload body from the accepted media types."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from pydantic import TypeAdapter

from service.app import create_app
from service.images import MEDIA_TYPES
from service.schemas import FeatureCollection, GalleryExtent, Liveness, Readiness
from tests.support.region import drone_photo, satellite_tile
from tests.support.service import settings

GEOJSON = "application/geo+json"


@pytest.fixture(scope="module")
def client(region):
    with TestClient(create_app(settings(region))) as c:
        yield c


@pytest.fixture(scope="module")
def schema(client) -> dict:
    return client.get("/openapi.json").json()


def answer_schema(schema: dict, method: str, path: str, media_type: str = "application/json") -> dict:
    return schema["paths"][path][method]["responses"]["200"]["content"][media_type]["schema"]


@pytest.mark.parametrize("path", ["/localize", "/navigate"])
def test_query_answers_are_declared_feature_collections(schema, path):
    assert answer_schema(schema, "post", path, GEOJSON) == {"$ref": "#/components/schemas/FeatureCollection"}
    features = schema["components"]["schemas"]["FeatureCollection"]["properties"]
    assert {"type", "best", "model", "index", "timing_ms", "batch_size", "features"} <= set(features)


def test_real_answers_validate_and_round_trip(client, region):
    localized = client.post("/localize?top_k=3", content=drone_photo(region).read_bytes())
    refined = client.post("/localize?top_k=3&refine=true", content=drone_photo(region).read_bytes())
    navigated = client.post("/navigate?top_k=100", content=satellite_tile(region).read_bytes())
    for response in (localized, refined, navigated):
        assert response.status_code == 200 and response.headers["content-type"] == GEOJSON
        body = response.json()
        # members an answer leaves out (`position` without refine, `query_footprint` on /localize) stay out
        assert FeatureCollection.model_validate(body).model_dump(mode="json", exclude_unset=True) == body
    assert "position" in refined.json() and "query_footprint" in navigated.json()
    geometries = [f["geometry"] for f in navigated.json()["features"]]
    assert None in geometries  # the stray flight photo without a position validates too


def test_health_answers_are_declared(client, schema):
    assert answer_schema(schema, "get", "/healthz") == {"$ref": "#/components/schemas/Liveness"}
    assert answer_schema(schema, "get", "/readyz") == {"$ref": "#/components/schemas/Readiness"}
    assert Liveness.model_validate(client.get("/healthz").json()).status == "alive"
    ready = client.get("/readyz").json()
    assert Readiness.model_validate(ready).model_dump() == ready


def test_overview_is_declared(client, schema):
    declared = answer_schema(schema, "get", "/overview")
    assert declared["additionalProperties"] == {"$ref": "#/components/schemas/GalleryExtent"}
    overview = client.get("/overview").json()
    assert set(overview) == {"satellite", "drone"}
    assert TypeAdapter(dict[str, GalleryExtent]).validate_python(overview)["satellite"].count == 8


def test_upload_body_lists_the_accepted_media_types(schema):
    for path in ("/localize", "/navigate"):
        content = schema["paths"][path]["post"]["requestBody"]["content"]
        assert list(content) == ["multipart/form-data", *MEDIA_TYPES]
        assert content["multipart/form-data"]["schema"]["required"] == ["image"]
