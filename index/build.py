"""`asa-index build`: embed a gallery into a new index directory, resumably, on one or several processes.

The job is split into partitions of consecutive records. Each finished partition's descriptors are saved in
a work folder beside the output (keyed by a hash of the plan), so a re-run after an interruption embeds only
what is missing. Under torchrun each rank embeds the partitions p with p % world_size == rank; batches never
cross a partition, so a partition's descriptors do not depend on how many processes ran. Rank 0 then
assembles the index in a temporary sibling directory and swaps it in: readers see the old index or the
new one, never a half-written one.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import faiss
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from index.embed import Embedder
from index.faiss_index import (
    RecallSample,
    auto_factory,
    check_sample_size,
    measure_recall,
    new_index,
    train_index,
    tune_search_params,
)
from index.publish import check_replaceable, staged_directory
from index.records import GalleryRecord
from index.sources import DECODE_ERRORS, SourceError, Sources, load_item_image
from index.store import (
    FAISS_FILE,
    SQLITE_FILE,
    TRAINED_FILE,
    IndexFormatError,
    Manifest,
    read_manifest,
    write_gallery,
    write_manifest,
)
from model.runtime import Processes, start_processes

PARTITION_SIZE = 1024  # records per saved partition (a multiple of any sensible batch size)


@dataclass(frozen=True)
class BuildOptions:
    view: str  # "satellite" or "drone"
    factory: str = "Flat"  # a FAISS factory string, or "auto" (chosen by size and memory_budget)
    memory_budget: int = 4 * 2**30
    batch_size: int = 32
    workers: int = 2
    partition_size: int = PARTITION_SIZE
    trained_from: Path | None = None  # reuse this index's trained (empty) quantizer: shards that merge
    train_size: int | None = None  # training sample for IVF / PQ (None: faiss_index.training_size)


class ItemImages(Dataset):
    """(normalised image tensor, record position, ok). An unreadable item yields ok=False, not a crash."""

    def __init__(self, records: list[GalleryRecord], embedder_size: int) -> None:
        from model.transforms import to_normalized_tensor

        self.records, self.size, self._to_tensor = records, embedder_size, to_normalized_tensor

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, position: int) -> tuple[torch.Tensor, int, bool]:
        try:
            image = load_item_image(self.records[position], self.size)
            return self._to_tensor(image), position, True
        except DECODE_ERRORS as exc:  # corrupt file, unreadable window: reported, not indexed
            print(f"asa-index: skipping {self.records[position].path}: {exc}", file=sys.stderr)
            return torch.zeros(3, self.size, self.size), position, False


class PartitionBatches(Sampler[list[int]]):
    """Batches of record positions that never cross a partition boundary."""

    def __init__(self, partitions: list[int], count: int, partition_size: int, batch_size: int) -> None:
        self.partitions, self.count = partitions, count
        self.partition_size, self.batch_size = partition_size, batch_size

    def __iter__(self) -> Iterator[list[int]]:
        for p in self.partitions:
            start, stop = p * self.partition_size, min((p + 1) * self.partition_size, self.count)
            for i in range(start, stop, self.batch_size):
                yield list(range(i, min(i + self.batch_size, stop)))

    def __len__(self) -> int:
        return sum(-(-len(self._range(p)) // self.batch_size) for p in self.partitions)

    def _range(self, p: int) -> range:
        return range(p * self.partition_size, min((p + 1) * self.partition_size, self.count))


def plan_hash(records: list[GalleryRecord], embedder: Embedder, options: BuildOptions) -> str:
    """Identifies the work: same records (files unchanged), checkpoint, preprocessing and partitioning ->
    same partitions. A file rewritten under its old name changes the plan: no stale partition is reused."""
    digest = hashlib.sha256()
    header = [
        embedder.checkpoint_sha256,
        embedder.flip,
        embedder.config.img_size,
        options.partition_size,
        options.batch_size,
    ]
    digest.update(json.dumps(header).encode())
    versions: dict[str, list[int] | None] = {}  # a raster's many tiles share one stat
    for r in records:
        if r.path not in versions:
            versions[r.path] = _file_version(r.path)
        window = asdict(r.window) if r.window else None
        digest.update(json.dumps([r.path, window, versions[r.path]]).encode())
    return digest.hexdigest()


def _file_version(path: str) -> list[int] | None:
    """Size and modification time in ns; None for a missing file (its item is then reported unreadable)."""
    try:
        stat = os.stat(path)
    except OSError:
        return None
    return [stat.st_size, stat.st_mtime_ns]


def work_directory(out: Path, plan: str) -> Path:
    return out.parent / f".{out.name}.work-{plan[:16]}"


def _partition_file(work: Path, p: int) -> Path:
    return work / f"part-{p:06d}.npz"


def embed_partitions(
    records: list[GalleryRecord],
    embedder: Embedder,
    options: BuildOptions,
    work: Path,
    rank: int = 0,
    world_size: int = 1,
    progress: bool = True,
) -> None:
    """Embed this rank's unfinished partitions, saving each as soon as it is complete."""
    from tqdm import tqdm

    count = len(records)
    partitions = [
        p
        for p in range(-(-count // options.partition_size))
        if p % world_size == rank and not _partition_file(work, p).exists()
    ]
    if not partitions:
        return
    sampler = PartitionBatches(partitions, count, options.partition_size, options.batch_size)
    loader = DataLoader(
        ItemImages(records, embedder.config.img_size),
        batch_sampler=sampler,
        num_workers=options.workers,
        persistent_workers=False,
    )
    pending: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    bar = tqdm(
        total=sum(len(sampler._range(p)) for p in partitions),
        unit="img",
        desc=f"embed[{rank}]",
        disable=not progress,
        file=sys.stderr,
        dynamic_ncols=True,
    )
    for images, positions, ok in loader:
        p = int(positions[0]) // options.partition_size
        pending.setdefault(p, []).append((embedder.describe_tensors(images), positions.numpy(), ok.numpy()))
        bar.update(len(positions))
        done = sum(len(chunk[1]) for chunk in pending[p])
        if done == len(sampler._range(p)):
            _save_partition(work, p, pending.pop(p))
    bar.close()


def _save_partition(work: Path, p: int, chunks: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> None:
    vectors, positions, ok = (np.concatenate(parts) for parts in zip(*chunks, strict=True))
    tmp = work / f".part-{p:06d}.{os.getpid()}.npz"
    np.savez(tmp, vectors=vectors.astype(np.float32), positions=positions, ok=ok)
    tmp.replace(_partition_file(work, p))  # a partition file is complete or absent


def load_partitions(work: Path, count: int, partition_size: int) -> tuple[np.ndarray, np.ndarray]:
    """All descriptors [count, dim] in record order and the ok mask."""
    vectors, ok = [], []
    for p in range(-(-count // partition_size)):
        with np.load(_partition_file(work, p)) as data:
            expected = np.arange(p * partition_size, min((p + 1) * partition_size, count))
            if not np.array_equal(data["positions"], expected):
                raise RuntimeError(f"{_partition_file(work, p)}: positions do not match the plan")
            vectors.append(data["vectors"])
            ok.append(data["ok"])
    return np.concatenate(vectors), np.concatenate(ok).astype(bool)


def assemble_index(
    out: Path,
    records: list[GalleryRecord],
    vectors: np.ndarray,
    embedder: Embedder,
    options: BuildOptions,
    sources: list[str],
    started: float,
) -> Manifest:
    """Train (if needed), fill, measure and write the index into a temporary sibling, then publish it."""
    index, trained_bytes, train_vectors = _filled_index(vectors, options)
    params, recall = tune_search_params(index, vectors)
    if recall is None and options.factory != "Flat":
        recall = measure_recall(index, RecallSample.draw(vectors), params)
    manifest = Manifest(
        view=options.view,
        checkpoint_sha256=embedder.checkpoint_sha256,
        model=embedder.config.model_dump(mode="json"),
        flip=embedder.flip,
        dim=int(vectors.shape[1]),
        factory=options.factory,
        search_params=params,
        count=len(records),
        trained_sha256=hashlib.sha256(trained_bytes.tobytes()).hexdigest()
        if trained_bytes is not None
        else None,
        train_vectors=train_vectors,
        recall=recall,
        built_at="",  # stamped by write_manifest
        build_seconds=0.0,
        sources=sources,
    )
    with staged_directory(out) as staging:
        faiss.write_index(index, str(staging / FAISS_FILE))
        if trained_bytes is not None:
            (staging / TRAINED_FILE).write_bytes(trained_bytes.tobytes())
        write_gallery(staging / SQLITE_FILE, records)
        return write_manifest(staging, manifest, started)


def _filled_index(
    vectors: np.ndarray, options: BuildOptions
) -> tuple[faiss.Index, np.ndarray | None, int | None]:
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
    return index, trained_bytes, train_vectors


def build_index(
    out: str | Path,
    sources: Sources,
    checkpoint: str | Path,
    options: BuildOptions,
    device: str = "auto",
    progress: bool = True,
) -> Manifest | None:
    """The whole job. Returns the manifest on rank 0 (None on other ranks)."""

    started = time.perf_counter()
    processes = start_processes(device)
    try:
        return _build(Path(out).resolve(), sources, checkpoint, options, processes, progress, started)
    finally:
        if processes.distributed:
            torch.distributed.destroy_process_group()


def check_trained_from(source: Path, embedder: Embedder) -> None:
    """The index whose trained quantizer a shard reuses must have one, and fit this model."""
    manifest = read_manifest(source)
    if not (source / TRAINED_FILE).is_file():
        raise IndexFormatError(
            f"--trained-from {source}: a {manifest.factory} index has no trained quantizer"
        )
    if manifest.dim != embedder.dim or manifest.checkpoint_sha256 != embedder.checkpoint_sha256:
        raise IndexFormatError(f"--trained-from {source}: built with another checkpoint or dimension")


def _build(
    out: Path,
    sources: Sources,
    checkpoint: str | Path,
    options: BuildOptions,
    processes: Processes,
    progress: bool,
    started: float,
) -> Manifest | None:
    check_replaceable(out)  # before any work: never embed for minutes, then refuse
    embedder = Embedder.from_checkpoint(checkpoint, str(processes.device))
    if options.trained_from is not None:
        check_trained_from(options.trained_from, embedder)
    records = sources.records()
    if options.factory == "auto":
        options = replace(options, factory=auto_factory(len(records), embedder.dim, options.memory_budget))
    # an unusable factory string or training sample fails before any embedding
    check_sample_size(new_index(options.factory, embedder.dim), options.train_size)
    plan = plan_hash(records, embedder, options)
    work = work_directory(out, plan)
    work.mkdir(parents=True, exist_ok=True)
    embed_partitions(records, embedder, options, work, processes.rank, processes.world_size, progress)
    if processes.distributed:
        torch.distributed.barrier()
    if not processes.is_main:
        return None
    vectors, ok = load_partitions(work, len(records), options.partition_size)
    skipped = [r.path for r, good in zip(records, ok, strict=True) if not good]
    if skipped:
        print(f"asa-index: {len(skipped)} unreadable item(s) left out, e.g. {skipped[:3]}", file=sys.stderr)
    kept = [r for r, good in zip(records, ok, strict=True) if good]
    if not kept:
        raise SourceError(f"none of the {len(records)} gallery items could be read")
    manifest = assemble_index(out, kept, vectors[ok], embedder, options, sources.describe(), started)
    shutil.rmtree(work, ignore_errors=True)
    return manifest
