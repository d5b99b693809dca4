"""`build_index`: the stages of a build, in order, on this process's share of the work."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from index.build.assemble import assemble_index
from index.build.embedding import embed_partitions
from index.build.options import BuildOptions
from index.build.plan import BuildRun, plan_build
from index.sources import Sources
from index.store import Manifest
from model.runtime import start_processes, stop_processes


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
        out = Path(out).resolve()
        run = plan_build(out, sources, checkpoint, options, processes, progress=progress, started=started)
        return _embed_and_assemble(run)
    finally:
        if processes.distributed:
            stop_processes()


def _embed_and_assemble(run: BuildRun) -> Manifest | None:
    embed_partitions(run)
    return finish_build(run)


def finish_build(run: BuildRun) -> Manifest | None:
    """Once this rank's partitions are saved: rank 0 assembles and publishes the index, then drops the
    work folder. Also the entry of builds whose partitions come from elsewhere (bench_scale)."""
    run.processes.barrier()  # every partition saved before rank 0 reads them back
    if not run.processes.is_main:
        return None
    manifest = assemble_index(run)
    run.records.close()
    shutil.rmtree(run.work, ignore_errors=True)
    return manifest
