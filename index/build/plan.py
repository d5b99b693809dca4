"""Planning a build: the records to embed, the partitions they fall into, the checks that can fail before
any embedding, and the work folder named by a hash of all that (where a resumed build finds the partitions
already embedded)."""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from index.build.options import BuildOptions
from index.build.spool import RecordSpool, spool_records
from index.errors import IndexFormatError, SourceError
from index.faiss_index import auto_factory, check_sample_size, keeps_exact_vectors, new_index
from index.publish import check_replaceable
from index.sources import RecordSource
from index.store import TRAINED_FILE, read_manifest
from index.torch_describer import TorchDescriber
from index.vectors import STORE_DTYPE
from model.runtime import Processes


@dataclass(frozen=True)
class Partitions:
    """`count` records cut into runs of `size` consecutive ones (the last may be shorter)."""

    count: int
    size: int

    def __len__(self) -> int:
        return -(-self.count // self.size)

    def positions(self, p: int) -> range:
        return range(p * self.size, min((p + 1) * self.size, self.count))


@dataclass(frozen=True)
class BuildRun:
    """One build as every stage sees it: what is embedded, by which model and process, and where to."""

    out: Path  # the index directory to publish
    records: RecordSpool
    describer: TorchDescriber
    options: BuildOptions  # with "auto" resolved to a factory string
    work: Path  # the embedded partitions, kept until the index is published
    processes: Processes
    sources: list[str] = field(default_factory=list)  # what was indexed, for the manifest
    progress: bool = True
    started: float = field(default_factory=time.perf_counter)  # the manifest's build_seconds count from here

    @property
    def partitions(self) -> Partitions:
        return Partitions(len(self.records), self.options.partition_size)

    @property
    def partition_dtype(self) -> type[np.floating]:
        return partition_dtype(self.options.factory)


def partition_dtype(factory: str) -> type[np.floating]:
    """What partitions hold: float32, or for a compressed index the float16 of its vector store (the
    codes lose far more, and a 10M-item build's partitions fit the disk at half the size)."""
    return np.float32 if keeps_exact_vectors(factory) else STORE_DTYPE


def plan_build(
    out: Path,
    sources: RecordSource,
    checkpoint: str | Path,
    options: BuildOptions,
    processes: Processes,
    *,
    progress: bool,
    started: float,
) -> BuildRun:
    """The run, with all that can be checked before embedding checked, and its work folder created with
    the records spooled into it."""
    check_replaceable(out)  # before any work: never embed for minutes, then refuse
    describer = TorchDescriber.from_checkpoint(checkpoint, processes.device)
    if options.trained_from is not None:
        check_trained_from(options.trained_from, describer)
    spooling = out.parent / f".{out.name}.records-{os.getpid()}.sqlite"
    try:
        count, records_digest = spool_records(sources.iter_records(), spooling, progress)
        if count == 0:
            raise SourceError("the sources hold no gallery items")
        options = _resolve_factory(options, count, describer.dim)
        work = work_directory(out, plan_hash(records_digest, describer, options))
        work.mkdir(parents=True, exist_ok=True)
        spool = work / f"records.{processes.rank}.sqlite"
        spooling.replace(spool)
    finally:
        spooling.unlink(missing_ok=True)
    records = RecordSpool(spool, count)
    return BuildRun(out, records, describer, options, work, processes, sources.describe(), progress, started)


def _resolve_factory(options: BuildOptions, count: int, dim: int) -> BuildOptions:
    """Options with "auto" replaced by the factory chosen for the gallery size. An unusable factory string or
    training sample fails here, before any embedding."""
    if options.factory == "auto":
        options = replace(options, factory=auto_factory(count, dim, options.memory_budget))
    check_sample_size(new_index(options.factory, dim), options.train_size)
    return options


def check_trained_from(source: Path, describer: TorchDescriber) -> None:
    """The index whose trained quantizer a shard reuses must have one, and fit this model."""
    manifest = read_manifest(source)
    if not (source / TRAINED_FILE).is_file():
        raise IndexFormatError(
            f"--trained-from {source}: a {manifest.factory} index has no trained quantizer"
        )
    if manifest.dim != describer.dim or manifest.checkpoint_sha256 != describer.checkpoint_sha256:
        raise IndexFormatError(f"--trained-from {source}: built with another checkpoint or dimension")


def plan_hash(records_digest: str, describer: TorchDescriber, options: BuildOptions) -> str:
    """Identifies the work: same records (`spool_records`' digest), checkpoint, preprocessing, partitioning
    and partition precision -> same partitions."""
    header = [
        describer.checkpoint_sha256,
        describer.flip,
        describer.config.img_size,
        options.partition_size,
        options.batch_size,
        np.dtype(partition_dtype(options.factory)).name,
        records_digest,
    ]
    return hashlib.sha256(json.dumps(header).encode()).hexdigest()


def work_directory(out: Path, plan: str) -> Path:
    return out.parent / f".{out.name}.work-{plan[:16]}"
