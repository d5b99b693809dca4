"""Stored reference features (`index.local_features`, `locate.references`, `asa-features`): written part by
part and resumed, read back as written, used by verification in place of the pixels, carried by a merge,
ignored when made with other settings."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest
import rasterio
from rasterio.transform import Affine

from index.gallery import GalleryIndex
from index.local_features import FeatureWriter, ItemFeatures
from index.merge import merge_indexes
from index.sources import GeoTiffOptions, Sources
from index.store import MANIFEST_FILE, add_feature_set
from tests.support.ground import cut, similarity, textured_ground
from tests.support.index import build

cv2 = pytest.importorskip("cv2", reason="OpenCV (the [refine] extra) is not installed")
ORIGIN = (2_538_000.0, 1_152_000.0)  # LV95 (EPSG:2056) metres; 0.5 m pixels
GROUND_PX = 800  # 400 m of ground: 4 x 4 tiles of 100 m


@pytest.fixture(scope="module")
def ground() -> np.ndarray:
    return textured_ground(GROUND_PX, seed=5)


@pytest.fixture(scope="module")
def geotiff_index(tmp_path_factory, ground):
    """An index of 100 m tiles of a generated north-up GeoTIFF; read-only (tests copy what they edit)."""
    folder = tmp_path_factory.mktemp("stored")
    tif = folder / "ground.tif"
    profile = {"driver": "GTiff", "width": GROUND_PX, "height": GROUND_PX, "count": 3, "dtype": "uint8"}
    transform = Affine(0.5, 0, ORIGIN[0], 0, -0.5, ORIGIN[1])
    with rasterio.open(tif, "w", crs="EPSG:2056", transform=transform, **profile) as out:
        out.write(ground.transpose(2, 0, 1))
    build(folder / "index", Sources(geotiffs=[tif], geotiff_options=GeoTiffOptions(100, 100)))
    return folder / "index"


@pytest.fixture()
def index_copy(geotiff_index, tmp_path):
    out = tmp_path / "index"
    shutil.copytree(geotiff_index, out)
    return out


def sift():
    from locate.verify import SiftMatcher

    return SiftMatcher()


def random_item(rng: np.random.Generator, n: int) -> ItemFeatures:
    points = rng.uniform(0, 300, (n, 2)).astype(np.float32)
    return ItemFeatures(
        points, points / 2, rng.normal(size=(n, 8)).astype(np.float16), (300, 200), (150, 100)
    )


def test_a_stopped_run_resumes_after_its_last_part_and_the_set_reads_back_as_written(index_copy):
    count = len(GalleryIndex.open(index_copy))
    rng = np.random.default_rng(0)
    items = [None if i % 5 == 0 else random_item(rng, int(rng.integers(1, 40))) for i in range(count)]
    writer = FeatureWriter(index_copy, "toy", {"k": 1}, count, part_items=3)
    writer.write_part(0, items[0:3])
    writer.write_part(1, items[3:6])
    assert FeatureWriter(index_copy, "toy", {"k": 1}, count, part_items=3).parts() == 2  # a new run resumes
    assert (
        FeatureWriter(index_copy, "toy", {"k": 2}, count, part_items=3).parts() == 0
    )  # other settings: afresh
    writer = FeatureWriter(index_copy, "toy", {"k": 1}, count, part_items=3)
    with pytest.raises(ValueError, match="must follow"):
        writer.write_part(1, items[3:6])
    for part in range(writer.total_parts):
        writer.write_part(part, [items[i] for i in writer.part_ids(part)])
    add_feature_set(index_copy, writer.finish())
    writer.discard()
    store = GalleryIndex.open(index_copy).local_features["toy"]
    for i, item in enumerate(items):
        got = store.get(i)
        if item is None:
            assert got is None
            continue
        np.testing.assert_array_equal(got.points, item.points)
        np.testing.assert_array_equal(got.frame_points, item.frame_points)
        np.testing.assert_array_equal(got.descriptors, item.descriptors)
        assert got.size == (300, 200) and got.frame_size == (150, 100)
    assert not (index_copy / "features" / ".toy.work").exists()


def test_writing_a_set_again_replaces_it_and_deletes_the_old_files(index_copy):
    count = len(GalleryIndex.open(index_copy))
    rng = np.random.default_rng(1)
    directories = []
    for _ in range(2):
        writer = FeatureWriter(index_copy, "toy", {"k": 1}, count)
        writer.write_part(0, [random_item(rng, 5) for _ in range(count)])
        directories.append(add_feature_set(index_copy, writer.finish()).local_features[0].directory)
        writer.discard()
    assert directories[0] != directories[1]
    assert not (index_copy / directories[0]).exists() and (index_copy / directories[1]).is_dir()
    manifest = json.loads((index_copy / MANIFEST_FILE).read_text())
    assert [f["name"] for f in manifest["local_features"]] == ["toy"]


def test_asa_features_stores_what_the_matcher_extracts_and_resumes_after_a_stop(index_copy, capsys):
    from locate.cli.features import main
    from locate.features import extract_gallery_features
    from locate.references import reference_of

    class Stops:  # SIFT that fails on its 7th reference, as a killed run would stop
        def __init__(self) -> None:
            self.inner, self.calls = sift(), 0

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def reference(self, image):
            self.calls += 1
            if self.calls == 7:
                raise KeyboardInterrupt
            return self.inner.reference(image)

    with pytest.raises(KeyboardInterrupt):
        extract_gallery_features(index_copy, Stops(), progress=False, part_items=4)
    report = extract_gallery_features(index_copy, sift(), progress=False, part_items=4)
    assert report.resumed_items == 4 and report.with_reference == report.items == 16
    gallery = GalleryIndex.open(index_copy)
    store = gallery.local_features["sift"]
    record = gallery.table.records([9])[9]
    expected = sift().reference(reference_of(record).image)
    stored = store.get(9)
    np.testing.assert_array_equal(stored.points, expected.points)
    np.testing.assert_allclose(stored.descriptors.astype(np.float32), expected.descriptors, atol=0.07)
    assert stored.size == (expected.width, expected.height)
    assert main([str(index_copy), "--matcher", "sift", "--no-progress"]) == 0
    assert "sift features of 16 items (16 with a reference)" in capsys.readouterr().out
    from index.cli.index import main as index_main

    assert index_main(["info", str(index_copy)]) == 0
    assert f"features   sift: {store.entry.keypoints} keypoints, 128-d" in capsys.readouterr().out


def test_verification_with_stored_features_reads_no_pixels_and_places_the_query_as_before(
    index_copy, ground, monkeypatch
):
    import locate.references as references_module
    from locate.features import extract_gallery_features
    from locate.references import References
    from locate.refine import refine_candidates

    extract_gallery_features(index_copy, sift(), progress=False)
    gallery = GalleryIndex.open(index_copy)
    ids = list(range(len(gallery)))
    records = gallery.table.records(ids)
    # the query: 128 m of ground around pixel (430, 370), turned 30 deg; its tile is the one holding it
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    shift = np.array([430.0, 370.0]) - np.array([[c, -s], [s, c]]) @ np.array([127.5, 127.5])
    query = cut(ground, similarity(30.0, 1.0, *shift))

    def distance(i: int) -> float:  # of the tile's centre from the query's, pixels
        return abs(records[i].window.col_off + 100 - 430) + abs(records[i].window.row_off + 100 - 370)

    order = sorted(ids, key=distance)[:3]
    candidates = [records[i] for i in order]
    fresh = refine_candidates(query, candidates, [0.9, 0.8, 0.7], 0.05, matcher=sift())
    stored = References(sift(), gallery.local_features["sift"])
    monkeypatch.setattr(references_module, "read_ground", lambda *a, **k: pytest.fail("read pixels"))
    cached = refine_candidates(query, candidates, [0.9, 0.8, 0.7], 0.05, references=stored, ids=order)
    assert fresh.verified and cached.verified and cached.order == fresh.order
    assert cached.inliers == pytest.approx(fresh.inliers, abs=3)  # float16 descriptors
    assert (cached.lat, cached.lon) == pytest.approx((fresh.lat, fresh.lon), abs=2e-6)  # ~0.2 m


def test_stored_features_made_with_other_settings_are_not_used(index_copy):
    from locate.features import extract_gallery_features
    from locate.references import References
    from locate.verify import SiftMatcher

    class FewerFeatures(SiftMatcher):
        @property
        def reference_settings(self) -> dict[str, object]:
            return {"max_features": 500}

    extract_gallery_features(index_copy, sift(), progress=False)
    store = GalleryIndex.open(index_copy).local_features["sift"]
    references = References(FewerFeatures(), store)
    assert not references.stored and "max_features" in references.mismatch
    assert References(sift(), store).stored


def test_a_merge_carries_a_set_every_shard_has_and_leaves_out_the_others(geotiff_index, tmp_path):
    from locate.features import extract_gallery_features

    shards = [tmp_path / "a", tmp_path / "b", tmp_path / "c"]
    for shard in shards:
        shutil.copytree(geotiff_index, shard)
    for shard in shards[:2]:
        extract_gallery_features(shard, sift(), progress=False)
    merge_indexes(tmp_path / "ab", shards[:2])
    merged, shard = GalleryIndex.open(tmp_path / "ab"), GalleryIndex.open(shards[1])
    n = len(shard)
    assert len(merged) == 2 * n and [e.name for e in merged.manifest.local_features] == ["sift"]
    for i in (0, 7, n - 1):
        np.testing.assert_array_equal(
            merged.local_features["sift"].get(n + i).descriptors,
            shard.local_features["sift"].get(i).descriptors,
        )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        merge_indexes(tmp_path / "ac", [shards[0], shards[2]])
    assert any("sift features are not in every shard" in str(w.message) for w in caught)
    assert GalleryIndex.open(tmp_path / "ac").manifest.local_features == []


def test_a_flight_verifier_uses_the_stored_window_of_the_item_nearest_a_position(
    index_copy, ground, monkeypatch
):
    import locate.references as references_module
    from locate.features import extract_gallery_features
    from locate.refine import GalleryVerifier
    from locate.states import GalleryStates

    extract_gallery_features(index_copy, sift(), progress=False)
    verifier = GalleryVerifier(GalleryStates.of(GalleryIndex.open(index_copy)), sift())
    assert verifier.references.stored
    query = cut(ground, similarity(0.0, 1.0, 300.0 - 127.5, 500.0 - 127.5))  # centred on pixel (300, 500)
    from pyproj import Transformer

    east, north = ORIGIN[0] + 300.5 * 0.5, ORIGIN[1] - 500.5 * 0.5
    lon, lat = Transformer.from_crs("EPSG:2056", "EPSG:4326", always_xy=True).transform(east, north)
    monkeypatch.setattr(references_module, "read_ground", lambda *a, **k: pytest.fail("read pixels"))
    found = verifier.around(query, lat + 0.0002, lon - 0.0002)  # ~25 m off: the window still holds it
    assert found is not None
    assert (found.lat, found.lon) == pytest.approx((lat, lon), abs=3e-6)


def test_a_prior_search_goes_through_the_items_inside_it_to_one_that_scores_last(geotiff_index, ground):
    from locate.refine import VERIFY_HALF_M, GalleryVerifier
    from locate.states import GalleryStates

    states = GalleryStates.of(GalleryIndex.open(geotiff_index))
    verifier = GalleryVerifier(states, sift())
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    shift = np.array([430.0, 370.0]) - np.array([[c, -s], [s, c]]) @ np.array([127.5, 127.5])
    query = cut(ground, similarity(30.0, 1.0, *shift))
    truth = states.plane.states[np.argmin([abs(states.records[int(i)].window.col_off - 400)
                                           + abs(states.records[int(i)].window.row_off - 200)
                                           for i in states.ids])]  # fmt: skip
    point = truth + np.array([60.0, -40.0])  # the prior's centre, 72 m off the query's tile
    scores = -np.linalg.norm(states.plane.states - point, axis=1)  # ranks the tile nearest the point first
    scores[np.argmin(np.linalg.norm(states.plane.states - truth, axis=1))] = -1e6  # and the true one last
    found = verifier.inside(query, point, 120.0, scores, 0.05, budget=8)
    reach = max(120.0, VERIFY_HALF_M)  # a prior is searched at least this far
    within = np.flatnonzero(np.linalg.norm(states.plane.states - point, axis=1) <= reach)
    assert found is not None and found.verified and found.tried > 1  # past the best-scored ones
    assert len(found.order) == min(8, len(within)) and found.tried <= len(found.order)
    assert verifier.inside(query, point + 5000, 120.0, scores, 0.05, budget=8) is None  # nothing there


def test_stored_vlads_rank_the_tile_a_query_shows_near_the_top(index_copy, ground):
    from index.vlad import VladCodebook, search_vlad
    from locate.features import extract_gallery_features
    from locate.verify import query_features

    extract_gallery_features(index_copy, sift(), progress=False)
    gallery = GalleryIndex.open(index_copy)
    store = gallery.local_features["sift"]
    assert store.vlad.shape == (16, 64 * 128) and store.entry.vlad_dim == 64 * 128
    np.testing.assert_allclose(np.linalg.norm(np.asarray(store.vlad, np.float32), axis=1), 1.0, atol=2e-3)
    query = cut(ground, similarity(0.0, 1.0, 400.0, 200.0), size=200)  # tile (400, 200)'s 200 px, whole
    features = query_features(query, sift())
    codebook = VladCodebook(np.asarray(store.vlad_codebook))
    ids, scores = search_vlad(store, codebook.describe(features.views[0].descriptors), k=3)
    records = gallery.table.records([int(i) for i in ids])
    assert (records[int(ids[0])].window.col_off, records[int(ids[0])].window.row_off) == (400, 200)
    assert scores[0] >= scores[1] >= scores[2]
    allowed = [i for i in range(16) if i != int(ids[0])]
    assert (
        int(ids[0]) not in search_vlad(store, codebook.describe(features.views[0].descriptors), 3, allowed)[0]
    )
