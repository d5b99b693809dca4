"""Galleries too large for memory: the float16 vector store, exact re-ranking, the streamed build (through
bench_scale's generated gallery, as the 10M benchmark runs it) and merging compressed shards."""

from __future__ import annotations

import tracemalloc

import faiss
import numpy as np
import pytest

from index.build.options import BuildOptions
from index.faiss_index import RECALL_TARGET, RERANK_DEPTHS, keeps_exact_vectors
from index.gallery import GalleryIndex, Near
from index.merge import merge_indexes
from index.store import read_manifest, replace_manifest
from index.vectors import VECTORS_FILE, ExactNeighbours, VectorStore, VectorWriter
from tests.support.bench import load_bench_script

DIM = 1536  # the demo model's, which plans the builds


def unit_vectors(n: int, dim: int = DIM, seed: int = 0, clusters: int = 50) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((clusters, dim))
    x = centres[rng.integers(0, clusters, n)] + 0.8 * rng.standard_normal((n, dim))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def flat_search(rows: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    exact = faiss.IndexFlatL2(rows.shape[1])
    exact.add(rows)
    return exact.search(queries, k)[1]


def test_the_store_gives_back_float16_rows_and_reranks_exactly(tmp_path):
    rows = unit_vectors(300, dim=64)
    writer = VectorWriter(tmp_path / VECTORS_FILE, 300, 64)
    writer.append(rows[:100])
    writer.append(rows[100:])
    writer.close()
    store = VectorStore(tmp_path / VECTORS_FILE)
    ids = np.array([299, 3, 150, 3])
    np.testing.assert_array_equal(store.rows(ids), rows[ids].astype(np.float16).astype(np.float32))
    many = np.random.default_rng(1).integers(0, 300, 1000)  # read by the store's threads
    np.testing.assert_array_equal(store.rows(many), rows[many].astype(np.float16).astype(np.float32))
    runs = np.concatenate([np.arange(10, 60), [5, 4], np.arange(200, 290), [0, 1, 299]])  # one read a run
    np.testing.assert_array_equal(store.rows(runs), rows[runs].astype(np.float16).astype(np.float32))
    queries = rows[:5]
    candidates = np.tile(np.arange(-1, 299), (5, 1))  # every row, and a FAISS "none"
    distances, found = store.rerank(queries, candidates, 10)
    np.testing.assert_array_equal(found, flat_search(store.rows(np.arange(300)), queries, 10))
    assert np.all(np.diff(distances, axis=1) >= 0)
    few = np.array([[7, -1, -1]])
    _, found = store.rerank(rows[:1], few, 3)
    assert found.tolist() == [[7, -1, -1]]  # fewer candidates than k: padded as FAISS pads


def test_a_short_store_is_refused(tmp_path):
    writer = VectorWriter(tmp_path / VECTORS_FILE, 10, 8)
    writer.append(np.zeros((4, 8), np.float32))
    with pytest.raises(ValueError, match="4 of 10 rows"):
        writer.close()


def test_exact_neighbours_streamed_in_chunks_equal_one_flat_search():
    rows, queries = unit_vectors(5000, dim=32, seed=1), unit_vectors(40, dim=32, seed=2)
    search = ExactNeighbours(queries, 11)
    for start in range(0, 5000, 777):
        search.add(start, rows[start : start + 777])
    np.testing.assert_array_equal(search.ids, flat_search(rows, queries, 11))


def test_exact_factories_are_told_from_compressed_ones():
    for factory in ("Flat", "IVF4096,Flat", "IVF16384_HNSW32,Flat", "HNSW32", "HNSW32,Flat"):
        assert keeps_exact_vectors(factory), factory
    for factory in ("IVF4096,SQ8", "PCAR256,IVF4096,PQ64", "IVF1024,PQ96", "OPQ64,IVF1024,PQ64", "PQ32"):
        assert not keeps_exact_vectors(factory), factory


@pytest.fixture(scope="module")
def scale():
    return load_bench_script("bench_scale")


def smooth_world(grid: np.ndarray, seed: int) -> np.ndarray:
    """Descriptors that change smoothly over the ground, as a real tile's overlapping neighbours do:
    random Fourier features of the position (wavelengths around 2 km) mixed into DIM dimensions."""
    rng = np.random.default_rng(seed)
    frequencies = rng.normal(0, 2 * np.pi / 2000, (64, 2))
    features = np.cos(grid @ frequencies.T + rng.uniform(0, 2 * np.pi, 64))
    x = features @ rng.standard_normal((64, DIM)) + 0.3 * rng.standard_normal((len(grid), DIM))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def generated(scale, count: int, seed: int = 0):
    side = 20
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2) * 35.0
    base = scale.Base(smooth_world(grid, seed), grid, side * 35.0, "test")
    return scale.GeneratedGallery(base, count, seed=seed)


# The --auto family (a PCA, IVF, PQ) for the streaming test; the others need only some compressed type:
# SQ8 trains at once (PQ16's code books on 3000 x 1536-d take 18 s here).
COMPRESSED = BuildOptions(
    view="satellite", factory="PCAR64,IVF32,PQ16", partition_size=512, train_size=3000, workers=0
)
QUICK = BuildOptions(view="satellite", factory="IVF16,SQ8", partition_size=512, train_size=3000, workers=0)


def test_a_compressed_build_streams_and_reranks_to_exact_results(scale, tmp_path):
    gallery = generated(scale, 20_000)
    tracemalloc.start()
    figures = scale.build(tmp_path / "index", gallery, COMPRESSED, progress=False)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    every = gallery.descriptors(range(0, 20_000))
    # The build held every descriptor (123 MB); now the training sample (3000: 18 MB), the recall queries
    # and a partition. (tracemalloc sees numpy's buffers, not FAISS's.)
    assert peak < 0.3 * every.nbytes
    index = GalleryIndex.open(tmp_path / "index")
    assert index.manifest.vector_store and index.manifest.search_params["rerank"] in RERANK_DEPTHS
    assert index.manifest.recall.at_10 >= 0.95 and figures["build_recall_at_10"] >= 0.95
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # partitions and spool removed
    np.testing.assert_allclose(index.vectors(np.arange(20_000)), every, atol=1e-3)  # float16
    queries = gallery.queries(50, seed=3)
    exact = flat_search(index.store.rows(np.arange(20_000)), queries, 10)
    found = np.array([[h.id for h in hits] for hits in index.search(queries, 10)])
    assert np.mean([len(set(f) & set(t)) / 10 for f, t in zip(found, exact, strict=True)]) >= 0.95
    no_rerank = np.array([[h.id for h in hits] for hits in index.search(queries, 10, params={"rerank": 0})])
    assert np.mean(no_rerank == exact) < np.mean(found == exact)  # the codes alone rank worse


def test_near_searches_a_compressed_index_exactly_from_the_store(scale, tmp_path):
    gallery = generated(scale, 3000, seed=4)
    scale.build(tmp_path / "index", gallery, QUICK, progress=False)
    index = GalleryIndex.open(tmp_path / "index")
    first = index.table.records([1234])[1234]
    near = Near(first.lat, first.lon, 100.0)
    allowed = np.array(index.table.ids_near(near.lat, near.lon, near.radius_m))
    assert 1 < len(allowed) < 100
    query = gallery.queries(1, seed=5)
    hits = index.search(query, 5, near=near)
    stored = index.store.rows(allowed)
    expected = allowed[np.argsort(((stored - query) ** 2).sum(1), kind="stable")[:5]]
    assert [h.id for h in hits[0]] == expected.tolist()


def test_compressed_shards_merge_with_their_stores(scale, tmp_path):
    a, b = generated(scale, 2000, seed=6), generated(scale, 1500, seed=7)
    scale.build(tmp_path / "a", a, QUICK, progress=False)
    shard_b = BuildOptions(**{**QUICK.__dict__, "trained_from": tmp_path / "a"})
    scale.build(tmp_path / "b", b, shard_b, progress=False)
    merged = merge_indexes(tmp_path / "merged", [tmp_path / "a", tmp_path / "b"])
    assert merged.count == 3500 and merged.vector_store
    index = GalleryIndex.open(tmp_path / "merged")
    expected = np.concatenate([a.descriptors(range(0, 2000)), b.descriptors(range(0, 1500))])
    np.testing.assert_allclose(index.vectors(np.arange(3500)), expected, atol=1e-3)
    hit = index.search(expected[2100], 1)[0][0]
    assert hit.id == 2100 and hit.record.name == "r0/t100"  # b item 100, after the 2000 of a


def test_a_resumed_build_reuses_the_quantizer_it_trained(scale, tmp_path, monkeypatch):
    import index.build.assemble as assemble

    gallery = generated(scale, 3000, seed=8)

    def disk_full(*args, **kwargs):
        raise OSError("disk full")

    with monkeypatch.context() as patch:
        patch.setattr(assemble, "write_index", disk_full)  # fails after training and filling
        with pytest.raises(OSError, match="disk full"):
            scale.build(tmp_path / "index", gallery, QUICK, progress=False)
    assert len(list(tmp_path.glob(".index.work-*/trained-*.faiss"))) == 1

    def no_training(*args, **kwargs):
        raise AssertionError("trained again")

    monkeypatch.setattr(assemble, "train_index", no_training)
    scale.build(tmp_path / "index", gallery, QUICK, progress=False)
    assert GalleryIndex.open(tmp_path / "index").manifest.train_vectors == 3000


def test_retune_tunes_a_built_index_again_and_keeps_its_build_stamp(scale, tmp_path):
    gallery = generated(scale, 3000, seed=9)
    scale.build(tmp_path / "index", gallery, QUICK, progress=False)
    built = read_manifest(tmp_path / "index")
    stale = {"search_params": {"nprobe": 1, "rerank": 32}, "recall": None}  # as a search fix would leave it
    replace_manifest(tmp_path / "index", built.model_copy(update=stale))
    answer = scale.retune(tmp_path / "index")
    again = read_manifest(tmp_path / "index")
    assert again.search_params == answer["search_params"] and again.search_params["rerank"] in RERANK_DEPTHS
    assert again.recall.at_10 >= RECALL_TARGET and again.recall.queries == built.recall.queries
    assert again.built_at == built.built_at and again.count == built.count  # the build itself untouched
