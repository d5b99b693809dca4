"""The plan's records, spooled to SQLite as they are read from the sources (`records.<rank>.sqlite` in the
work folder): a gallery of millions is never held as Python objects. It has the gallery table's schema with
row id = plan position, so when every item is readable it is the published `gallery.sqlite` as is."""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict
from pathlib import Path

from index.records import GalleryRecord
from index.store import GalleryTable, write_gallery


class RecordSpool:
    """Records by plan position. Each process opens its own read-only connection on first use (a
    connection must not cross a fork into DataLoader workers)."""

    def __init__(self, path: Path, count: int) -> None:
        self.path, self.count = path, count
        self._table: GalleryTable | None = None
        self._pid = -1

    def __len__(self) -> int:
        return self.count

    def __getstate__(self) -> dict:  # pickled into spawned workers without the open connection
        return {"path": self.path, "count": self.count, "_table": None, "_pid": -1}

    @property
    def table(self) -> GalleryTable:
        if self._table is None or self._pid != os.getpid():
            self._table, self._pid = GalleryTable(self.path), os.getpid()
        return self._table

    def __getitem__(self, position: int) -> GalleryRecord:
        return self.table.records([position])[position]

    def records(self, positions: Iterable[int]) -> list[GalleryRecord]:
        positions = [int(p) for p in positions]
        found = self.table.records(positions)
        return [found[p] for p in positions]

    def __iter__(self) -> Iterator[GalleryRecord]:
        return self.table.all_records()

    def close(self) -> None:
        if self._table is not None and self._pid == os.getpid():
            self._table.close()
        self._table = None


def spool_records(records: Iterable[GalleryRecord], path: Path, progress: bool = False) -> tuple[int, str]:
    """Write `records` to a new gallery table at `path`; returns their count and a digest of what
    identifies them for a resumed build (path, window, file size and mtime of each)."""
    from tqdm import tqdm

    digest = hashlib.sha256()
    path.unlink(missing_ok=True)
    records = iter(records)
    first = next(records, None)  # a source that cannot be opened fails here, before any bar is drawn
    if first is None:
        return 0, digest.hexdigest()
    bar = tqdm(unit="rec", desc="records", disable=not progress, file=sys.stderr, dynamic_ncols=True, delay=1)
    with bar:
        count = write_gallery(path, _digested(itertools.chain([first], records), digest, bar.update))
    return count, digest.hexdigest()


def _digested(
    records: Iterable[GalleryRecord], digest: hashlib._Hash, counted: Callable[[int], object]
) -> Iterator[GalleryRecord]:
    """The records, each fed to `digest` as it passes. A file rewritten under its old name changes the
    digest: no stale partition is reused."""
    last_path, version = None, None  # a raster's many tiles share one stat
    for r in records:
        if r.path != last_path:
            last_path, version = r.path, _file_version(r.path)
        window = asdict(r.window) if r.window else None
        digest.update(json.dumps([r.path, window, version]).encode())
        counted(1)
        yield r


def _file_version(path: str) -> list[int] | None:
    """Size and modification time in ns; None for a missing file (its item is then reported unreadable)."""
    try:
        stat = os.stat(path)
    except OSError:
        return None
    return [stat.st_size, stat.st_mtime_ns]


def copy_kept(spool: RecordSpool, ok, path: Path) -> int:
    """A gallery table of the readable records only, renumbered 0.. in plan order."""
    kept = (r for r, good in zip(spool, ok, strict=True) if good)
    return write_gallery(path, kept)
