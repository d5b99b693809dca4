"""Index types: --auto rules, memory budgets, per-call search parameters, filtered and concurrent search."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import faiss
import numpy as np
import pytest

from index.faiss_index import (
    RERANK_DEPTHS,
    IndexConfigError,
    RecallSample,
    auto_factory,
    measure_recall,
    new_index,
    nlist_for,
    parse_memory,
    search_parameters,
    train_index,
    tune_search_params,
)
from index.store import Recall
from index.vectors import VectorStore, VectorWriter


def clustered(n: int, dim: int = 64, seed: int = 0) -> np.ndarray:
    """Unit vectors around n/20 random centres: neighbourhoods like real descriptors have."""
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((max(n // 20, 1), dim))
    x = centres[rng.integers(0, len(centres), n)] + 0.6 * rng.standard_normal((n, dim))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def test_parse_memory():
    assert parse_memory("4G") == 4 * 2**30 and parse_memory("512m") == 512 * 2**20
    assert parse_memory("1.5GB") == int(1.5 * 2**30) and parse_memory("1000") == 1000
    with pytest.raises(IndexConfigError, match="memory budget"):
        parse_memory("lots")


@pytest.mark.parametrize(
    "count, budget, expected",
    [
        (50_000, "4G", "Flat"),
        (500_000, "8G", f"IVF{nlist_for(500_000)},Flat"),
        (500_000, "2.9G", f"IVF{nlist_for(500_000)},Flat"),  # 6.2 KB/vector fits
        (500_000, "2.8G", f"PCAR256,IVF{nlist_for(500_000)},SQ8"),  # re-ranked from the vector store
        (500_000, "100M", f"PCAR256,IVF{nlist_for(500_000)},SQ4"),  # 136 bytes a vector fit, 264 do not
        (500_000, "20M", f"PCAR256,IVF{nlist_for(500_000)},PQ32"),  # the largest code that fits
        (1_000_000, "4G", "PCAR256,IVF4096,SQ8"),
        (10_000_000, "4G", "PCAR256,IVF16384_HNSW32,SQ8"),  # an HNSW quantizer from 2^14 lists
        (10_000_000, "2G", "PCAR256,IVF16384_HNSW32,SQ4"),
        (10_000_000, "1G", "PCAR256,IVF16384_HNSW32,PQ64"),
        (10_000_000, "80G", "IVF16384_HNSW32,Flat"),
    ],
)
def test_auto_factory_by_size_and_budget(count, budget, expected):
    assert auto_factory(count, 1536, parse_memory(budget)) == expected


def test_auto_factory_refuses_an_impossible_budget():
    with pytest.raises(IndexConfigError, match="no PQ code size fits"):
        auto_factory(500_000, 1536, parse_memory("5M"))


def test_nlist_rule():
    assert nlist_for(1_000_000) == 4096 and nlist_for(10_000) == 512 and nlist_for(1) == 4


def test_inverted_lists_come_from_spherical_k_means():
    vectors = clustered(20_000, dim=256)
    index = train_index("IVF64,Flat", vectors).index
    ivf = faiss.extract_index_ivf(index)
    centroids = ivf.quantizer.reconstruct_n(0, ivf.nlist)
    np.testing.assert_allclose(np.linalg.norm(centroids, axis=1), 1.0, atol=1e-5)  # on the unit sphere
    index.add(vectors)
    assert ivf.invlists.imbalance_factor() < 1.5


def test_training_sample_is_256_per_list_at_most_the_gallery_or_as_asked():
    vectors = clustered(20_000, dim=32)
    assert train_index("IVF64,Flat", vectors).sample_size == 256 * 64
    assert train_index("IVF16,Flat", vectors).sample_size == 10_000  # at least 10k
    assert train_index("IVF64,Flat", vectors[:5000]).sample_size == 5000  # all of a small gallery
    assert train_index("IVF64,Flat", vectors, sample_size=3000).sample_size == 3000
    assert train_index("Flat", vectors).sample_size == 0  # nothing to train


def test_small_neighbourhoods_need_the_larger_training_sample():
    """Clusters of ~20 vectors: with 39 per list (2.5 members of each cluster) k-means splits clusters
    between lists, with 256 per list (here: the whole gallery) each stays in one list."""
    vectors = clustered(10_000, dim=128)
    sample = RecallSample.draw(vectors)

    def recall_at_nprobe_1(sample_size: int | None) -> float:
        index = train_index("IVF64,Flat", vectors, sample_size=sample_size).index
        index.add(vectors)
        return measure_recall(index, sample, {"nprobe": 1}).at_10

    default, minimal = recall_at_nprobe_1(None), recall_at_nprobe_1(39 * 64)  # FAISS's warning floor
    assert default >= 0.95 and default - minimal >= 0.05


def test_search_parameters_are_per_call_and_checked():
    vectors = clustered(3000)
    ivf = train_index("IVF16,Flat", vectors).index
    ivf.add(vectors)
    with pytest.raises(IndexConfigError, match="efSearch"):
        search_parameters(ivf, {"efSearch": 16})
    with pytest.raises(IndexConfigError, match="positive integer"):
        search_parameters(ivf, {"nprobe": 0})
    assert search_parameters(ivf, {"nprobe": 999}).nprobe == 16  # capped at nlist
    assert faiss.extract_index_ivf(ivf).nprobe == 1  # the shared index is never changed


def test_pq_codes_are_not_trained_for_polysemous_search():
    """Search never filters by Hamming distance; that training tripled a PQ index's training time."""
    for factory in ("IVF16,PQ8", "PCAR32,IVF16,PQ8", "PQ8"):
        index = new_index(factory, 64)
        coded = faiss.extract_index_ivf(index) if "IVF" in factory else index
        assert not faiss.downcast_index(coded).do_polysemous_training, factory


def test_an_hnsw_coarse_quantizer_searches_as_wide_as_nprobe():
    """Every list probed through an HNSW quantizer finds what exact search finds."""
    vectors = clustered(6000, dim=32)
    index = train_index("IVF256_HNSW8,Flat", vectors).index
    index.add(vectors)
    queries = clustered(50, dim=32, seed=9)
    exact = faiss.IndexFlatL2(32)
    exact.add(vectors)
    _, every = index.search(queries, 10, params=search_parameters(index, {"nprobe": 256}))
    np.testing.assert_array_equal(every, exact.search(queries, 10)[1])


def test_tuning_reaches_the_recall_target():
    vectors = clustered(4000)
    for factory, key in (("IVF32,Flat", "nprobe"), ("HNSW16,Flat", "efSearch")):
        trained = train_index(factory, vectors).index
        trained.add(vectors)
        params, recall = tune_search_params(trained, RecallSample.draw(vectors), target=0.95)
        assert set(params) == {key} and recall.at_10 >= 0.95
        again = measure_recall(trained, RecallSample.draw(vectors), params)
        assert again.at_10 == pytest.approx(recall.at_10)


def test_tuning_a_compressed_index_deepens_the_re_rank_where_probes_cannot_help(tmp_path):
    vectors = clustered(12_000, dim=32)
    coarse = train_index("IVF8,PQ2", vectors).index  # 2-byte codes: they order the gallery only roughly
    coarse.add(vectors)
    writer = VectorWriter(tmp_path / "store.npy", len(vectors), 32)
    writer.append(vectors)
    writer.close()
    store, sample = VectorStore(tmp_path / "store.npy"), RecallSample.draw(vectors)
    params, recall = tune_search_params(coarse, sample, target=0.95, store=store)
    assert params["rerank"] > RERANK_DEPTHS[0] and recall.at_10 >= 0.95
    shallow = measure_recall(coarse, sample, {"nprobe": 8, "rerank": RERANK_DEPTHS[0]}, store)
    assert shallow.at_10 < 0.95  # every list probed, the first depth still falls short
    assert measure_recall(coarse, sample, params, store).at_10 == pytest.approx(recall.at_10)


def test_tuning_stops_deepening_once_a_depth_is_slower_than_the_quickest_pair(monkeypatch):
    """A fake index whose recall and search time follow the probes and the depth: the tuner keeps the
    quickest reaching pair and tries no depth beyond the first whose fewest probes were already slower."""
    import index.faiss_index as faiss_index

    index = faiss.index_factory(16, "IVF64,Flat")
    clock, tried = [0.0], []

    def fake_recall(_index, _sample, params, _store=None):
        nprobe, depth = params["nprobe"], params["rerank"]
        tried.append((nprobe, depth))
        clock[0] += nprobe * 1.0 + depth * 0.1  # probes cost more than re-ranked rows, until deep lists
        return Recall(at_1=0.0, at_10=0.99 if nprobe * depth >= 32 * 8 else 0.5, queries=1, method="fake")

    monkeypatch.setattr(faiss_index, "measure_recall", fake_recall)
    monkeypatch.setattr(faiss_index.time, "perf_counter", lambda: clock[0])
    params, recall = tune_search_params(index, None, target=0.99, store=object())
    # depth 32 reaches at nprobe 8 (11.2 s), 64 at 4 (10.4 s, the quickest), 128 at 2 after its first
    # attempt (1 probe: 13.8 s) was already slower than 10.4 s, so 256 and deeper are never tried.
    assert params == {"nprobe": 4, "rerank": 64} and recall.at_10 == 0.99
    assert {depth for _, depth in tried} == {32, 64, 128}


@pytest.mark.parametrize("factory", ["Flat", "IVF16,Flat", "HNSW16,Flat", "IVF16,PQ8"])
def test_selector_restricts_every_index_type(factory):
    vectors = clustered(2000)
    index = train_index(factory, vectors).index
    index.add(vectors)
    allowed = np.arange(100, 2000, 7, dtype=np.int64)
    params = {"nprobe": 16} if "IVF" in factory else {"efSearch": 256} if "HNSW" in factory else {}
    selector = faiss.IDSelectorBatch(allowed)
    _, ids = index.search(vectors[:20], 5, params=search_parameters(index, params, selector))
    found = ids[ids >= 0]
    assert len(found) > 0 and np.isin(found, allowed).all()


def test_concurrent_searches_with_different_parameters():
    vectors = clustered(5000)
    index = train_index("IVF64,Flat", vectors).index
    index.add(vectors)
    queries = vectors[:200]

    def run(nprobe: int) -> np.ndarray:
        return index.search(queries, 10, params=search_parameters(index, {"nprobe": nprobe}))[1]

    sequential = {n: run(n) for n in (1, 4, 64)}
    with ThreadPoolExecutor(6) as pool:
        parallel = list(pool.map(run, [1, 4, 64] * 4))
    for n, ids in zip([1, 4, 64] * 4, parallel, strict=True):
        assert np.array_equal(ids, sequential[n])
    assert not np.array_equal(sequential[1], sequential[64])  # the parameter really differed
