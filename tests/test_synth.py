"""asa-synth: determinism, University-1652 layout, exact geotags, sensible views, GeoTIFF worlds, CLI errors.

Sets are tiny (a handful of locations, 2-3 views, 64 px) so the whole file runs in seconds on two cores.
"""

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from pyproj import Geod, Transformer

from model.data import TEST_SPLITS, University1652Test, University1652Train
from synth import TILE_FOOTPRINT_M, SynthConfig, drone_views, load_world, render_view, satellite_view
from synth.cli.synth import main
from tests.support import REPO
from tests.support.shared_data import SHARED_DATA

GEOTIFF = SHARED_DATA / "geotiff"
LAUSANNE = GEOTIFF / "lausanne_1091-322_00.tif"
DENVER = GEOTIFF / "denver_hro_2014_0.15m.tif"
SEED, TRAIN, TEST, DISTRACTORS, VIEWS, SIZE = 3, 3, 2, 2, 3, 64
needs_geotiff = pytest.mark.skipif(
    not LAUSANNE.is_file(), reason=f"{GEOTIFF} (shared test rasters) is absent"
)


def generate(
    root: Path, *extra: str, seed: int = SEED, train=TRAIN, test=TEST, distractors=DISTRACTORS
) -> Path:
    counts = {"--train-locations": train, "--test-locations": test, "--distractors": distractors}
    argv = ["--out", str(root), "--seed", str(seed), "--views", str(VIEWS), "--size", str(SIZE), "--quiet"]
    argv += [str(v) for flag_value in counts.items() for v in flag_value]
    assert main([*argv, *extra]) == 0
    return root


def tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def geotags(root: Path) -> list[dict[str, str]]:
    with (root / "geotags.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def grey(image: Image.Image, side: int = 16) -> np.ndarray:
    return np.asarray(image.convert("L").resize((side, side), Image.BOX), dtype=np.float32)


def mad(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).mean())


@pytest.fixture(scope="module")
def set_a(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("a") / "set", "--workers", "1")


@pytest.fixture(scope="module")
def set_a_two_workers(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("a2") / "set", "--workers", "2")


@pytest.fixture(scope="module")
def set_b(tmp_path_factory) -> Path:
    """Another seed, test-only (an unseen world for evaluation)."""
    return generate(tmp_path_factory.mktemp("b") / "set", seed=SEED + 1, train=0, test=2, distractors=1)


@pytest.fixture(scope="module")
def world_a():
    counts = {"train_locations": TRAIN, "test_locations": TEST, "distractors": DISTRACTORS}
    return load_world(SynthConfig(out=Path("."), seed=SEED, **counts))


# --------------------------------------------------------------------------- determinism


def test_same_seed_is_byte_identical_for_any_worker_count(set_a, set_a_two_workers):
    a, b = tree(set_a), tree(set_a_two_workers)
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []


def test_other_seed_gives_another_world(set_a, set_b):
    meta_a, meta_b = (json.loads((r / "synth.json").read_text())["world"] for r in (set_a, set_b))
    assert (meta_a["origin_lat"], meta_a["origin_lon"]) != (meta_b["origin_lat"], meta_b["origin_lon"])
    images_a = {v for k, v in tree(set_a).items() if k.endswith((".jpg", ".jpeg"))}
    images_b = {v for k, v in tree(set_b).items() if k.endswith((".jpg", ".jpeg"))}
    assert not images_a & images_b


# --------------------------------------------------------------------------- layout


def expected_files(rows: list[dict[str, str]]) -> set[str]:
    files = {"geotags.csv", "synth.json"}
    views = [f"image-{k:02d}.jpeg" for k in range(1, VIEWS + 1)]
    for row in rows:
        i, split = row["id"], row["split"]
        sat = {"train": ["train/satellite"], "test": ["test/query_satellite", "test/gallery_satellite"]}
        drone = {"train": ["train/drone"], "test": ["test/query_drone", "test/gallery_drone"]}
        sat["distractor"], drone["distractor"] = ["test/gallery_satellite"], ["test/gallery_drone"]
        files |= {f"{d}/{i}/{i}.jpg" for d in sat[split]}
        files |= {f"{d}/{i}/{v}" for d in drone[split] for v in views}
    return files


def test_layout_is_exactly_university1652(set_a):
    rows = geotags(set_a)
    assert sorted(r["split"] for r in rows) == sorted(
        ["train"] * TRAIN + ["test"] * TEST + ["distractor"] * DISTRACTORS
    )
    assert set(tree(set_a)) == expected_files(rows)
    ids = [r["id"] for r in rows]
    assert len(set(ids)) == len(ids) and all(len(i) == 4 and i.isdigit() for i in ids)
    with Image.open(next((set_a / "train" / "drone").glob("*/image-01.jpeg"))) as image:
        assert (image.format, image.mode, image.size) == ("JPEG", "RGB", (SIZE, SIZE))


def test_ids_take_five_digits_beyond_ten_thousand_locations():
    from synth.scene import SynthError
    from synth.world import assign_ids

    small = assign_ids(SEED, 9000, 700, 300)
    big = assign_ids(SEED, 12000, 500, 300)
    for ids, digits, total in ((small, 4, 10_000), (big, 5, 12_800)):
        names = [i for i, _ in ids]
        assert len(set(names)) == total and {len(i) for i in names} == {digits}
        assert sorted(names) == sorted(names, key=int)  # one width: names sort like numbers
    assert [i for i, s in big if s == "train"][:2] == ["00000", "00001"]
    with pytest.raises(SynthError, match="100000 locations"):
        assign_ids(SEED, 100_000, 1, 0)


def test_project_readers_read_it(set_a):
    rows = geotags(set_a)
    by_split = {
        s: sorted(int(r["id"]) for r in rows if r["split"] == s) for s in ("train", "test", "distractor")
    }
    train = University1652Train(set_a, size=32)
    assert train.num_classes == len(train) == TRAIN
    assert train.classes == [f"{i:04d}" for i in by_split["train"]]
    assert all(len(d) == VIEWS for d in train.drone_paths)
    assert train[0][2] == 0
    gallery = sorted(by_split["test"] + by_split["distractor"])
    expected = {
        "query_drone": (by_split["test"], VIEWS),
        "gallery_satellite": (gallery, 1),
        "query_satellite": (by_split["test"], 1),
        "gallery_drone": (gallery, VIEWS),
    }
    for split in TEST_SPLITS:
        ids, per = expected[split]
        data = University1652Test(set_a, split, size=32)
        assert data.labels == [i for i in ids for _ in range(per)], split
    assert not set(by_split["train"]) & set(gallery)


def test_empty_parts_are_not_created(set_b):
    assert not (set_b / "train").exists()
    assert {p.name for p in (set_b / "test").iterdir()} == set(TEST_SPLITS)


# --------------------------------------------------------------------------- geotags


def left_of(ring: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Cross product of each edge with the point: > 0 where the point is left of (inside, for CCW) it."""
    a, b = ring[:-1], ring[1:]
    return (b[:, 0] - a[:, 0]) * (point[1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (point[0] - a[:, 0])


def test_geotags_are_exact(set_a, world_a):
    meta = json.loads((set_a / "synth.json").read_text())
    rows = geotags(set_a)
    assert list(rows[0]) == ["id", "split", "lat", "lon", "footprint"]
    assert {r["id"] for r in rows} == {loc.id for loc in world_a.locations}
    side = meta["size"] * meta["ground_resolution_m"]
    assert side == pytest.approx(TILE_FOOTPRINT_M)
    to_wgs84 = Transformer.from_crs(meta["world"]["crs"], "EPSG:4326", always_xy=True)
    geod = Geod(ellps="WGS84")
    local = {loc.id: loc for loc in world_a.locations}
    for row in rows:
        lat, lon = float(row["lat"]), float(row["lon"])
        assert len(row["lat"].split(".")[1]) == 8 and abs(lat) < 60
        shape = json.loads(row["footprint"])
        assert shape["type"] == "Polygon" and len(shape["coordinates"]) == 1
        ring = np.array(shape["coordinates"][0])
        assert ring.shape == (5, 2) and (ring[0] == ring[-1]).all()
        area2 = (ring[:-1, 0] * ring[1:, 1] - ring[1:, 0] * ring[:-1, 1]).sum()
        assert area2 > 0, "counter-clockwise"
        assert (left_of(ring, np.array([lon, lat])) > 0).all(), "contains its centre"
        _, _, edges = geod.inv(ring[:-1, 0], ring[:-1, 1], ring[1:, 0], ring[1:, 1])
        np.testing.assert_allclose(edges, side, rtol=0.01)
        x, y = to_wgs84.transform(local[row["id"]].east, local[row["id"]].north)
        assert (lon, lat) == pytest.approx((x, y), abs=1e-8)


def test_locations_are_a_tile_apart(set_a):
    rows = geotags(set_a)
    lon = np.array([float(r["lon"]) for r in rows])
    lat = np.array([float(r["lat"]) for r in rows])
    i, j = np.triu_indices(len(rows), 1)
    _, _, dist = Geod(ellps="WGS84").inv(lon[i], lat[i], lon[j], lat[j])
    assert dist.min() >= TILE_FOOTPRINT_M


# --------------------------------------------------------------------------- views


def ground_crop(world, meta: dict, lat: float, lon: float) -> np.ndarray:
    """An orthographic crop of the world's painted ground at a geotag (no renderer involved)."""
    east, north = Transformer.from_crs("EPSG:4326", meta["world"]["crs"], always_xy=True).transform(lon, lat)
    g = world.ground
    half = TILE_FOOTPRINT_M / 2
    box = ((east - half - g.west) / g.res, (g.north - north - half) / g.res)
    box = (*box, box[0] + 2 * half / g.res, box[1] + 2 * half / g.res)
    return grey(g.levels[0].resize((64, 64), Image.BOX, box=box))


def test_satellite_tile_shows_its_geotag(set_a, world_a):
    meta = json.loads((set_a / "synth.json").read_text())
    rows = geotags(set_a)
    crops = [ground_crop(world_a, meta, float(r["lat"]), float(r["lon"])) for r in rows]
    for k, row in enumerate(rows):
        split = "train/satellite" if row["split"] == "train" else "test/gallery_satellite"
        tile = grey(Image.open(set_a / split / row["id"] / f"{row['id']}.jpg"))
        distances = [mad(tile, c) for c in crops]
        assert int(np.argmin(distances)) == k, (row["id"], distances)


def test_drone_views_differ_from_each_other(set_a):
    for folder in (set_a / "train" / "drone").iterdir():
        views = [grey(Image.open(p), 32) for p in sorted(folder.iterdir())]
        for i in range(len(views)):
            for j in range(i + 1, len(views)):
                assert mad(views[i], views[j]) > 3, (folder.name, i, j)


def test_building_heights_matter_only_off_nadir(world_a):
    """Flattening the city changes the oblique views (walls, parallax) but not where the roofs are in the
    satellite tile (orthographic: roofs sit on their footprints)."""
    flat = world_a.with_height_scale(0.0)
    loc = world_a.locations[0]
    patch = world_a.patch(loc)
    sat = satellite_view(SEED, loc, 96, TILE_FOOTPRINT_M / 96)
    (sat_tall, roofs_tall), (sat_flat, roofs_flat) = (
        render_view(w, patch, sat, mask=True) for w in (world_a, flat)
    )
    iou = (roofs_tall & roofs_flat).sum() / (roofs_tall | roofs_flat).sum()
    assert roofs_tall.mean() > 0.05 and iou > 0.95
    both = roofs_tall & roofs_flat
    assert mad(np.asarray(sat_tall, np.float32)[both], np.asarray(sat_flat, np.float32)[both]) < 2
    view = drone_views(SEED, loc, 3, 96)[1]
    (drone_tall, cover_tall), (drone_flat, cover_flat) = (
        render_view(w, patch, view, mask=True) for w in (world_a, flat)
    )
    assert cover_tall.sum() > 1.3 * cover_flat.sum()
    assert (
        mad(grey(drone_tall, 48), grey(drone_flat, 48)) > 3 * mad(grey(sat_tall, 48), grey(sat_flat, 48)) + 2
    )


# --------------------------------------------------------------------------- GeoTIFF worlds


@needs_geotiff
def test_geotiff_world(tmp_path):
    import rasterio
    from rasterio.warp import transform_bounds

    root = generate(tmp_path / "set", "--world", str(LAUSANNE), train=1, test=1, distractors=1)
    with rasterio.open(LAUSANNE) as ds:
        west, south, east, north = transform_bounds(ds.crs, "EPSG:4326", *ds.bounds, densify_pts=21)
    for row in geotags(root):
        lat, lon = float(row["lat"]), float(row["lon"])
        assert west < lon < east and south < lat < north
        ring = np.array(json.loads(row["footprint"])["coordinates"][0])
        margin = 3e-5  # tiles are north-up, the Swiss grid is not quite: corners may poke ~2 m out
        assert (ring[:, 0] > west - margin).all() and (ring[:, 0] < east + margin).all()
        assert (ring[:, 1] > south - margin).all() and (ring[:, 1] < north + margin).all()
    assert len(University1652Test(root, "gallery_satellite", size=32)) == 2
    assert json.loads((root / "synth.json").read_text())["world"]["source_crs"] == "EPSG:2056"


@needs_geotiff
@pytest.mark.filterwarnings("ignore::PendingDeprecationWarning")  # rasterio's own boundless-read internals
def test_geotiff_tiles_show_the_raster(tmp_path):
    import rasterio
    from rasterio.windows import from_bounds

    root = generate(tmp_path / "set", "--world", str(LAUSANNE), train=3, test=0, distractors=0)
    rows = geotags(root)
    with rasterio.open(LAUSANNE) as ds:
        to_crs = Transformer.from_crs("EPSG:4326", ds.crs, always_xy=True)
        crops = []
        for row in rows:
            x, y = to_crs.transform(float(row["lon"]), float(row["lat"]))
            h = TILE_FOOTPRINT_M / 2
            window = from_bounds(x - h, y - h, x + h, y + h, ds.transform)
            data = ds.read([1, 2, 3], window=window, out_shape=(3, 64, 64), boundless=True)
            crops.append(grey(Image.fromarray(data.transpose(1, 2, 0))))
    for k, row in enumerate(rows):
        tile = grey(Image.open(root / "train" / "satellite" / row["id"] / f"{row['id']}.jpg"))
        assert int(np.argmin([mad(tile, c) for c in crops])) == k


# --------------------------------------------------------------------------- CLI


def run_cli(*args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "synth.cli.synth", *args]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=120)


def one_line_error(result: subprocess.CompletedProcess, needle: str) -> None:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("asa-synth: error: ") and needle in lines[0], result.stderr
    assert "Traceback" not in result.stderr


def single_band_geotiff(path: Path) -> Path:
    import rasterio
    from rasterio.transform import Affine

    transform = Affine(0.5, 0, 2_600_000, 0, -0.5, 1_200_000)
    profile = {"driver": "GTiff", "width": 400, "height": 400, "count": 1, "dtype": "uint8"}
    with rasterio.open(path, "w", crs="EPSG:2056", transform=transform, **profile) as ds:
        ds.write(np.full((1, 400, 400), 100, np.uint8))
    return path


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--train-locations", "-1"], "--train-locations must be >= 0"),
        (["--views", "0"], "--views must be >= 1"),
        (["--size", "16"], "--size must be >= 32"),
        (["--distractors", "x"], "invalid int value"),
    ],
)
def test_cli_rejects_bad_numbers(tmp_path, args, needle):
    one_line_error(run_cli("--out", str(tmp_path / "o"), "--seed", "0", *args), needle)


def test_cli_rejects_bad_worlds(tmp_path):
    text = tmp_path / "notes.tif"
    text.write_text("not a raster\n")
    one_line_error(run_cli("--out", str(tmp_path / "o1"), "--seed", "0", "--world", str(text)), "cannot read")
    grey_tif = single_band_geotiff(tmp_path / "grey.tif")
    one_line_error(
        run_cli("--out", str(tmp_path / "o2"), "--seed", "0", "--world", str(grey_tif)), "not an RGB"
    )
    if LAUSANNE.is_file():  # 6 tiles fit, the default set wants 240; Denver's raster is smaller than a tile
        small = run_cli("--out", str(tmp_path / "o3"), "--seed", "0", "--world", str(LAUSANNE))
        one_line_error(small, "too small for 240 locations; it holds 6 tile(s)")
        tiny = [
            "--train-locations",
            "1",
            "--test-locations",
            "0",
            "--distractors",
            "0",
            "--world",
            str(DENVER),
        ]
        one_line_error(run_cli("--out", str(tmp_path / "o4"), "--seed", "0", *tiny), "it holds 0 tile(s)")
    assert not any((tmp_path / o).exists() for o in ("o1", "o2", "o3", "o4")), "nothing written on errors"


def test_cli_refuses_a_non_empty_out(tmp_path):
    (tmp_path / "keep.txt").write_text("mine\n")
    one_line_error(run_cli("--out", str(tmp_path), "--seed", "0"), "not empty")
    one_line_error(run_cli("--out", str(tmp_path), "--seed", "0", "--overwrite"), "without synth.json")
    assert (tmp_path / "keep.txt").read_text() == "mine\n"


def test_cli_writes_a_set_with_progress_and_overwrites_its_own(tmp_path):
    args = ["--out", str(tmp_path), "--seed", "5", "--train-locations", "1", "--test-locations", "0"]
    args += ["--distractors", "0", "--views", "1", "--size", "32"]
    first = run_cli(*args)
    assert first.returncode == 0 and first.stdout == "" and "100%" in first.stderr, first.stderr
    before = tree(tmp_path)
    assert set(before) == {
        "geotags.csv",
        "synth.json",
        "train/satellite/0000/0000.jpg",
        "train/drone/0000/image-01.jpeg",
    }
    one_line_error(run_cli(*args), "not empty")
    assert run_cli(*args, "--overwrite", "--quiet").returncode == 0
    assert tree(tmp_path) == before
