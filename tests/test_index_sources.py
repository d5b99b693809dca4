"""Real sources through the whole build: GeoTIFF orthophotos and UAV flight records from ../shared/data;
image folders matched against their geotag table."""

from __future__ import annotations

import shutil
from pathlib import Path

from PIL import Image

from index.build.options import BuildOptions
from index.build.runner import build_index
from index.cli.index import main as index_main
from index.gallery import GalleryIndex, Near
from index.geotiff import plan_tiles, read_tile
from index.sources import GeoTiffOptions, Sources, image_folder_records
from model.checkpoint import DEMO_CHECKPOINT
from model.images import open_rgb
from tests.support.shared_data import shared_path


def build(out: Path, sources: Sources, view: str) -> GalleryIndex:
    options = BuildOptions(view=view, workers=0, batch_size=8)
    build_index(out, sources, DEMO_CHECKPOINT, options, device="cpu", progress=False)
    return GalleryIndex.open(out)


def test_geotiff_gallery_localizes_its_own_tiles(tmp_path, describer):
    rasters = [
        shared_path("geotiff/lausanne_1091-322_00.tif"),
        shared_path("geotiff/denver_hro_2014_0.15m.tif"),
    ]
    tiling = GeoTiffOptions(tile_size_m=25.0, stride_m=25.0, scales=(1.0, 1.3))
    index = build(tmp_path / "ortho", Sources(geotiffs=rasters, geotiff_options=tiling), "satellite")
    planned = [r for raster in rasters for r in plan_tiles(raster, 25.0, 25.0, (1.0, 1.3))]
    stored = list(index.table.all_records())
    assert [(r.name, r.window, r.footprint) for r in stored] == [
        (r.name, r.window, r.footprint) for r in planned
    ]
    probes = [0, len(stored) // 2, len(stored) - 1]  # a Lausanne tile, one in the middle, a Denver tile
    images = [read_tile(stored[i].path, stored[i].window) for i in probes]
    results = index.search(describer.describe_images(images), k=3)
    assert [hits[0].id for hits in results] == probes
    first = stored[0]
    near = index.search(describer.describe_images(images[:1]), k=50, near=Near(first.lat, first.lon, 30.0))[0]
    assert near and all(h.record.path == first.path for h in near)  # Denver is 8,000 km away


def test_alpha_raster_skips_nodata_tiles(tmp_path):
    raster = shared_path("geotiff/pix4d_alpha_nodata.tif")
    tiling = GeoTiffOptions(tile_size_m=30.0, stride_m=30.0, max_nodata=0.5)
    index = build(tmp_path / "alpha", Sources(geotiffs=[raster], geotiff_options=tiling), "satellite")
    everything = plan_tiles(raster, 30.0, 30.0, max_nodata=1.0)
    assert 0 < len(index) < len(everything)
    assert all(r.extra["nodata"] <= 0.5 for r in index.table.all_records())


def test_flight_records_index_with_and_without_positions(tmp_path, describer):
    keio = shared_path("drone/keio")
    flight = tmp_path / "flight"
    flight.mkdir()
    for photo in sorted(keio.glob("IMG_*.JPG"))[:2]:
        (flight / photo.name).symlink_to(photo)
    shutil.copy(keio / "geoinfo_2014_07_16.txt", flight)
    no_gps = tmp_path / "flight" / "IMG_9999.JPG"
    Image.open(sorted(keio.glob("IMG_*.JPG"))[2]).reduce(8).save(no_gps)  # pixels only, no EXIF
    index = build(tmp_path / "flights", Sources(flights=[flight]), "drone")
    records = list(index.table.all_records())
    assert [r.name for r in records] == ["IMG_2312.JPG", "IMG_2314.JPG", "IMG_9999.JPG"]
    assert all(r.has_position and r.timestamp and r.flight == "flight" for r in records[:2])
    assert not records[2].has_position  # kept, with a null position
    query = describer.describe_images([open_rgb(flight / "IMG_2314.JPG")])
    assert index.search(query, k=1)[0][0].record.name == "IMG_2314.JPG"


def image_folder(root: Path, names: list[str]) -> Path:
    for name in names:
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        Image.new("RGB", (8, 8), (60, 120, 180)).save(root / name)
    return root


def test_image_folder_keys_match_path_name_stem_or_folder(tmp_path):
    folder = image_folder(
        tmp_path / "gallery", ["north-gate.png", "b/x.jpg", "c/tower/y.bmp", "d/z.webp", "e.tif"]
    )
    table = tmp_path / "positions.csv"
    rows = ["path,lat,lon", "north-gate,1,1", "b/x.jpg,2,2", "tower,3,3", "z.webp,4,4"]
    table.write_text("\n".join(rows) + "\n")
    records = {r.extra["relative_path"]: r for r in image_folder_records(folder, table)}
    assert {k: (r.lat, r.extra["location"]) for k, r in records.items()} == {
        "b/x.jpg": (2.0, "b/x.jpg"),
        "c/tower/y.bmp": (3.0, "tower"),  # .bmp: in the one table of image suffixes
        "d/z.webp": (4.0, "z.webp"),
        "e.tif": (None, None),
        "north-gate.png": (1.0, "north-gate"),
    }


def test_bad_geotag_table_is_a_one_line_error(tmp_path, capsys):
    folder = image_folder(tmp_path / "gallery", ["0001/a.png"])
    table = tmp_path / "geotags.csv"
    table.write_text('id,lat,lon,footprint\n0001,1,1,"{""type"": ""Point"", ""coordinates"": [1, 1]}"\n')
    argv = ["build", "--out", str(tmp_path / "x"), "--view", "satellite", "--images", str(folder)]
    assert index_main([*argv, "--geotags", str(table), "--workers", "0", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert f"{table}:2: footprint must be a GeoJSON Polygon" in err
