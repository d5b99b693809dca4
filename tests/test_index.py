"""The index store and build: search correctness, the near filter, validation on open, atomic replacement,
resume, merge, and the 2-process build, on a tiny asa-synth gallery with the committed demo model."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import faiss
import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from PIL import Image

from index.build.options import BuildOptions
from index.build.plan import plan_hash, work_directory
from index.build.runner import build_index
from index.cli import main as index_main
from index.embed import Embedder
from index.gallery import GalleryIndex, Near
from index.merge import merge_indexes
from index.records import GalleryRecord
from index.sources import Sources, load_item_image
from index.store import MANIFEST_FILE, GalleryTable, IndexFormatError, haversine_m, write_gallery
from model.checkpoint import DEMO_CHECKPOINT
from synth.writer import SynthConfig, generate
from tests.support import REPO
from tests.support.servers import free_port


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    generate(
        SynthConfig(root, seed=11, train_locations=0, test_locations=8, distractors=4, views=2, size=64),
        progress=False,
    )
    return root


def gallery_sources(synth: Path, view: str = "satellite") -> Sources:
    folder = "gallery_satellite" if view == "satellite" else "gallery_drone"
    return Sources(images=[(synth / "test" / folder, synth / "geotags.csv")])


def build(out: Path, sources: Sources, **options) -> None:
    options = {"view": "satellite", "workers": 0, "batch_size": 4, **options}
    build_index(out, sources, DEMO_CHECKPOINT, BuildOptions(**options), device="cpu", progress=False)


@pytest.fixture(scope="module")
def satellite_index(synth, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("indexes") / "satellite"
    build(out, gallery_sources(synth))
    return out


def test_gallery_item_finds_itself_first(synth, satellite_index, embedder):
    index = GalleryIndex.open(satellite_index, embedder.checkpoint_sha256)
    records = index.table.records(range(len(index)))
    images = [load_item_image(records[i], embedder.config.img_size) for i in range(len(index))]
    results = index.search(embedder.describe_images(images), k=3)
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


def test_near_filter_restricts_to_radius(satellite_index, embedder):
    index = GalleryIndex.open(satellite_index)
    records = list(index.table.all_records())
    centre = records[0]
    distances = sorted(haversine_m(centre.lat, centre.lon, r.lat, r.lon) for r in records[1:])
    radius = (distances[1] + distances[2]) / 2  # the item, and the two nearest neighbours' footprints at most
    query = embedder.describe_images([load_item_image(records[5], embedder.config.img_size)])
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


def vectors_of(path: Path) -> np.ndarray:
    index = faiss.read_index(str(path / "index.faiss"))
    return index.reconstruct_n(0, index.ntotal)


def names_of(path: Path) -> list[str]:
    return [r.name for r in GalleryIndex.open(path).table.all_records()]


def test_merge_of_two_shards_equals_one_build(synth, tmp_path):
    gallery = synth / "test" / "gallery_drone"
    table = synth / "geotags.csv"
    locations = sorted(p.name for p in gallery.iterdir())
    halves = [tmp_path / "a", tmp_path / "b"]
    for half, names in zip(halves, (locations[:5], locations[5:]), strict=True):
        half.mkdir()
        for name in names:
            (half / name).symlink_to(gallery / name)
    build(tmp_path / "shard-a", Sources(images=[(halves[0], table)]), view="drone")
    build(tmp_path / "shard-b", Sources(images=[(halves[1], table)]), view="drone")
    build(tmp_path / "whole", Sources(images=[(halves[0], table), (halves[1], table)]), view="drone")
    merge_indexes(tmp_path / "merged", [tmp_path / "shard-a", tmp_path / "shard-b"])
    assert names_of(tmp_path / "merged") == names_of(tmp_path / "whole")
    np.testing.assert_allclose(vectors_of(tmp_path / "merged"), vectors_of(tmp_path / "whole"), atol=1e-6)
    merged = GalleryIndex.open(tmp_path / "merged")
    assert len(merged) == 24 and merged.manifest.view == "drone"


def test_failed_merge_keeps_the_old_index_and_no_staging(synth, satellite_index, tmp_path, monkeypatch):
    build(tmp_path / "shard", gallery_sources(synth), view="satellite")
    out = tmp_path / "merged"
    subprocess.run(["cp", "-r", str(satellite_index), str(out)], check=True)
    import index.publish as publish_module

    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(publish_module, "write_gallery", fail)
    with pytest.raises(OSError, match="disk full"):
        merge_indexes(out, [satellite_index, tmp_path / "shard"])
    assert len(GalleryIndex.open(out)) == len(GalleryIndex.open(satellite_index))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_merge_refuses_different_views(satellite_index, synth, tmp_path):
    build(tmp_path / "drone", gallery_sources(synth, "drone"), view="drone")
    with pytest.raises(IndexFormatError, match="view differs"):
        merge_indexes(tmp_path / "m", [satellite_index, tmp_path / "drone"])


def test_a_shard_from_before_the_normalisation_was_recorded_still_merges(satellite_index, synth, tmp_path):
    build(tmp_path / "new", gallery_sources(synth), view="satellite")
    old = tmp_path / "old"
    subprocess.run(["cp", "-r", str(satellite_index), str(old)], check=True)
    manifest = json.loads((old / MANIFEST_FILE).read_text())
    for field in ("mean", "std", "resize"):  # what an index built before these were recorded lacks
        del manifest["model"][field]
    (old / MANIFEST_FILE).write_text(json.dumps(manifest))
    merged = merge_indexes(tmp_path / "merged", [old, tmp_path / "new"])
    assert merged.count == 2 * len(GalleryIndex.open(satellite_index))
    manifest["model"]["img_size"] += 16  # a real difference is still refused
    (old / MANIFEST_FILE).write_text(json.dumps(manifest))
    with pytest.raises(IndexFormatError, match="model differs"):
        merge_indexes(tmp_path / "merged-2", [old, tmp_path / "new"])


def test_ivf_index_records_tuned_recall(synth, tmp_path):
    build(tmp_path / "ivf", gallery_sources(synth, "drone"), view="drone", factory="IVF2,Flat")
    manifest = GalleryIndex.open(tmp_path / "ivf").manifest
    assert manifest.factory == "IVF2,Flat" and manifest.trained_sha256 is not None
    assert manifest.train_vectors == manifest.count  # a small gallery trains on all of itself
    assert manifest.recall is not None and manifest.recall.at_10 >= 0.95
    assert set(manifest.search_params) == {"nprobe"}
    # the same vectors as the exact index, whatever the inverted lists
    build(tmp_path / "flat", gallery_sources(synth, "drone"), view="drone")
    ivf_index = faiss.read_index(str(tmp_path / "ivf" / "index.faiss"))
    faiss.extract_index_ivf(ivf_index).make_direct_map()
    np.testing.assert_allclose(
        ivf_index.reconstruct_n(0, ivf_index.ntotal), vectors_of(tmp_path / "flat"), atol=1e-6
    )


def test_rebuild_replaces_and_failed_build_keeps_old(synth, satellite_index, tmp_path, monkeypatch):
    out = tmp_path / "index"
    subprocess.run(["cp", "-r", str(satellite_index), str(out)], check=True)
    before = vectors_of(out)
    import index.publish as publish_module

    def fail(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(publish_module, "write_gallery", fail)
    with pytest.raises(RuntimeError, match="disk full"):
        build(out, gallery_sources(synth, "drone"), view="drone")
    old = GalleryIndex.open(out)
    assert old.manifest.view == "satellite" and np.array_equal(vectors_of(out), before)
    monkeypatch.undo()
    build(out, gallery_sources(synth, "drone"), view="drone")
    assert GalleryIndex.open(out).manifest.view == "drone"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging or work dirs left


def cli_build(out: Path, gallery: Path, geotags: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "index.cli",
        "build",
        "--out",
        str(out),
        "--view",
        "drone",
        "--device",
        "cpu",
        "--images",
        str(gallery),
        "--geotags",
        str(geotags),
        "--workers",
        "0",
        "--no-progress",
        *extra,
    ]


def test_killed_build_keeps_old_index_and_resumes(synth, satellite_index, tmp_path):
    out = tmp_path / "index"
    subprocess.run(["cp", "-r", str(satellite_index), str(out)], check=True)
    gallery = tmp_path / "gallery"  # 20 copies of the drone gallery: long enough a build to kill mid-way
    for copy in range(20):
        (gallery / f"copy{copy:02d}").mkdir(parents=True)
        for location in (synth / "test" / "gallery_drone").iterdir():
            (gallery / f"copy{copy:02d}" / location.name).symlink_to(location)
    args = cli_build(out, gallery, synth / "geotags.csv", "--batch-size", "4", "--partition-size", "8")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    job = subprocess.Popen(args, env=env, cwd=REPO, stderr=subprocess.DEVNULL)
    work_dirs: list[Path] = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not any(len(list(w.glob("part-*.npz"))) >= 2 for w in work_dirs):
        time.sleep(0.02)
        work_dirs = list(tmp_path.glob(".index.work-*"))
    job.send_signal(signal.SIGKILL)
    job.wait()
    assert work_dirs, "the build never saved a partition"
    kept = {p.name: p.stat().st_mtime_ns for p in work_dirs[0].glob("part-*.npz")}
    assert 2 <= len(kept) < 60  # killed mid-way (480 items = 60 partitions)
    assert GalleryIndex.open(out).manifest.view == "satellite"  # the old index, untouched and loadable
    assert not list(tmp_path.glob(".index.new-*"))  # no half-assembled index either

    resumed = subprocess.run(args, env=env, cwd=REPO, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert GalleryIndex.open(out).manifest.view == "drone" and len(GalleryIndex.open(out)) == 480
    assert not work_dirs[0].exists()  # cleaned up after success
    fresh = tmp_path / "fresh"
    subprocess.run(
        cli_build(fresh, gallery, synth / "geotags.csv", "--batch-size", "4", "--partition-size", "8"),
        env=env,
        cwd=REPO,
        check=True,
        stderr=subprocess.DEVNULL,
    )
    np.testing.assert_allclose(vectors_of(out), vectors_of(fresh), atol=1e-6)
    assert names_of(out) == names_of(fresh)


RESUME_OPTIONS = BuildOptions(view="drone", workers=0, batch_size=2, partition_size=4)


def plant_finished_partition(out: Path, sources: Sources) -> None:
    """A "finished" partition 0 (vectors all 7.0, recognisable) in the work folder of building `out`."""
    embedder = Embedder.from_checkpoint(DEMO_CHECKPOINT, "cpu")
    work = work_directory(out.resolve(), plan_hash(sources.records(), embedder, RESUME_OPTIONS))
    work.mkdir(parents=True)
    marker = np.full((4, 1536), 7.0, dtype=np.float32)
    np.savez(work / "part-000000.npz", vectors=marker, positions=np.arange(4), ok=np.ones(4, bool))


def test_resume_skips_finished_partitions(synth, tmp_path):
    sources = gallery_sources(synth, "drone")
    plant_finished_partition(tmp_path / "out", sources)
    build_index(tmp_path / "out", sources, DEMO_CHECKPOINT, RESUME_OPTIONS, device="cpu", progress=False)
    vectors = vectors_of(tmp_path / "out")
    assert np.all(vectors[:4] == 7.0) and not np.any(vectors[4:] == 7.0)


def test_resume_re_embeds_a_file_rewritten_under_its_old_name(synth, tmp_path):
    copy = tmp_path / "synth"
    shutil.copytree(synth, copy)
    sources = gallery_sources(copy, "drone")
    plant_finished_partition(tmp_path / "out", sources)  # as if embedded from the old file
    rewritten = Path(sources.records()[0].path)
    Image.open(rewritten).rotate(90).save(rewritten, format="JPEG")  # same name, new pixels
    os.utime(rewritten, ns=(1, 1))  # a distinct mtime even on a coarse-timestamp filesystem
    build_index(tmp_path / "out", sources, DEMO_CHECKPOINT, RESUME_OPTIONS, device="cpu", progress=False)
    vectors = vectors_of(tmp_path / "out")
    assert not np.any(vectors == 7.0)
    build_index(tmp_path / "fresh", sources, DEMO_CHECKPOINT, RESUME_OPTIONS, device="cpu", progress=False)
    np.testing.assert_allclose(vectors, vectors_of(tmp_path / "fresh"), atol=1e-6)


def ddp_build(rank: int, world_size: int, port: int, synth: str, out: str) -> None:
    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        RANK=str(rank),
        WORLD_SIZE=str(world_size),
        LOCAL_RANK=str(rank),
    )
    torch.set_num_threads(1)
    options = BuildOptions(view="drone", workers=0, batch_size=2, partition_size=4)
    build_index(
        out, gallery_sources(Path(synth), "drone"), DEMO_CHECKPOINT, options, device="cpu", progress=False
    )


def test_two_process_build_equals_one(synth, tmp_path):
    mp.spawn(ddp_build, args=(2, free_port(), str(synth), str(tmp_path / "two")), nprocs=2)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as each rank ran
    try:
        build(tmp_path / "one", gallery_sources(synth, "drone"), view="drone", batch_size=2, partition_size=4)
    finally:
        torch.set_num_threads(threads)
    assert names_of(tmp_path / "two") == names_of(tmp_path / "one")
    np.testing.assert_allclose(vectors_of(tmp_path / "two"), vectors_of(tmp_path / "one"), atol=1e-6)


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


def test_trained_shards_merge_only_with_the_same_quantizer(synth, tmp_path):
    gallery, table = synth / "test" / "gallery_drone", synth / "geotags.csv"
    halves = [tmp_path / "a", tmp_path / "b"]
    locations = sorted(p.name for p in gallery.iterdir())
    for half, names in zip(halves, (locations[:6], locations[6:]), strict=True):
        half.mkdir()
        for name in names:
            (half / name).symlink_to(gallery / name)
    build(tmp_path / "shard-a", Sources(images=[(halves[0], table)]), view="drone", factory="IVF4,Flat")
    build(
        tmp_path / "shard-b",
        Sources(images=[(halves[1], table)]),
        view="drone",
        factory="IVF4,Flat",
        trained_from=tmp_path / "shard-a",
    )
    build(tmp_path / "own", Sources(images=[(halves[1], table)]), view="drone", factory="IVF4,Flat")
    shard_a, shard_b = (GalleryIndex.open(tmp_path / s).manifest for s in ("shard-a", "shard-b"))
    assert shard_b.train_vectors == shard_a.train_vectors == shard_a.count  # trained once, on shard a
    with pytest.raises(IndexFormatError, match="trained_sha256 differs"):
        merge_indexes(tmp_path / "bad", [tmp_path / "shard-a", tmp_path / "own"])
    merge_indexes(tmp_path / "merged", [tmp_path / "shard-a", tmp_path / "shard-b"])
    merged = faiss.read_index(str(tmp_path / "merged" / "index.faiss"))
    faiss.extract_index_ivf(merged).make_direct_map()
    build(tmp_path / "flat", Sources(images=[(halves[0], table), (halves[1], table)]), view="drone")
    np.testing.assert_allclose(
        merged.reconstruct_n(0, merged.ntotal), vectors_of(tmp_path / "flat"), atol=1e-6
    )
    assert names_of(tmp_path / "merged") == names_of(tmp_path / "flat")


def build_argv(out: Path, images: Path, geotags: Path, *extra: str) -> list[str]:
    """`asa-index build` arguments for a drone build of one image folder, in-process and quiet."""
    return [
        "build",
        "--out",
        str(out),
        "--view",
        "drone",
        "--workers",
        "0",
        "--no-progress",
        "--images",
        str(images),
        "--geotags",
        str(geotags),
        *extra,
    ]


def test_build_never_replaces_a_folder_that_is_not_an_index(synth, tmp_path, capsys):
    images = tmp_path / "my-photos"
    images.mkdir()
    (images / "keep.jpg").write_bytes(b"precious")
    argv = build_argv(images, synth / "test" / "gallery_drone", synth / "geotags.csv")
    assert index_main(argv) == 2
    assert "not an asa-geoloc index; refusing" in capsys.readouterr().err
    assert (images / "keep.jpg").read_bytes() == b"precious"


@pytest.mark.parametrize("factory", ["HNSW8,Flat", "IVF8,Flat"])
def test_near_finds_every_allowed_item_on_approximate_indexes(synth, tmp_path, embedder, factory):
    build(tmp_path / "approx", gallery_sources(synth, "drone"), view="drone", factory=factory)
    index = GalleryIndex.open(tmp_path / "approx")
    records = list(index.table.all_records())
    centre = next(r for r in records if r.has_position)
    near = Near(centre.lat, centre.lon, 200.0)
    allowed = index.table.ids_near(near.lat, near.lon, near.radius_m)
    query = embedder.describe_images([load_item_image(records[-1], embedder.config.img_size)])
    hits = index.search(query, k=len(records), near=near)[0]
    assert sorted(h.id for h in hits) == allowed  # all of them, whatever lists or graph the query reaches
    exact = {i: float(((index.index.reconstruct(i) - query[0]) ** 2).sum()) for i in allowed}
    assert [h.id for h in hits] == sorted(allowed, key=lambda i: (exact[i], i))


def test_unusable_builds_fail_with_one_line_before_or_instead_of_a_traceback(synth, tmp_path, capsys):
    gallery, table = synth / "test" / "gallery_drone", synth / "geotags.csv"
    assert index_main(build_argv(tmp_path / "pq", gallery, table, "--index-key", "IVF2,PQ8")) == 2
    assert "cannot train" in capsys.readouterr().err
    build(tmp_path / "flat", gallery_sources(synth, "drone"), view="drone")
    assert (
        index_main(build_argv(tmp_path / "x", gallery, table, "--trained-from", str(tmp_path / "flat"))) == 2
    )
    assert "has no trained quantizer" in capsys.readouterr().err
    broken = tmp_path / "broken"
    (broken / "0001").mkdir(parents=True)
    (broken / "0001" / "a.jpg").write_bytes(b"\xff\xd8\xff not really a jpeg")
    argv = build_argv(tmp_path / "y", broken, table)
    assert index_main(argv) == 2
    assert "none of the 1 gallery items could be read" in capsys.readouterr().err


def test_train_size_option_is_used_recorded_and_checked(synth, tmp_path, capsys):
    gallery, table = synth / "test" / "gallery_drone", synth / "geotags.csv"
    argv = build_argv(tmp_path / "ivf", gallery, table, "--index-key", "IVF2,Flat", "--train-size", "10")
    assert index_main(argv) == 0
    manifest = GalleryIndex.open(tmp_path / "ivf").manifest
    assert manifest.train_vectors == 10 < manifest.count
    capsys.readouterr()
    assert index_main(["info", str(tmp_path / "ivf")]) == 0
    assert "trained on 10" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_info:  # argparse: usage line and message, exit status 2
        index_main(build_argv(tmp_path / "zero", gallery, table, "--train-size", "0"))
    assert exit_info.value.code == 2
    assert "--train-size: must be a positive integer" in capsys.readouterr().err
    argv = build_argv(tmp_path / "few", gallery, table, "--index-key", "IVF8,Flat", "--train-size", "4")
    assert index_main(argv) == 2
    assert "a training sample of 4 vectors cannot train 8 inverted lists" in capsys.readouterr().err
    assert not (tmp_path / "few").exists()


def test_query_with_a_file_that_is_not_an_image(satellite_index, tmp_path, capsys):
    text = tmp_path / "notes.jpg"
    text.write_text("hello")
    assert index_main(["query", str(satellite_index), str(text)]) == 2
    err = capsys.readouterr().err
    assert "not a readable image" in err and "Traceback" not in err


@pytest.mark.parametrize("factory", ["Flat", "HNSW8,Flat", "IVF8,Flat", "IVF4,SQ8"])
def test_memory_mapped_index_searches_like_one_read_into_memory(synth, tmp_path, embedder, factory):
    out = tmp_path / "index"
    build(out, gallery_sources(synth, "drone"), view="drone", factory=factory)
    read, mapped = GalleryIndex.open(out, mmap=False), GalleryIndex.open(out)
    maps = Path("/proc/self/maps")
    if maps.exists():  # Linux: the file backs the mapped index's memory, not a copy
        assert str((out / "index.faiss").resolve()) in maps.read_text()
    records = list(read.table.all_records())
    queries = embedder.describe_images([load_item_image(r, embedder.config.img_size) for r in records[:4]])
    centre = next(r for r in records if r.has_position)
    for near in (None, Near(centre.lat, centre.lon, 300.0)):
        expected, got = read.search(queries, k=5, near=near), mapped.search(queries, k=5, near=near)
        assert [[(h.id, h.distance) for h in row] for row in got] == [
            [(h.id, h.distance) for h in row] for row in expected
        ]
    with pytest.raises(RuntimeError):  # views of the file are read-only: an add fails, it cannot corrupt
        mapped.index.add(queries)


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
