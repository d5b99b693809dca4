"""Assembling a build's index on rank 0, streamed: FAISS trained on a sample (or a trained quantizer reused),
filled a partition at a time, the compressed types' vector store written alongside, then tuned, measured and
published with the gallery table and the manifest. Memory grows with the training sample and one partition,
never with the gallery: the partitions are read twice (sample, then fill), each a partition at a time."""

from __future__ import annotations

import hashlib
import os
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import faiss
import numpy as np

from index.build.embedding import PartitionFiles
from index.build.plan import BuildRun
from index.build.spool import copy_kept
from index.errors import SourceError
from index.faiss_index import (
    RECALL_DEPTH,
    RecallSample,
    keeps_exact_vectors,
    measure_recall,
    new_index,
    recall_positions,
    train_index,
    training_size,
    tune_search_params,
)
from index.publish import staged_directory, write_index
from index.store import SQLITE_FILE, TRAINED_FILE, Manifest, read_manifest
from index.vectors import STORE_DTYPE, VECTORS_FILE, ExactNeighbours, VectorStore, VectorWriter


@dataclass(frozen=True)
class TrainedIndex:
    index: faiss.Index  # trained, empty: what is filled
    serialized: bytes | None  # the trained empty index as published (trained types only)
    train_vectors: int | None  # vectors it was trained on


def assemble_index(run: BuildRun) -> Manifest:
    """Train (if needed), fill, measure and write the index into a temporary sibling, then publish it."""
    files = PartitionFiles(run)
    ok = files.ok()
    kept = _report_unreadable(run, ok)
    measured = run.options.factory != "Flat"
    recall_at = recall_positions(kept) if measured else np.zeros(0, np.int64)
    trained, recall_queries = _trained(run, files, kept, recall_at)
    index = trained.index
    with staged_directory(run.out) as staging:
        _write_gallery(run, ok, kept, staging / SQLITE_FILE)
        neighbours = ExactNeighbours(recall_queries, RECALL_DEPTH)
        store = _fill(run, files, kept, index, staging, neighbours)
        params, recall = {}, None
        if measured:
            sample = RecallSample(recall_at, recall_queries, neighbours.ids)
            params, recall = tune_search_params(index, sample, store=store)
            recall = recall or measure_recall(index, sample, params, store)
        if store is not None:
            store.close()
        manifest = Manifest(
            view=run.options.view,
            checkpoint_sha256=run.describer.checkpoint_sha256,
            model=run.describer.config.model_dump(mode="json"),
            flip=run.describer.flip,
            dim=run.describer.dim,
            factory=run.options.factory,
            search_params=params,
            count=kept,
            trained_sha256=hashlib.sha256(trained.serialized).hexdigest() if trained.serialized else None,
            train_vectors=trained.train_vectors,
            recall=recall,
            vector_store=store is not None,
            built_at="",  # stamped by write_manifest
            build_seconds=0.0,
            sources=run.sources,
        )
        return write_index(staging, index, manifest, run.started, trained.serialized)


def _report_unreadable(run: BuildRun, ok: np.ndarray) -> int:
    """The number of readable items; the others are reported and left out."""
    skipped = np.flatnonzero(~ok)
    if len(skipped):
        examples = [r.path for r in run.records.records(skipped[:3])]
        print(f"asa-index: {len(skipped)} unreadable item(s) left out, e.g. {examples}", file=sys.stderr)
    if len(skipped) == len(ok):
        raise SourceError(f"none of the {len(ok)} gallery items could be read")
    return int(ok.sum())


def _trained(
    run: BuildRun, files: PartitionFiles, kept: int, recall_at: np.ndarray
) -> tuple[TrainedIndex, np.ndarray]:
    """The trained empty index and the recall queries' descriptors, drawn in one pass over the partitions.
    A quantizer trained by an earlier, interrupted run of the same plan is reused from the work folder."""
    options = run.options
    train_at, saved = np.zeros(0, np.int64), None
    if options.trained_from is not None:
        index = faiss.read_index(str(options.trained_from / TRAINED_FILE))
        train_vectors = read_manifest(options.trained_from).train_vectors
    else:
        index = new_index(options.factory, run.describer.dim)
        train_at = _training_positions(index, kept, options.train_size)
        train_vectors = len(train_at) or None
        saved = run.work / f"trained-{options.factory.replace(',', '_')}-{len(train_at)}-of-{kept}.faiss"
        if saved.is_file():
            index, train_at = faiss.read_index(str(saved)), np.zeros(0, np.int64)
    train_rows, recall_queries = _gather(run, files, kept, [train_at, recall_at])
    if len(train_at):
        index = train_index(options.factory, train_rows).index
        faiss.write_index(index, str(saved.with_suffix(".tmp")))
        saved.with_suffix(".tmp").replace(saved)  # complete or absent, as a partition
    del train_rows
    if train_vectors is None and options.trained_from is None:
        return TrainedIndex(index, None, None), recall_queries
    serialized = faiss.serialize_index(index)
    trained = TrainedIndex(faiss.deserialize_index(serialized), serialized.tobytes(), train_vectors)
    return trained, recall_queries


def _training_positions(index: faiss.Index, kept: int, train_size: int | None) -> np.ndarray:
    """Kept ids of the training sample (seeded, sorted); none for types that need no training."""
    if index.is_trained:
        return np.zeros(0, np.int64)
    need = min(kept, train_size or training_size(index))
    return np.sort(np.random.default_rng(0).choice(kept, need, replace=False))


def _gather(run: BuildRun, files: PartitionFiles, kept: int, wanted: list[np.ndarray]) -> list[np.ndarray]:
    """float32 rows at each sorted array of kept ids, read a partition at a time."""
    dim = run.describer.dim
    out = [np.empty((len(ids), dim), np.float32) for ids in wanted]
    if not any(len(ids) for ids in wanted):
        return out
    for first, rows in _progress(run, files.kept(), kept, "sample"):
        for ids, rows_out in zip(wanted, out, strict=True):
            lo, hi = np.searchsorted(ids, [first, first + len(rows)])
            rows_out[lo:hi] = rows[ids[lo:hi] - first]
    return out


def _fill(
    run: BuildRun,
    files: PartitionFiles,
    kept: int,
    index: faiss.Index,
    staging: Path,
    neighbours: ExactNeighbours,
) -> VectorStore | None:
    """Add every kept descriptor to `index` and to the recall queries' exact neighbours; for a compressed
    type, write the vector store too and return it opened."""
    writer = (
        None
        if keeps_exact_vectors(run.options.factory)
        else VectorWriter(staging / VECTORS_FILE, kept, run.describer.dim)
    )
    for first, rows in _progress(run, files.kept(), kept, "index"):
        index.add(rows)
        if len(neighbours.queries):
            neighbours.add(first, rows)
        if writer is not None:
            writer.append(rows.astype(STORE_DTYPE))
    if writer is None:
        return None
    writer.close()
    return VectorStore(staging / VECTORS_FILE)


def _write_gallery(run: BuildRun, ok: np.ndarray, kept: int, path: Path) -> None:
    """The spooled records become the gallery table when all are readable (moved: every run spools
    afresh); else the readable ones are copied, renumbered."""
    if kept == len(ok):
        run.records.close()
        os.replace(run.records.path, path)
    else:
        copy_kept(run.records, ok, path)


def _progress(
    run: BuildRun, chunks: Iterable[tuple[int, np.ndarray]], total: int, stage: str
) -> Iterator[tuple[int, np.ndarray]]:
    from tqdm import tqdm

    with tqdm(
        total=total, unit="vec", desc=stage, disable=not run.progress, file=sys.stderr, dynamic_ncols=True
    ) as bar:
        for first, rows in chunks:
            yield first, rows
            bar.update(len(rows))
