"""Publishing an index directory: written in full into a staging sibling, then swapped in atomically, so
that a reader sees the old index or the new one, never a mixture."""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import shutil
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

import faiss

from index.errors import IndexFormatError
from index.local_features import FeatureSet
from index.records import GalleryRecord
from index.store import (
    FAISS_FILE,
    FORMAT,
    MANIFEST_FILE,
    SQLITE_FILE,
    TRAINED_FILE,
    Manifest,
    write_gallery,
    write_manifest,
)

_RENAME_EXCHANGE = 2  # linux/fs.h


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one system call (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd = -100
    result = renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE)
    return result == 0


def check_replaceable(target: Path) -> None:
    """Only an absent path, an empty folder or an existing index may be replaced: an index build must never
    delete a folder of images that a user passed as --out by mistake."""
    if not target.exists():
        return
    if not target.is_dir():
        raise IndexFormatError(f"{target} exists and is not a directory; choose another --out")
    if not any(target.iterdir()):
        return
    manifest = target / MANIFEST_FILE
    try:
        is_index = manifest.is_file() and json.loads(manifest.read_text()).get("format") == FORMAT
    except (OSError, ValueError):
        is_index = False
    if not is_index:
        raise IndexFormatError(f"{target} is not empty and not an asa-geoloc index; refusing to replace it")


def publish_directory(staging: Path, target: Path) -> None:
    """Make the complete directory `staging` appear as `target`, replacing any previous one.

    With no previous target this is one rename. Otherwise the two are exchanged atomically where the
    kernel can (Linux); elsewhere the old one is renamed aside first, leaving a moment with no target but
    never a partial one. The old directory is deleted afterwards.
    """
    check_replaceable(target)
    if not target.exists():
        staging.rename(target)
        return
    if not any(target.iterdir()):
        target.rmdir()
        staging.rename(target)
        return
    if _exchange(staging, target):
        shutil.rmtree(staging)  # now holds the old index
        return
    retired = target.with_name(f".{target.name}.old-{os.getpid()}")
    target.rename(retired)
    staging.rename(target)
    shutil.rmtree(retired)


@contextmanager
def staged_directory(target: Path) -> Iterator[Path]:
    """A fresh temporary sibling of `target` to write a new index into; published as `target` when the
    block completes, deleted when it raises (a failed build or merge leaves nothing behind)."""
    staging = target.parent / f".{target.name}.new-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    try:
        yield staging
        publish_directory(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def write_index(
    staging: Path, index: faiss.Index, manifest: Manifest, started: float, trained: bytes | None = None
) -> Manifest:
    """The FAISS index, the trained quantizer if any, and the manifest last, into a staging directory that
    already holds the gallery table (and the vector store, if any); returns the stamped manifest."""
    faiss.write_index(index, str(staging / FAISS_FILE))
    if trained is not None:
        (staging / TRAINED_FILE).write_bytes(trained)
    return write_manifest(staging, manifest, started)


def publish_index(
    out: Path,
    index: faiss.Index,
    records: Iterable[GalleryRecord],
    manifest: Manifest,
    started: float,
    trained: bytes | None = None,
    local_features: Callable[[Path], list[FeatureSet]] | None = None,
) -> Manifest:
    """Write a whole index (gallery table, FAISS file, trained quantizer if any, the manifest last) and
    publish it as `out`; returns the manifest stamped with the build time since `started`.
    `local_features` writes feature sets into the staging directory and returns their manifest entries."""
    with staged_directory(out) as staging:
        write_gallery(staging / SQLITE_FILE, records)
        if local_features is not None:
            manifest = manifest.model_copy(update={"local_features": local_features(staging)})
        return write_index(staging, index, manifest, started, trained)
