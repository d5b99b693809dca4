"""Assembling a build's index on rank 0: FAISS trained (or a trained quantizer reused), filled, tuned and
measured, then published with the gallery table and the manifest."""

from __future__ import annotations

import hashlib

import faiss
import numpy as np

from index.build.options import BuildOptions
from index.build.plan import BuildRun
from index.faiss_index import RecallSample, measure_recall, train_index, tune_search_params
from index.publish import publish_index
from index.records import GalleryRecord
from index.store import TRAINED_FILE, Manifest, read_manifest


def assemble_index(run: BuildRun, records: list[GalleryRecord], vectors: np.ndarray) -> Manifest:
    """Train (if needed), fill, measure and write the index into a temporary sibling, then publish it."""
    options, describer = run.options, run.describer
    index, trained, train_vectors = _filled_index(vectors, options)
    params, recall = tune_search_params(index, vectors)
    if recall is None and options.factory != "Flat":
        recall = measure_recall(index, RecallSample.draw(vectors), params)
    manifest = Manifest(
        view=options.view,
        checkpoint_sha256=describer.checkpoint_sha256,
        model=describer.config.model_dump(mode="json"),
        flip=describer.flip,
        dim=int(vectors.shape[1]),
        factory=options.factory,
        search_params=params,
        count=len(records),
        trained_sha256=hashlib.sha256(trained).hexdigest() if trained is not None else None,
        train_vectors=train_vectors,
        recall=recall,
        built_at="",  # stamped by write_manifest
        build_seconds=0.0,
        sources=run.sources,
    )
    return publish_index(run.out, index, records, manifest, run.started, trained)


def _filled_index(vectors: np.ndarray, options: BuildOptions) -> tuple[faiss.Index, bytes | None, int | None]:
    """The index holding `vectors`, for trained types the serialized trained (empty) index, and the number
    of vectors that index was trained on."""
    if options.trained_from is not None:
        trained = faiss.read_index(str(options.trained_from / TRAINED_FILE))
        train_vectors = read_manifest(options.trained_from).train_vectors
    else:
        result = train_index(options.factory, vectors, sample_size=options.train_size)
        trained, train_vectors = result.index, result.sample_size or None
    needs_training = train_vectors is not None or options.trained_from is not None
    trained_bytes = faiss.serialize_index(trained) if needs_training else None
    index = faiss.deserialize_index(trained_bytes) if trained_bytes is not None else trained
    index.add(np.ascontiguousarray(vectors, dtype=np.float32))
    return index, trained_bytes.tobytes() if trained_bytes is not None else None, train_vectors
