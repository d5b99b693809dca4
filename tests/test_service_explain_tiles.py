"""POST /explain (ASA part heat-maps as a PNG or JSON grids) and GET /tiles?bbox= (the page's map)."""

from __future__ import annotations

import io

import pytest
from fastapi.testclient import TestClient
from PIL import Image

from service.app import create_app
from tests.support.region import drone_photo
from tests.support.service import assert_problem, settings


@pytest.fixture(scope="module")
def client(region):
    with TestClient(create_app(settings(region)), raise_server_exceptions=False) as c:
        yield c


def test_explain_answers_a_panel_per_part_as_png(client, region):
    photo = drone_photo(region).read_bytes()
    width, height = Image.open(io.BytesIO(photo)).size
    scale = min(1.0, 512 / max(width, height))  # panels are at most 512 px on the long side
    side = (round(width * scale), round(height * scale))
    answer = client.post("/explain", content=photo)
    assert answer.status_code == 200 and answer.headers["content-type"] == "image/png"
    sheet = Image.open(io.BytesIO(answer.content))
    parts = client.app.state.loaded.embedder.config.num_parts
    assert abs(sheet.size[0] - side[0] * (parts + 1)) <= parts + 1 and abs(sheet.size[1] - side[1]) <= 1
    one = Image.open(io.BytesIO(client.post("/explain", params={"part": "1"}, content=photo).content))
    assert abs(one.size[0] - 2 * side[0]) <= 2  # the image and that part's overlay


def test_explain_json_gives_the_raw_grids(client, region):
    answer = client.post("/explain", params={"format": "json"}, content=drone_photo(region).read_bytes())
    assert answer.status_code == 200
    body = answer.json()
    config = client.app.state.loaded.embedder.config
    side = config.img_size // 16
    assert body["grid"] == [side, side] and body["parts"] == config.num_parts
    assert len(body["weights"]) == config.num_parts and len(body["weights"][0]) == side
    total = sum(sum(row) for row in body["weights"][0])
    assert total == pytest.approx(1.0, abs=1e-4)  # a part's weights sum to one over the patches
    assert len(body["assignment"]) == side and len(body["anchors"]) == config.num_parts


def test_explain_refuses_bad_requests(client, region):
    photo = drone_photo(region).read_bytes()
    assert_problem(client.post("/explain", params={"part": "9"}, content=photo), 422)
    assert_problem(client.post("/explain", params={"part": "x"}, content=photo), 422)
    assert_problem(client.post("/explain", params={"format": "gif"}, content=photo), 422)
    assert_problem(client.post("/explain", content=b"not an image"), 415)


def test_tiles_in_a_box_list_the_footprints_a_map_view_needs(client):
    west, south, east, north = client.get("/overview").json()["satellite"]["bbox"]
    pad = 0.01
    box = f"{west - pad},{south - pad},{east + pad},{north + pad}"
    everything = client.get("/tiles", params={"bbox": box}).json()
    count = client.app.state.loaded.satellite.table.count()
    assert len(everything["features"]) == count and not everything["truncated"]
    assert all(f["geometry"]["type"] == "Polygon" for f in everything["features"])
    some = client.get("/tiles", params={"bbox": box, "limit": 3}).json()
    assert [f["id"] for f in some["features"]] == sorted(f["id"] for f in everything["features"])[:3]
    assert some["truncated"]
    far = client.get("/tiles", params={"bbox": "-10,-10,-9,-9"}).json()  # the gallery is elsewhere
    assert far["features"] == [] and not far["truncated"]
    assert_problem(
        client.get("/tiles", params={"bbox": f"{east},{south},{west},{north}"}), 422
    )  # west > east
    assert_problem(client.get("/tiles", params={"bbox": "1,2,3"}), 422)
