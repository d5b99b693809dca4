"""FAISS index construction: factory strings, the `--auto` choice, training, recall and search parameters.

Vectors are unit-norm descriptors and the metric is L2 (FAISS returns squared L2 = 2 - 2 cos). Search
parameters (nprobe, efSearch) are never set on the shared index: they travel with each search call as
`SearchParameters*` objects, together with an optional `IDSelector`, so concurrent searches cannot interfere.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass

import faiss
import numpy as np

from index.errors import IndexConfigError
from index.store import Recall
from index.vectors import VectorStore, exact_neighbours

RECALL_QUERIES = 500  # gallery items used as queries to measure an approximate index against exact search
RECALL_DEPTH = 11  # exact neighbours kept per recall query: its own entry and ten others
# recall@10 the build tunes nprobe / efSearch to reach, on gallery items as queries (their own entry left
# out): such queries sit on the gallery's points, real ones between them. At 1M generated look-alikes
# (bench_scale) 0.972 on items was 0.922 on fresh queries, 0.990 on items 0.973.
RECALL_TARGET = 0.99
TRAIN_PER_LIST = 256  # FAISS's own k-means cap (max_points_per_centroid): it subsamples anything beyond
MIN_TRAIN = 10_000  # for PQ / SQ code books and tiny IVF
HNSW_DEFAULT_EF = 64
HNSW_QUANTIZER_FROM = 2**14  # inverted lists from which the coarse quantizer is an HNSW graph
REDUCED_DIM = 256  # PCA output of the compressed indexes
MAX_PQ_BYTES = 64  # code size of the compressed indexes: re-ranking makes larger codes buy little
MAX_TRAIN_BYTES = 4 * 2**30  # a training sample larger than this is cut (float32 in memory during a build)
RERANK_DEPTHS = (32, 64, 128, 256, 512, 1024)  # candidates a compressed index's search may re-rank exactly
IVF_NPROBES = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)
HNSW_EFS = (16, 32, 64, 128, 256, 512, 1024)


def parse_memory(text: str) -> int:
    """'4G', '512M', '1.5g', '1000000' -> bytes."""
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([kKmMgGtT]?)[bB]?\s*", text)
    if not match:
        raise IndexConfigError(f"memory budget {text!r}: expected a number with an optional K/M/G/T suffix")
    scale = {"": 1, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40}[match.group(2).lower()]
    return int(float(match.group(1)) * scale)


def nlist_for(count: int) -> int:
    """Inverted lists for N vectors: 4·sqrt(N) (the low end of FAISS's 4√N..16√N), a power of two."""
    return max(1, 2 ** round(math.log2(4 * math.sqrt(max(count, 1)))))


def bytes_per_vector(factory: str, dim: int) -> float:
    """Rough resident bytes per vector of a factory string (for `--auto`); ids in IVF lists are 8 bytes."""
    if factory == "Flat":
        return 4 * dim
    if factory.startswith("HNSW"):
        m = int(re.match(r"HNSW(\d+)", factory).group(1))
        return 4 * dim + 2 * m * 4 * 1.05  # level-0 links dominate
    if "PQ" in factory:
        m = int(re.search(r"PQ(\d+)", factory).group(1))
        return m + 8
    coded = re.match(r"PCAR?(\d+),", factory)
    coded_dim = int(coded.group(1)) if coded else dim  # a PCA's output is what the codes hold
    sq = re.search(r"SQ(\d+)", factory)
    if sq:
        return coded_dim * int(sq.group(1)) / 8 + 8
    return 4 * coded_dim + 8  # IVF...,Flat


def pq_subquantizers(dim: int, bytes_available: float, largest: int = 192) -> int:
    """The largest PQ M (bytes per code, at most `largest`) that divides dim and fits in bytes_available."""
    for m in (192, 128, 96, 64, 48, 32, 24, 16, 12, 8):
        if m <= largest and dim % m == 0 and m + 8 <= bytes_available:
            return m
    raise IndexConfigError(f"no PQ code size fits {bytes_available:.1f} bytes per vector for dimension {dim}")


def ivf_lists(count: int) -> str:
    """The IVF part for N vectors: 4·sqrt(N) lists, found through an HNSW32 graph from 2^14 lists on (a
    flat quantizer there costs more per query, and per added vector, than the lists it selects)."""
    nlist = nlist_for(count)
    return f"IVF{nlist}_HNSW32" if nlist >= HNSW_QUANTIZER_FROM else f"IVF{nlist}"


def auto_factory(count: int, dim: int, memory_budget: int) -> str:
    """Index type by gallery size and memory budget, after FAISS's guidelines (notes §6).

    Up to 1e5 vectors: exact Flat. Beyond, IVF(4√N) with Flat lists while the full vectors fit the budget
    (bench_search measured IVF faster than HNSW32 at equal recall at 100k and 1M, and HNSW32 at 1M short
    of recall@10 0.95 at any efSearch). When they do not fit: a PCA rotation to 256 dimensions and IVF with
    the finest codes that fit, re-ranked exactly from the float16 vector store on disk (`index.vectors`):
    8-bit, then 4-bit scalar codes of the projection, else PQ codes of at most 64 bytes. The codes only have
    to bring the true neighbours into the re-ranked candidates, but a denser gallery crowds more items
    into a code's error: at 1M generated look-alikes (`bench/scale_ordering.py`) the exact top 10 were all
    among the first 32 by 8-bit codes and the first 128 by 4-bit ones, but 8% of them lay beyond the first
    128 by PQ64. k-means on 256-d projections trains six times faster than on 1536-d (bench_scale).
    """
    per_vector = memory_budget / max(count, 1)

    def fits(factory: str) -> bool:
        return bytes_per_vector(factory, dim) <= per_vector

    if count <= 100_000 and fits("Flat"):
        return "Flat"
    lists = ivf_lists(count)
    if fits(f"{lists},Flat"):
        return f"{lists},Flat"
    reduced = min(dim, REDUCED_DIM)
    rotation = f"PCAR{reduced}," if reduced < dim else ""
    for bits in (8, 4):
        if fits(f"{rotation}{lists},SQ{bits}"):
            return f"{rotation}{lists},SQ{bits}"
    m = pq_subquantizers(reduced, per_vector, largest=MAX_PQ_BYTES)
    return f"{rotation}{lists},PQ{m}"


_EXACT_FACTORY = re.compile(r"(IDMap2?,)?((IVF\d+(_HNSW\d+)?|HNSW\d+)(,Flat)?|Flat)")


def keeps_exact_vectors(factory: str) -> bool:
    """Whether the index stores the vectors as given (Flat, IVF-Flat, HNSW-Flat); other types (PQ, SQ, a
    transform) keep lossy codes and get the float16 vector store to re-rank and reconstruct from."""
    return _EXACT_FACTORY.fullmatch(factory.replace(" ", "")) is not None


def new_index(factory: str, dim: int) -> faiss.Index:
    """An empty L2 index of `factory`; IVF types get spherical k-means for their inverted lists."""
    try:
        index = faiss.index_factory(dim, factory, faiss.METRIC_L2)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[-1] if str(exc).strip() else "invalid"
        raise IndexConfigError(f"FAISS cannot build index {factory!r}: {first}") from exc
    ivf = _ivf(index)
    if ivf is not None:
        # Descriptors are unit vectors; plain k-means leaves centroids of unequal norm, and the short ones
        # (averages of many near-orthogonal descriptors) take most assignments. At 1M x 1536-d (bench_search)
        # lists were 16x imbalanced and nprobe 16 scanned 7.4% of the gallery; spherical: 1.0x and 0.4%.
        ivf.cp.spherical = True
    coded = faiss.downcast_index(ivf if ivf is not None else index)
    if hasattr(coded, "do_polysemous_training"):
        # PQ codes are trained for polysemous (Hamming) filtering by default, which search never uses
        # here: PCAR64,IVF32,PQ16 on 3000 vectors trained in 21 s with it, 5 s without.
        coded.do_polysemous_training = False
    return index


def training_size(index: faiss.Index) -> int:
    """Vectors to train on: 256 per inverted list (at least 10k), or 10k for other trained types.

    FAISS asks for 30..256 per list, "more is better"; the top of that range matters when the gallery's
    neighbourhoods are small. Clusters of 20 descriptors at 100k x 1536-d (bench_search data) reach recall@10
    0.83 at nprobe 1 trained on 16k vectors, 0.98 on 40k and 1.00 on all 100k: a cluster with few training
    members is split between lists by k-means. The sample is cut at MAX_TRAIN_BYTES (699k vectors at
    1536-d: 43 per list at 10M vectors), which the build makes up for by tuning nprobe higher.
    """
    ivf = _ivf(index)
    wanted = ivf_training_size(ivf.nlist) if ivf is not None else MIN_TRAIN
    return min(wanted, max(MIN_TRAIN, MAX_TRAIN_BYTES // (4 * index.d)))


def ivf_training_size(nlist: int) -> int:
    return max(MIN_TRAIN, TRAIN_PER_LIST * nlist)


def check_sample_size(index: faiss.Index, sample_size: int | None) -> None:
    """A requested training sample must hold at least one vector per inverted list."""
    ivf = _ivf(index)
    if sample_size is not None and ivf is not None and sample_size < ivf.nlist:
        raise IndexConfigError(
            f"a training sample of {sample_size} vectors cannot train {ivf.nlist} inverted lists; "
            f"give --train-size >= {ivf.nlist} ({ivf_training_size(ivf.nlist)} by default)"
        )


def _ivf(index: faiss.Index) -> faiss.IndexIVF | None:
    try:
        return faiss.extract_index_ivf(index)
    except RuntimeError:
        return None


def _hnsw(index: faiss.Index) -> faiss.IndexHNSW | None:
    downcast = faiss.downcast_index(index)
    return downcast if isinstance(downcast, faiss.IndexHNSW) else None


def default_search_params(index: faiss.Index) -> dict[str, int]:
    if _ivf(index) is not None:
        return {"nprobe": 16}
    if _hnsw(index) is not None:
        return {"efSearch": HNSW_DEFAULT_EF}
    return {}


def search_parameters(
    index: faiss.Index, params: dict[str, int], selector: faiss.IDSelector | None = None
) -> faiss.SearchParameters:
    """A per-call parameter object for this index type; unknown keys are an IndexConfigError."""
    allowed = set(default_search_params(index))
    unknown = set(params) - allowed
    if unknown:
        raise IndexConfigError(
            f"search parameter(s) {sorted(unknown)} do not apply to this index (it takes {sorted(allowed)})"
        )
    for key, value in params.items():
        if not isinstance(value, int) or value < 1:
            raise IndexConfigError(f"search parameter {key} must be a positive integer, got {value!r}")
    if "nprobe" in params:
        ivf = _ivf(index)
        out = faiss.SearchParametersIVF(nprobe=min(params["nprobe"], ivf.nlist))
        quantizer = faiss.downcast_index(ivf.quantizer)
        if isinstance(quantizer, faiss.IndexHNSW):
            # An HNSW coarse quantizer finds the nprobe nearest lists only if its own search is that wide:
            # at its default efSearch (16) nprobe 1024 probed the lists of a 16-wide search, and the 10M
            # index's recall@10 stayed at 0.92 from nprobe 1024 to 16384.
            width = faiss.SearchParametersHNSW(efSearch=max(out.nprobe, quantizer.hnsw.efSearch))
            out.quantizer_params = width
            out.referenced_quantizer_params = width  # FAISS holds a bare pointer: keep it alive with `out`
    elif "efSearch" in params:
        out = faiss.SearchParametersHNSW(efSearch=params["efSearch"])
    else:
        out = faiss.SearchParameters()
    if selector is not None:
        out.sel = selector
    return out


def widest_search_params(index: faiss.Index, k: int) -> dict[str, int]:
    """Search parameters that visit (nearly) everything: for selector searches over a few allowed ids."""
    if _ivf(index) is not None:
        return {"nprobe": _ivf(index).nlist}
    if _hnsw(index) is not None:
        return {"efSearch": max(1024, 4 * k)}
    return {}


def enable_reconstruction(index: faiss.Index) -> None:
    """IVF indexes need a direct map (8 bytes per vector) to give back stored vectors by id."""
    ivf = _ivf(index)
    if ivf is not None:
        ivf.make_direct_map()


@dataclass(frozen=True)
class Trained:
    index: faiss.Index  # trained, empty
    sample_size: int


def train_index(factory: str, vectors: np.ndarray, seed: int = 0, sample_size: int | None = None) -> Trained:
    """An empty index of `factory`, trained on a seeded sample of `vectors` when the type needs training.

    `sample_size` overrides `training_size` (fewer vectors train faster; k-means time is linear in them).
    """
    index = new_index(factory, vectors.shape[1])
    if index.is_trained:
        return Trained(index, 0)
    check_sample_size(index, sample_size)
    need = sample_size or training_size(index)
    rng = np.random.default_rng(seed)
    sample = (
        vectors if len(vectors) <= need else vectors[np.sort(rng.choice(len(vectors), need, replace=False))]
    )
    ivf = _ivf(index)
    if ivf is not None and len(sample) < ivf.nlist:
        raise IndexConfigError(
            f"{factory}: {ivf.nlist} inverted lists need at least that many vectors, the gallery has "
            f"{len(vectors)}; use fewer lists or Flat"
        )
    try:
        index.train(np.ascontiguousarray(sample, dtype=np.float32))
    except RuntimeError as exc:  # e.g. PQ needs >= 256 training vectors per code book
        reason = str(exc).strip().splitlines()[-1] if str(exc).strip() else "training failed"
        raise IndexConfigError(
            f"{factory}: cannot train on {len(sample)} gallery vectors ({reason}); use Flat or fewer lists"
        ) from exc
    return Trained(index, len(sample))


def search_index(
    index: faiss.Index,
    queries: np.ndarray,
    k: int,
    params: dict[str, int],
    store: VectorStore | None = None,
    selector: faiss.IDSelector | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """FAISS search with per-call parameters; with a vector store and params["rerank"] = R, the index's
    top max(k, R) candidates re-ranked by exact distance (what a compressed index answers)."""
    depth = params.get("rerank", 0)
    if depth and store is None:
        raise IndexConfigError("search parameter rerank needs the index's vector store (compressed indexes)")
    if isinstance(depth, bool) or not isinstance(depth, int) or depth < 0:
        raise IndexConfigError(f"search parameter rerank must be a non-negative integer, got {depth!r}")
    call = search_parameters(index, {key: v for key, v in params.items() if key != "rerank"}, selector)
    if not depth:
        return index.search(queries, k, params=call)
    _, candidates = index.search(queries, min(max(k, depth), index.ntotal), params=call)
    return store.rerank(queries, candidates, k)


@dataclass(frozen=True)
class RecallSample:
    """Gallery items used as queries and their exact neighbours, computed once per build."""

    chosen: np.ndarray
    queries: np.ndarray
    truth: np.ndarray

    @classmethod
    def draw(cls, vectors: np.ndarray, queries: int = RECALL_QUERIES, seed: int = 0) -> RecallSample:
        """From vectors in memory (a streamed build uses `recall_positions` and `exact_neighbours`)."""
        chosen = recall_positions(len(vectors), queries, seed)
        q = np.ascontiguousarray(vectors[chosen], dtype=np.float32)
        rows = np.ascontiguousarray(vectors, dtype=np.float32)
        return cls(chosen, q, exact_neighbours([(0, rows)], q, min(RECALL_DEPTH, len(vectors))))


def recall_positions(count: int, queries: int = RECALL_QUERIES, seed: int = 0) -> np.ndarray:
    """The gallery positions used as recall queries (sorted, seeded)."""
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(count, min(queries, count), replace=False))


def measure_recall(
    index: faiss.Index, sample: RecallSample, params: dict[str, int], store: VectorStore | None = None
) -> Recall:
    """Recall@1 and @10 of `index` (with `params`, re-ranked from `store` if they say so) against exact
    search over the same vectors.

    Queries are gallery items chosen at random; each query's own entry is removed from both result lists,
    so the measure asks "are the nearest *other* items found", not the trivial self-match.
    """
    k = sample.truth.shape[1]
    _, found = search_index(index, sample.queries, k, params, store)
    hits1, hits10 = 0.0, 0.0
    for own, t, f in zip(sample.chosen, sample.truth, found, strict=True):
        t, f = [i for i in t if i != own][:10], [i for i in f if i != own and i >= 0][:10]
        if not t:
            continue
        hits1 += float(bool(f) and f[0] == t[0])
        hits10 += len(set(t) & set(f)) / len(t)
    n = len(sample.chosen)
    method = "gallery items as queries, self excluded" + (", re-ranked" if params.get("rerank") else "")
    return Recall(at_1=hits1 / n, at_10=hits10 / n, queries=n, method=method)


def tune_search_params(
    index: faiss.Index,
    sample: RecallSample,
    target: float = RECALL_TARGET,
    store: VectorStore | None = None,
) -> tuple[dict[str, int], Recall | None]:
    """The smallest nprobe / efSearch whose measured recall@10 reaches `target` (exact indexes: none).

    With a vector store, the re-rank depth is tuned too: for each depth of RERANK_DEPTHS the smallest
    nprobe that reaches the target, then the quickest of those pairs as measured on the sample (a denser
    gallery needs a deeper candidate list before it needs more probes, and each candidate is a read of the
    store). A deeper list at the same nprobe finds at least as much, so each depth only tries fewer probes
    than the last depth needed, and the deeper depths are left untried once a depth's quickest attempt
    (its fewest probes) took longer than the quickest pair found: a deeper list re-ranks more rows than
    that attempt did at no fewer probes. When no pair reaches the target: the deepest list at the most
    probes."""
    if _ivf(index) is not None:
        key, values = "nprobe", [v for v in IVF_NPROBES if v <= _ivf(index).nlist] or [1]
    elif _hnsw(index) is not None:
        key, values = "efSearch", list(HNSW_EFS)
    elif store is not None:
        params = {"rerank": RERANK_DEPTHS[0]}
        return params, measure_recall(index, sample, params, store)
    else:
        return {}, None
    depths = RERANK_DEPTHS if store is not None else (0,)
    reached: list[tuple[float, dict[str, int], Recall]] = []
    recall = None
    for depth in depths:
        extra = {"rerank": depth} if depth else {}
        quickest = math.inf  # of this depth's attempts
        for value in values:
            params = {key: value, **extra}
            started = time.perf_counter()
            recall = measure_recall(index, sample, params, store)
            took = time.perf_counter() - started
            quickest = min(quickest, took)
            if recall.at_10 >= target:
                reached.append((took, params, recall))
                values = values[: values.index(value)]  # deeper lists: only fewer probes are worth trying
                break
        if not values or (reached and quickest >= min(r[0] for r in reached)):
            break
    if reached:
        _, params, recall = min(reached, key=lambda r: r[0])
        return params, recall
    last = {key: values[-1] if values else 1, **({"rerank": depths[-1]} if depths[-1] else {})}
    return last, recall
