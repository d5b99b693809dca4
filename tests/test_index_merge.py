"""`asa-index merge` (index/merge.py): shards equal one build; incompatible shards are refused; a failed
merge keeps the old index."""

from __future__ import annotations

import json
import subprocess

import faiss
import numpy as np
import pytest

from index.gallery import GalleryIndex
from index.merge import merge_indexes
from index.sources import Sources
from index.store import MANIFEST_FILE, IndexFormatError
from tests.support.index import build, gallery_sources, names_of, vectors_of


def test_merge_of_two_shards_equals_one_build(synth, tmp_path):
    gallery = synth / "test" / "gallery_drone"
    table = synth / "geotags.csv"
    locations = sorted(p.name for p in gallery.iterdir())
    halves = [tmp_path / "a", tmp_path / "b"]
    for half, names in zip(halves, (locations[:5], locations[5:]), strict=True):
        half.mkdir()
        for name in names:
            (half / name).symlink_to(gallery / name)
    # one image per batch in every build: the conv stem's float32 kernels depend on the batch's make-up
    # (~3e-6), and the merge itself must add nothing, so the vectors must be equal
    one = {"view": "drone", "batch_size": 1}
    build(tmp_path / "shard-a", Sources(images=[(halves[0], table)]), **one)
    build(tmp_path / "shard-b", Sources(images=[(halves[1], table)]), **one)
    build(tmp_path / "whole", Sources(images=[(halves[0], table), (halves[1], table)]), **one)
    merge_indexes(tmp_path / "merged", [tmp_path / "shard-a", tmp_path / "shard-b"])
    assert names_of(tmp_path / "merged") == names_of(tmp_path / "whole")
    np.testing.assert_array_equal(vectors_of(tmp_path / "merged"), vectors_of(tmp_path / "whole"))
    merged = GalleryIndex.open(tmp_path / "merged")
    assert len(merged) == 24 and merged.manifest.view == "drone"


def test_failed_merge_keeps_the_old_index_and_no_staging(synth, satellite_index, tmp_path, monkeypatch):
    build(tmp_path / "shard", gallery_sources(synth), view="satellite")
    out = tmp_path / "merged"
    subprocess.run(["cp", "-r", str(satellite_index), str(out)], check=True)
    import index.publish as publish_module

    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(publish_module, "write_manifest", fail)  # the last file of a new index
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
    manifest["model"]["from_a_newer_version"] = 1  # a config this version cannot read: one line, no traceback
    (old / MANIFEST_FILE).write_text(json.dumps(manifest))
    with pytest.raises(IndexFormatError, match="model config not readable"):
        merge_indexes(tmp_path / "merged-3", [tmp_path / "new", old])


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
