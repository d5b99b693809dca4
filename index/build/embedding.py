"""Embedding a build's partitions: this rank's unfinished ones, each saved to the work folder as soon as it is
complete (a partition file is complete or absent), then read back in record order on rank 0, a partition at
a time (`PartitionFiles`)."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from index.build.plan import BuildRun, Partitions
from index.build.spool import RecordSpool
from index.sources import load_item_image
from model.images import DECODE_ERRORS
from model.runtime import worker_init_for
from model.transforms import EvalTransform

Chunk = tuple[np.ndarray, np.ndarray, np.ndarray]  # descriptors, record positions, ok flags of one batch


class ItemImages(Dataset):
    """(normalised image tensor, record position, ok). An unreadable item yields ok=False, not a crash."""

    def __init__(self, records: RecordSpool, transform: EvalTransform) -> None:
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
            _save_chunks(run, p, pending.pop(p))
    bar.close()


def save_partition(run: BuildRun, p: int, vectors: np.ndarray, positions: np.ndarray, ok: np.ndarray) -> None:
    """A partition's descriptors, at the run's partition precision; the file is complete or absent."""
    tmp = run.work / f".part-{p:06d}.{os.getpid()}.npz"
    np.savez(tmp, vectors=vectors.astype(run.partition_dtype), positions=positions, ok=ok)
    tmp.replace(_partition_file(run.work, p))


def _save_chunks(run: BuildRun, p: int, chunks: list[Chunk]) -> None:
    save_partition(run, p, *(np.concatenate(parts) for parts in zip(*chunks, strict=True)))


class PartitionFiles:
    """A finished embedding read back, a partition at a time, in record order (rank 0)."""

    def __init__(self, run: BuildRun) -> None:
        self.work, self.partitions = run.work, run.partitions

    def _open(self, p: int):
        data = np.load(_partition_file(self.work, p))
        if not np.array_equal(data["positions"], np.asarray(self.partitions.positions(p))):
            raise RuntimeError(f"{_partition_file(self.work, p)}: positions do not match the plan")
        return data

    def ok(self) -> np.ndarray:
        """[count] bool: which records could be read (only the small `ok` arrays are loaded)."""
        return np.concatenate([self._open(p)["ok"] for p in range(len(self.partitions))]).astype(bool)

    def kept(self) -> Iterator[tuple[int, np.ndarray]]:
        """(first kept id, float32 descriptors) of each partition's readable items; kept ids count
        readable items only, as the published index numbers them."""
        first = 0
        for p in range(len(self.partitions)):
            with self._open(p) as data:
                rows = np.ascontiguousarray(data["vectors"][data["ok"].astype(bool)], dtype=np.float32)
            yield first, rows
            first += len(rows)
