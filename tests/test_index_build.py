"""`asa-index build` (index/build/): atomic replacement, kill and resume, the 2-process build, tuned recall,
the training sample, and builds that must fail with one line."""

from __future__ import annotations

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
from index.build.spool import spool_records
from index.cli.index import main as index_main
from index.gallery import GalleryIndex
from index.sources import Sources
from index.torch_describer import TorchDescriber
from model.checkpoint import DEMO_CHECKPOINT
from tests.support import REPO
from tests.support.index import build, gallery_sources, names_of, vectors_of
from tests.support.servers import free_port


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

    monkeypatch.setattr(publish_module, "write_manifest", fail)  # the last file of a new index
    with pytest.raises(RuntimeError, match="disk full"):
        build(out, gallery_sources(synth, "drone"), view="drone")
    old = GalleryIndex.open(out)
    assert old.manifest.view == "satellite" and np.array_equal(vectors_of(out), before)
    monkeypatch.undo()
    build(out, gallery_sources(synth, "drone"), view="drone")
    assert GalleryIndex.open(out).manifest.view == "drone"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging, work or spool left


def cli_build(out: Path, gallery: Path, geotags: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "index.cli.index",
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
    gallery = tmp_path / "gallery"  # 8 copies of the drone gallery: long enough a build to kill mid-way
    for copy in range(8):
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
    assert 2 <= len(kept) < 24  # killed mid-way (192 items = 24 partitions)
    assert GalleryIndex.open(out).manifest.view == "satellite"  # the old index, untouched and loadable
    assert not list(tmp_path.glob(".index.new-*"))  # no half-assembled index either

    resumed = subprocess.run(args, env=env, cwd=REPO, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert GalleryIndex.open(out).manifest.view == "drone" and len(GalleryIndex.open(out)) == 192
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
    describer = TorchDescriber.from_checkpoint(DEMO_CHECKPOINT, "cpu")
    _, digest = spool_records(sources.iter_records(), out.parent / "spooled.sqlite")
    work = work_directory(out.resolve(), plan_hash(digest, describer, RESUME_OPTIONS))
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
    rewritten = Path(next(sources.iter_records()).path)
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
