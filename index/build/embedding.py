"""Embedding a build's partitions: this rank's unfinished ones, each saved to the work folder as soon as it is
complete (a partition file is complete or absent), then all of them read back in record order on rank 0."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from index.build.plan import BuildRun, Partitions
from index.errors import SourceError
from index.records import GalleryRecord
from index.sources import load_item_image
from model.images import DECODE_ERRORS
from model.runtime import worker_init_for
from model.transforms import EvalTransform

Chunk = tuple[np.ndarray, np.ndarray, np.ndarray]  # descriptors, record positions, ok flags of one batch


class ItemImages(Dataset):
    """(normalised image tensor, record position, ok). An unreadable item yields ok=False, not a crash."""

    def __init__(self, records: list[GalleryRecord], transform: EvalTransform) -> None:
        self.records, self.size, self.transform = records, transform.size, transform  # the model's input

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, position: int) -> tuple[torch.Tensor, int, bool]:
        try:
            image = load_item_image(self.records[position], self.size)
            return self.transform(image), position, True
        except DECODE_ERRORS as exc:  # corrupt file, unreadable window: reported, not indexed
            print(f"asa-index: skipping {self.records[position].path}: {exc}", file=sys.stderr)
            return torch.zeros(3, self.size, self.size), position, False


class PartitionBatches(Sampler[list[int]]):
    """Batches of record positions of the partitions `todo` that never cross a partition boundary."""

    def __init__(self, partitions: Partitions, todo: list[int], batch_size: int) -> None:
        self.partitions, self.todo, self.batch_size = partitions, todo, batch_size

    def __iter__(self) -> Iterator[list[int]]:
        for p in self.todo:
            positions = self.partitions.positions(p)
            for i in range(positions.start, positions.stop, self.batch_size):
                yield list(range(i, min(i + self.batch_size, positions.stop)))

    def __len__(self) -> int:
        return sum(-(-len(self.partitions.positions(p)) // self.batch_size) for p in self.todo)


def _partition_file(work: Path, p: int) -> Path:
    return work / f"part-{p:06d}.npz"


def unfinished_partitions(run: BuildRun) -> list[int]:
    """This rank's share (p % world_size == rank) of the partitions that have no saved file yet."""
    ranks = run.processes
    return [
        p
        for p in range(len(run.partitions))
        if p % ranks.world_size == ranks.rank and not _partition_file(run.work, p).exists()
    ]


def embed_partitions(run: BuildRun) -> None:
    """Embed this rank's unfinished partitions, saving each as soon as it is complete."""
    from tqdm import tqdm

    partitions, todo = run.partitions, unfinished_partitions(run)
    if not todo:
        return
    loader = DataLoader(
        ItemImages(run.records, run.describer.transform),
        batch_sampler=PartitionBatches(partitions, todo, run.options.batch_size),
        num_workers=run.options.workers,
        persistent_workers=False,
        worker_init_fn=worker_init_for(run.processes.device),
    )
    pending: dict[int, list[Chunk]] = {}
    bar = tqdm(
        total=sum(len(partitions.positions(p)) for p in todo),
        unit="img",
        desc=f"embed[{run.processes.rank}]",
        disable=not run.progress,
        file=sys.stderr,
        dynamic_ncols=True,
    )
    for images, positions, ok in loader:
        p = int(positions[0]) // partitions.size
        chunk = (run.describer.describe_batch(images), positions.numpy(), ok.numpy())
        pending.setdefault(p, []).append(chunk)
        bar.update(len(positions))
        done = sum(len(chunk[1]) for chunk in pending[p])
        if done == len(partitions.positions(p)):
            _save_partition(run.work, p, pending.pop(p))
    bar.close()


def _save_partition(work: Path, p: int, chunks: list[Chunk]) -> None:
    vectors, positions, ok = (np.concatenate(parts) for parts in zip(*chunks, strict=True))
    tmp = work / f".part-{p:06d}.{os.getpid()}.npz"
    np.savez(tmp, vectors=vectors.astype(np.float32), positions=positions, ok=ok)
    tmp.replace(_partition_file(work, p))  # a partition file is complete or absent


def load_partitions(work: Path, partitions: Partitions) -> tuple[np.ndarray, np.ndarray]:
    """All descriptors [count, dim] in record order and the ok mask."""
    vectors, ok = [], []
    for p in range(len(partitions)):
        with np.load(_partition_file(work, p)) as data:
            if not np.array_equal(data["positions"], np.asarray(partitions.positions(p))):
                raise RuntimeError(f"{_partition_file(work, p)}: positions do not match the plan")
            vectors.append(data["vectors"])
            ok.append(data["ok"])
    return np.concatenate(vectors), np.concatenate(ok).astype(bool)


def readable_items(run: BuildRun) -> tuple[list[GalleryRecord], np.ndarray]:
    """The records whose images could be read and their descriptors; the others are reported, left out."""
    vectors, ok = load_partitions(run.work, run.partitions)
    skipped = [r.path for r, good in zip(run.records, ok, strict=True) if not good]
    if skipped:
        print(f"asa-index: {len(skipped)} unreadable item(s) left out, e.g. {skipped[:3]}", file=sys.stderr)
    kept = [r for r, good in zip(run.records, ok, strict=True) if good]
    if not kept:
        raise SourceError(f"none of the {len(run.records)} gallery items could be read")
    return kept, vectors[ok]
