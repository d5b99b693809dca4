"""The index store and search: correctness, the near filter, validation on open, memory mapping and the
`asa-index info` / `query` commands, on a tiny asa-synth gallery with the committed demo model."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from index.cli.index import main as index_main
from index.gallery import GalleryIndex, Near
from index.records import GalleryRecord
from index.sources import load_item_image
from index.store import (
    MANIFEST_FILE,
    GalleryTable,
    IndexFormatError,
    haversine_m,
    write_gallery,
)
from tests.support import REPO
from tests.support.index import build, gallery_sources


def test_gallery_item_finds_itself_first(synth, satellite_index, describer):
    index = GalleryIndex.open(satellite_index, describer.checkpoint_sha256)
    records = index.table.records(range(len(index)))
    images = [load_item_image(records[i], describer.config.img_size) for i in range(len(index))]
    results = index.search(describer.describe_images(images), k=3)
    assert [hits[0].id for hits in results] == list(range(len(index)))
    assert all(abs(hits[0].score - 1.0) < 1e-4 for hits in results)
    assert all(hits[0].score > hits[1].score for hits in results)
    assert index.manifest.count == 12 and index.manifest.dim == 1536 and index.manifest.factory == "Flat"
    folders = sorted(p.name for p in (synth / "test" / "gallery_satellite").iterdir())
    assert [records[i].name for i in range(len(index))] == folders  # one tile per location: named by it


def test_records_carry_geotags(synth, satellite_index):
    index = GalleryIndex.open(satellite_index)
    tags = {row.split(",")[0]: row for row in (synth / "geotags.csv").read_text().splitlines()[1:]}
    for record in index.table.all_records():
        _, _, lat, lon = tags[record.name].split(",")[:4]
        assert record.lat == pytest.approx(float(lat)) and record.lon == pytest.approx(float(lon))
        assert record.footprint["type"] == "Polygon"


def test_near_filter_restricts_to_radius(satellite_index, describer):
    index = GalleryIndex.open(satellite_index)
    records = list(index.table.all_records())
    centre = records[0]
    distances = sorted(haversine_m(centre.lat, centre.lon, r.lat, r.lon) for r in records[1:])
    radius = (distances[1] + distances[2]) / 2  # the item, and the two nearest neighbours' footprints at most
    query = describer.describe_images([load_item_image(records[5], describer.config.img_size)])
    hits = index.search(query, k=12, near=Near(centre.lat, centre.lon, radius))[0]
    allowed = set(index.table.ids_near(centre.lat, centre.lon, radius))
    assert {h.id for h in hits} == allowed and 0 in allowed and len(allowed) < len(records)
    assert [h.rank for h in hits] == list(range(1, len(hits) + 1))
    unfiltered = index.search(query, k=12)[0]
    assert [h.id for h in unfiltered if h.id in allowed] == [h.id for h in hits]  # same order, subset
    assert index.search(query, k=5, near=Near(0.0, 0.0, 10.0)) == [[]]  # nothing there


def test_open_names_mismatches(satellite_index, tmp_path):
    broken = tmp_path / "broken"
    subprocess.run(["cp", "-r", str(satellite_index), str(broken)], check=True)
    manifest = json.loads((broken / MANIFEST_FILE).read_text())
    with pytest.raises(IndexFormatError, match="checkpoint"):
        GalleryIndex.open(broken, checkpoint_sha256="0" * 64)
    for field, value, message in [
        ("count", 13, "manifest count is 13"),
        ("dim", 512, "dimension 1536 != manifest"),
    ]:
        (broken / MANIFEST_FILE).write_text(json.dumps({**manifest, field: value}))
        with pytest.raises(IndexFormatError, match=message):
            GalleryIndex.open(broken)
    (broken / MANIFEST_FILE).write_text(json.dumps({**manifest, "format_version": 99}))
    with pytest.raises(IndexFormatError, match="version 99"):
        GalleryIndex.open(broken)
    (broken / MANIFEST_FILE).write_text(json.dumps(manifest))
    (broken / "index.faiss").write_bytes(b"not faiss")
    with pytest.raises(IndexFormatError, match="not a readable FAISS index"):
        GalleryIndex.open(broken)
    with pytest.raises(IndexFormatError, match="not found"):
        GalleryIndex.open(tmp_path / "nowhere")


def test_cli_info_and_query(satellite_index, synth, capsys):
    assert index_main(["info", str(satellite_index), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["count"] == 12 and info["view"] == "satellite" and info["metric"] == "L2"
    tile = next((synth / "test" / "gallery_satellite" / "0003").iterdir())
    assert index_main(["query", str(satellite_index), str(tile), "--top-k", "2", "--json"]) == 0
    collection = json.loads(capsys.readouterr().out)
    assert collection["type"] == "FeatureCollection" and len(collection["features"]) == 2
    top = collection["features"][0]
    assert top["properties"]["name"] == "0003" and top["properties"]["rank"] == 1
    lon, lat = collection["best"]["coordinates"]
    ring = top["geometry"]["coordinates"][0]
    assert min(p[0] for p in ring) <= lon <= max(p[0] for p in ring)  # [lon, lat] order
    assert min(p[1] for p in ring) <= lat <= max(p[1] for p in ring)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["info", "/nonexistent/index"], "index directory not found"),
        (["query", "{index}", "/nonexistent.jpg"], "image(s) not found"),
        (["query", "{index}", "{tile}", "--top-k", "0"], "--top-k must be >= 1"),
        (
            ["build", "--out", "{tmp}/x", "--view", "satellite", "--images", "{tmp}"],
            "1 --images but 0 --geotags",
        ),
        (["build", "--out", "{tmp}/x", "--view", "satellite"], "no source"),
        (
            [
                "build",
                "--out",
                "{tmp}/x",
                "--view",
                "satellite",
                "--images",
                "{tmp}",
                "--geotags",
                "{tmp}/no.csv",
            ],
            "geotag table not found",
        ),
        (
            [
                "build",
                "--out",
                "{tmp}/x",
                "--view",
                "satellite",
                "--checkpoint",
                "{tmp}/none.safetensors",
                "--images",
                "{tmp}",
                "--geotags",
                "{tmp}/no.csv",
            ],
            "checkpoint not found",
        ),
        (
            [
                "build",
                "--out",
                "{tmp}/x",
                "--view",
                "drone",
                "--index-key",
                "Nonsense",
                "--images",
                "{gallery}",
                "--geotags",
                "{geotags}",
                "--workers",
                "0",
                "--no-progress",
            ],
            "FAISS cannot build index",
        ),
    ],
)
def test_cli_user_errors_are_one_line(argv, message, satellite_index, synth, tmp_path, capsys):
    tile = next((synth / "test" / "gallery_satellite" / "0003").iterdir())
    fill = {
        "index": satellite_index,
        "tile": tile,
        "tmp": tmp_path,
        "gallery": synth / "test" / "gallery_drone",
        "geotags": synth / "geotags.csv",
    }
    assert index_main([a.format(**fill) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("asa-index: error: ") and message in err and "Traceback" not in err


@pytest.mark.parametrize("factory", ["HNSW8,Flat", "IVF8,Flat"])
def test_near_finds_every_allowed_item_on_approximate_indexes(synth, tmp_path, describer, factory):
    build(tmp_path / "approx", gallery_sources(synth, "drone"), view="drone", factory=factory)
    index = GalleryIndex.open(tmp_path / "approx")
    records = list(index.table.all_records())
    centre = next(r for r in records if r.has_position)
    near = Near(centre.lat, centre.lon, 200.0)
    allowed = index.table.ids_near(near.lat, near.lon, near.radius_m)
    query = describer.describe_images([load_item_image(records[-1], describer.config.img_size)])
    hits = index.search(query, k=len(records), near=near)[0]
    assert sorted(h.id for h in hits) == allowed  # all of them, whatever lists or graph the query reaches
    exact = {i: float(((index.index.reconstruct(i) - query[0]) ** 2).sum()) for i in allowed}
    assert [h.id for h in hits] == sorted(allowed, key=lambda i: (exact[i], i))


def test_query_with_a_file_that_is_not_an_image(satellite_index, tmp_path, capsys):
    text = tmp_path / "notes.jpg"
    text.write_text("hello")
    assert index_main(["query", str(satellite_index), str(text)]) == 2
    err = capsys.readouterr().err
    assert "not a readable image" in err and "Traceback" not in err


@pytest.mark.parametrize("factory", ["Flat", "HNSW8,Flat", "IVF8,Flat", "IVF4,SQ8"])
def test_memory_mapped_index_searches_like_one_read_into_memory(synth, tmp_path, describer, factory):
    out = tmp_path / "index"
    build(out, gallery_sources(synth, "drone"), view="drone", factory=factory)
    read, mapped = GalleryIndex.open(out, mmap=False), GalleryIndex.open(out)
    maps = Path("/proc/self/maps")
    if maps.exists():  # Linux: the file backs the mapped index's memory, not a copy
        assert str((out / "index.faiss").resolve()) in maps.read_text()
    records = list(read.table.all_records())
    queries = describer.describe_images([load_item_image(r, describer.config.img_size) for r in records[:4]])
    centre = next(r for r in records if r.has_position)
    for near in (None, Near(centre.lat, centre.lon, 300.0)):
        expected, got = read.search(queries, k=5, near=near), mapped.search(queries, k=5, near=near)
        assert [[(h.id, h.distance) for h in row] for row in got] == [
            [(h.id, h.distance) for h in row] for row in expected
        ]
    if not factory.startswith("IVF"):  # flat storage is a read-only view: FAISS refuses the add up front
        with pytest.raises(RuntimeError):
            mapped.index.add(queries)
    # (an add to mapped IVF lists throws inside FAISS's OpenMP loop and can abort the process, so the
    # project never adds to a mapped index: build writes a new one, merge opens its shards with mmap=False)


def random_points(rng: np.random.Generator, n: int) -> list[tuple[float, float]]:
    """(lat, lon) pairs uniform in degrees: many near the poles, some near the antimeridian."""
    lat, lon = rng.uniform(-90, 90, n), rng.uniform(-180, 180, n)
    return [(float(a), float(b)) for a, b in zip(lat, lon, strict=True)]


def test_near_crosses_the_antimeridian_and_covers_the_poles(tmp_path):
    rng = np.random.default_rng(5)
    fixed = [(10.0, 179.999), (10.0, -179.999), (10.0, 170.0), (89.9995, 0.0), (89.9995, 180.0), (89.0, 90.0)]
    points = fixed + random_points(rng, 300)
    records = [GalleryRecord(f"p{i}", "images", f"/{i}.jpg", lat=a, lon=b) for i, (a, b) in enumerate(points)]
    write_gallery(tmp_path / "g.sqlite", records)
    table = GalleryTable(tmp_path / "g.sqlite")
    assert table.ids_near(10.0, -179.9995, 500) == [0, 1]  # 164 m and 55 m away across the antimeridian
    assert table.ids_near(89.9995, 90.0, 500) == [3, 4]  # 79 m each, on opposite sides of the pole
    lat, lon = np.array(points).T
    queries = [(10.0, 179.9, 3e4), (-45.0, -179.5, 2e5), (88.0, 10.0, 5e5), (-89.5, 0.0, 1e5)]
    queries += [(0.0, 0.0, 6e6)] + [(a, b, 1e6) for a, b in random_points(rng, 20)]
    for q_lat, q_lon, radius in queries:  # against brute force over every point
        expected = np.flatnonzero(haversine_m(q_lat, q_lon, lat, lon) <= radius).tolist()
        assert table.ids_near(q_lat, q_lon, radius) == expected, (q_lat, q_lon, radius)


def test_all_positions_are_read_in_chunks_in_id_order_without_the_unplaced(tmp_path):
    rng = np.random.default_rng(8)
    points = random_points(rng, 50)
    records = [
        GalleryRecord(f"p{i}", "images", f"/{i}.jpg", lat=a, lon=b)
        if i % 7 != 3
        else GalleryRecord(f"p{i}", "images", f"/{i}.jpg")  # no position
        for i, (a, b) in enumerate(points)
    ]
    write_gallery(tmp_path / "g.sqlite", records)
    table = GalleryTable(tmp_path / "g.sqlite")
    ids, latlon = table.all_positions(chunk=6)  # several chunks, one part-filled
    placed = [i for i in range(50) if i % 7 != 3]
    assert ids.tolist() == placed
    np.testing.assert_array_equal(latlon, np.array(points)[placed])
    np.testing.assert_array_equal(table.positions(range(50))[1], latlon)


def test_a_build_over_unplaced_flight_photos_warns_in_one_line(tmp_path):
    folder = tmp_path / "flight"
    folder.mkdir()
    for name in ("a.jpg", "b.jpg"):
        Image.new("RGB", (64, 64), (90, 120, 60)).save(folder / name)
    command = [sys.executable, "-m", "index.cli.index", "build", "--view", "drone", "--flights", str(folder)]
    done = subprocess.run([*command, "--out", str(tmp_path / "index"), "--no-progress"], capture_output=True,
                          text=True, cwd=REPO)  # fmt: skip
    assert done.returncode == 0, done.stderr
    warning = f"asa-index: warning: {folder}: 2 of 2 photo(s) have no position"
    assert [line for line in done.stderr.splitlines() if line.startswith(warning)], done.stderr
    assert "warnings.warn" not in done.stderr  # one line, no source line
