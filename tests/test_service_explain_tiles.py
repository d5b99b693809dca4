"""POST /explain (ASA part heat-maps as a PNG or JSON grids), GET /tiles?bbox= and the query footprint of
/navigate (what the page's maps draw)."""

from __future__ import annotations

import io

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from model.explain import CAPTION_PX, LEGEND_PX
from service.app import create_app
from tests.support.region import drone_photo, png_bytes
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
    parts = client.app.state.loaded.describer.config.num_parts
    width, height = sheet.size[0] - LEGEND_PX, sheet.size[1] - CAPTION_PX  # captions and the colour scale
    assert abs(width - side[0] * (parts + 1)) <= parts + 1 and abs(height - side[1]) <= 1
    one = Image.open(io.BytesIO(client.post("/explain", params={"part": "1"}, content=photo).content))
    assert abs(one.size[0] - LEGEND_PX - 2 * side[0]) <= 2  # the image and that part's overlay


def test_explain_json_gives_the_raw_grids(client, region):
    answer = client.post("/explain", params={"format": "json"}, content=drone_photo(region).read_bytes())
    assert answer.status_code == 200
    body = answer.json()
    config = client.app.state.loaded.describer.config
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
    for not_numbers in ("-4,57,.,2", "1.2.3,0,1,1"):  # once a 500: the pattern let them through to float()
        assert_problem(client.get("/tiles", params={"bbox": not_numbers}), 422)


def test_navigate_with_a_georeferenced_tile_gives_its_footprint(client, region, tmp_path):
    import rasterio
    from rasterio.transform import from_origin

    tile = Image.open(io.BytesIO(drone_photo(region).read_bytes())).convert("RGB").resize((64, 64))
    pixels = np.asarray(tile).transpose(2, 0, 1)
    path = tmp_path / "tile.tif"  # 64 px of 2 m in UTM 32N, west edge at 500 km, north edge at 5,200 km
    profile = {"driver": "GTiff", "width": 64, "height": 64, "count": 3, "dtype": "uint8"}
    with rasterio.open(
        path, "w", crs="EPSG:32632", transform=from_origin(500_000, 5_200_000, 2, 2), **profile
    ) as dst:
        dst.write(pixels)
    body = client.post("/navigate", content=path.read_bytes()).json()
    ring = body["query_footprint"]["coordinates"][0]
    lons, lats = [p[0] for p in ring], [p[1] for p in ring]
    assert len(ring) == 5 and ring[0] == ring[-1]
    assert min(lons) == pytest.approx(9.0, abs=1e-6)  # UTM 32N's central meridian is 9 E at easting 500 km
    assert max(lats) == pytest.approx(46.95, abs=0.01) and max(lats) - min(lats) == pytest.approx(
        128 / 111_200, rel=0.01
    )
    plain = client.post("/navigate", content=png_bytes(tile)).json()
    assert plain["query_footprint"] is None  # a PNG says nothing of where it is
