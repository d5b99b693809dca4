"""The indexes a server answers from: each with the version of its build and a count of the requests using
it, so that a reload (`service.reload`) can swap in a new build while the requests in flight finish on the
old one, which is closed only when the last of them is done.

Leases are taken and returned on the event loop only (every route is `async def`), so the counts need no
lock.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from index.errors import IndexFormatError
from index.gallery import GalleryIndex
from index.store import MANIFEST_FILE
from service.schemas import IndexVersionInfo

VERSION_DIGITS = 12


@dataclass(frozen=True)
class IndexVersion:
    """Which build an index directory holds.

    `name`: the first 12 hex digits of the SHA-256 of `manifest.json`, which every build and merge writes
    last and stamps with its end time and duration, so a rebuild gets a new name while a restart, or
    another worker, gets the same one. `file`: the manifest's (device, inode, mtime in ns): a publish swaps
    in a new directory (`index.publish`), so this changes with every rebuild even where the manifest's
    bytes would not, and an in-place rewrite changes the bytes or the mtime. Two versions are the same
    build only when both agree."""

    name: str
    file: tuple[int, int, int]


def read_version(directory: Path) -> IndexVersion:
    """The version of the build in `directory` now (IndexFormatError without a readable manifest)."""
    path = Path(directory) / MANIFEST_FILE
    try:
        with path.open("rb") as handle:
            stat = os.fstat(handle.fileno())  # of the file read, even if the directory is swapped meanwhile
            data = handle.read()
    except OSError as exc:
        raise IndexFormatError(f"{directory}: no readable {MANIFEST_FILE} ({exc.strerror})") from exc
    name = hashlib.sha256(data).hexdigest()[:VERSION_DIGITS]
    return IndexVersion(name, (stat.st_dev, stat.st_ino, stat.st_mtime_ns))


Closer = Callable[[GalleryIndex], None]


class ServedIndex:
    """One open index of a view, its version, and how many requests hold it (`lease`).

    Once `retire`d (a reload replaced it) it takes no new lease, and is closed through the closer it was
    retired with when its last lease ends, at once if none is held."""

    def __init__(self, view: str, index: GalleryIndex, version: IndexVersion) -> None:
        self.view, self.index, self.version = view, index, version
        self.users = 0
        self.closed = False
        self._closer: Closer | None = None  # set by retire

    @property
    def retired(self) -> bool:
        return self._closer is not None

    def describe(self) -> IndexVersionInfo:
        return IndexVersionInfo(
            version=self.version.name, built_at=self.index.manifest.built_at, count=len(self.index)
        )

    @contextmanager
    def lease(self) -> Iterator[GalleryIndex]:
        if self.retired:  # a caller kept a retired one across an await: a bug, not a client error
            raise RuntimeError(f"the {self.view} index {self.version.name} was replaced")
        self.users += 1
        try:
            yield self.index
        finally:
            self.users -= 1
            self._close_if_unused()

    def retire(self, closer: Closer) -> None:
        self._closer = closer
        self._close_if_unused()

    def _close_if_unused(self) -> None:
        if self._closer is not None and self.users == 0 and not self.closed:
            self.closed = True
            self._closer(self.index)
