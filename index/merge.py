"""`asa-index merge`: indexes built separately (same checkpoint, same factory, same trained quantizer)
combined into one; ids are renumbered shard after shard, so they stay unique and equal the SQLite rows."""

from __future__ import annotations

import time
from pathlib import Path

import faiss
from pydantic import ValidationError

from index.errors import IndexFormatError
from index.gallery import GalleryIndex
from index.publish import check_replaceable, publish_index
from index.store import TRAINED_FILE, Manifest
from model.config import ModelConfig

# Manifest fields that must agree for shards to be one index.
MUST_MATCH = ("view", "checkpoint_sha256", "model", "flip", "dim", "metric", "factory", "trained_sha256")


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


def merge_indexes(out: str | Path, shard_paths: list[str | Path]) -> Manifest:
    if len(shard_paths) < 2:
        raise IndexFormatError("merge needs at least two index directories")
    started = time.perf_counter()
    out = Path(out).resolve()
    check_replaceable(out)
    shards = [GalleryIndex.open(p, mmap=False) for p in shard_paths]  # merge_from empties a shard
    try:
        check_compatible(shards)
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
        records = (r for s in shards for r in s.table.all_records())
        return publish_index(out, merged, records, manifest, started, trained)
    finally:
        for shard in shards:
            shard.close()
