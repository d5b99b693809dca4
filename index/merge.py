"""`asa-index merge`: indexes built separately (same checkpoint, same factory, same trained quantizer)
combined into one; ids are renumbered shard after shard, so they stay unique and equal the SQLite rows.

Stored local features (`index.local_features`) are carried: a set every shard has, made with the same
settings, is joined in shard order; any other set is left out of the merged index (`dropped_feature_sets`
says which; run `asa-features` on the merged index)."""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import faiss
from pydantic import ValidationError

from index.errors import IndexFormatError
from index.gallery import GalleryIndex
from index.local_features import FeatureSet, store_chunk, write_feature_set
from index.publish import check_replaceable, staged_directory, write_index
from index.store import SQLITE_FILE, TRAINED_FILE, Manifest, write_gallery
from index.vectors import STORE_DTYPE, VECTORS_FILE, VectorWriter
from index.vlad import store_gallery_vlads
from model.config import ModelConfig

# Manifest fields that must agree for shards to be one index.
MUST_MATCH = (
    "view",
    "checkpoint_sha256",
    "model",
    "flip",
    "dim",
    "metric",
    "factory",
    "trained_sha256",
    "vector_store",
)


def check_compatible(shards: list[GalleryIndex]) -> None:
    first = shards[0]
    for shard in shards[1:]:
        for field in MUST_MATCH:
            a, b = (
                _comparable(first.manifest, first.path, field),
                _comparable(shard.manifest, shard.path, field),
            )
            if a != b:
                raise IndexFormatError(
                    f"cannot merge {shard.path} into {first.path}: "
                    f"{field} differs ({_short(a)} vs {_short(b)})"
                )


def _comparable(manifest: Manifest, manifest_path: Path, field: str) -> object:
    """A manifest field as compared; the model config through ModelConfig, so that a shard written before
    a config field existed (e.g. the input normalisation) reads its default, as its checkpoint does."""
    value = getattr(manifest, field)
    if field != "model":
        return value
    try:
        return ModelConfig.model_validate(value)
    except ValidationError as exc:
        raise IndexFormatError(f"{manifest_path}: model config not readable by this version: {exc}") from None


def _short(value: object) -> str:
    text = str(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _append(target: faiss.Index, shard: faiss.Index) -> None:
    """Append a shard's vectors with ids continuing after the target's."""
    try:
        target.merge_from(shard, target.ntotal)
    except RuntimeError:  # e.g. HNSW: no merge_from; its flat storage reconstructs exactly
        target.add(shard.reconstruct_n(0, shard.ntotal))


def common_feature_sets(shards: list[GalleryIndex]) -> list[str]:
    """The feature sets every shard has with the same settings (what a merge carries)."""
    first = shards[0].manifest.local_features
    return [
        e.name
        for e in first
        if all(
            any(o.name == e.name and o.settings == e.settings for o in s.manifest.local_features)
            for s in shards[1:]
        )
    ]


def dropped_feature_sets(shards: list[GalleryIndex]) -> list[str]:
    kept = set(common_feature_sets(shards))
    return sorted({e.name for s in shards for e in s.manifest.local_features} - kept)


def _join_feature_sets(shards: list[GalleryIndex], staging: Path) -> list[FeatureSet]:
    """The common sets joined; their VLADs recomputed with one codebook fitted on the whole (the shards'
    codebooks differ)."""
    joined = []
    for name in common_feature_sets(shards):
        stores = [s.local_features[name] for s in shards]
        entry = write_feature_set(staging, name, stores[0].entry.settings, [store_chunk(s) for s in stores])
        joined.append(
            store_gallery_vlads(staging, entry) if all(s.vlad is not None for s in stores) else entry
        )
    return joined


def _join_vector_stores(shards: list[GalleryIndex], path: Path) -> None:
    """The shards' vector stores one after the other (their ids are renumbered the same way)."""
    writer = VectorWriter(path, sum(len(s) for s in shards), shards[0].dim)
    for shard in shards:
        for _, rows in shard.store.chunks():
            writer.append(rows.astype(STORE_DTYPE))
    writer.close()


def merge_indexes(out: str | Path, shard_paths: list[str | Path]) -> Manifest:
    if len(shard_paths) < 2:
        raise IndexFormatError("merge needs at least two index directories")
    started = time.perf_counter()
    out = Path(out).resolve()
    check_replaceable(out)
    shards = [GalleryIndex.open(p, mmap=False) for p in shard_paths]  # merge_from empties a shard
    try:
        check_compatible(shards)
        for name in dropped_feature_sets(shards):
            warnings.warn(
                f"{name} features are not in every shard with the same settings: left out of the merged "
                "index (run asa-features on it)",
                stacklevel=2,
            )
        merged = faiss.clone_index(shards[0].index)
        for shard in shards[1:]:
            _append(merged, shard.index)
        first = shards[0].manifest
        manifest = first.model_copy(
            update={
                "count": int(merged.ntotal),
                "recall": None,  # not re-measured: the shards' vectors are not all recoverable (PQ)
                "sources": [f"merged:{s.path}" for s in shards],
            }
        )
        trained_file = shards[0].path / TRAINED_FILE  # the shards share it: check_compatible
        trained = trained_file.read_bytes() if trained_file.is_file() else None
        with staged_directory(out) as staging:
            write_gallery(staging / SQLITE_FILE, (r for s in shards for r in s.table.all_records()))
            if first.vector_store:
                _join_vector_stores(shards, staging / VECTORS_FILE)
            manifest = manifest.model_copy(update={"local_features": _join_feature_sets(shards, staging)})
            return write_index(staging, merged, manifest, started, trained)
    finally:
        for shard in shards:
            shard.close()
