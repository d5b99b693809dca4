"""asa-match: a photo against references, in argument order, with the centre on the ground for a GeoTIFF."""

from __future__ import annotations

import json

import numpy as np
import pytest
import rasterio
from PIL import Image
from rasterio.transform import Affine

from locate.cli.match import main
from tests.support.ground import cut, similarity, textured_ground
from tests.support.matchers import learned

cv2 = pytest.importorskip("cv2", reason="OpenCV (the [refine] extra) is not installed")
ORIGIN = (2_538_000.0, 1_152_000.0)  # LV95 (EPSG:2056) metres: Lausanne; 0.5 m pixels


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A north-up GeoTIFF of generated ground, another ground as a plain PNG, and a photo cut from the first
    looking along 70 deg, its centre at reference pixel (256, 256)."""
    folder = tmp_path_factory.mktemp("match")
    ground = textured_ground(512, seed=11)
    tif = folder / "ground.tif"
    profile = {
        "driver": "GTiff",
        "width": 512,
        "height": 512,
        "count": 3,
        "dtype": "uint8",
        "crs": "EPSG:2056",
    }
    with rasterio.open(tif, "w", transform=Affine(0.5, 0, ORIGIN[0], 0, -0.5, ORIGIN[1]), **profile) as out:
        out.write(ground.transpose(2, 0, 1))
    Image.fromarray(textured_ground(512, seed=12)).save(folder / "other.png")
    c, s = np.cos(np.radians(70)), np.sin(np.radians(70))
    centre = np.array([256.0, 256.0]) - np.array([[c, -s], [s, c]]) @ np.array([127.5, 127.5])
    Image.fromarray(cut(ground, similarity(70.0, 1.0, *centre))).save(folder / "photo.png")
    return folder


def expected_lonlat() -> tuple[float, float]:
    from pyproj import Transformer

    east, north = ORIGIN[0] + 256.5 * 0.5, ORIGIN[1] - 256.5 * 0.5  # pixel (256, 256)'s centre
    return Transformer.from_crs("EPSG:2056", "EPSG:4326", always_xy=True).transform(east, north)


def run_json(capsys, *args: str) -> list[dict]:
    assert main([*args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("matcher", ["sift", pytest.param("aliked", marks=learned)])
def test_each_reference_gets_a_row_in_argument_order(scene, capsys, matcher):
    rows = run_json(
        capsys, str(scene / "photo.png"), str(scene / "other.png"), str(scene / "ground.tif"),
        "--matcher", matcher, "--heading", "70",
    )  # fmt: skip
    assert [r["reference"] for r in rows] == [str(scene / "other.png"), str(scene / "ground.tif")]
    other, ground = rows
    assert not other["verified"] and other["centre_px"] is None and other["centre_lonlat"] is None
    assert ground["verified"] and ground["matcher"] == matcher and ground["confidence"] > 0.9
    assert np.abs(np.array(ground["centre_px"]) - 256).max() < 1.5
    lon, lat = expected_lonlat()
    assert abs(ground["centre_lonlat"][0] - lon) < 1e-5 and abs(ground["centre_lonlat"][1] - lat) < 1e-5


def test_a_plain_image_reference_gives_pixels_only(scene, capsys):
    rows = run_json(capsys, str(scene / "photo.png"), str(scene / "photo.png"), "--matcher", "sift")
    assert rows[0]["verified"] and rows[0]["centre_lonlat"] is None
    assert np.abs(np.array(rows[0]["centre_px"]) - 127.5).max() < 1.0


def test_the_table_names_the_matcher_and_heading(scene, capsys):
    assert main([str(scene / "photo.png"), str(scene / "ground.tif"), "--matcher", "sift"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("matcher sift, heading unknown") and "yes" in out and "lon 6." in out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["missing.jpg", "{s}/ground.tif"], "missing.jpg: no such file"),
        (["{s}/photo.png", "{s}/nothing.tif"], "nothing.tif: no such file"),
        (["{s}/photo.png", "{s}/ground.tif", "--matcher", "orb"], "unknown matcher 'orb'"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(scene, capsys, args, message):
    assert main([a.format(s=scene) for a in args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("asa-match: error: ") and message in err and err.count("\n") == 1
