"""Local features of a gallery's items, stored in its index directory: each item's keypoints and
descriptors from one matcher, computed offline so that verifying a query costs one query extraction and the
matches, not a read and an extraction per candidate.

This module stores arrays; what they mean is `locate`'s (`locate.features` extracts and reads them). Layout,
under `features/<name>-<stamp>/` of the index directory, all `.npy` (memory-mapped when read):
- `offsets` int64 [count + 1]: item i's keypoints are rows offsets[i]:offsets[i + 1] of the arrays below;
- `points`, `frame_points` float32 [n, 2]: keypoints in the reference's pixels, and where the extractor saw
  them (its resized frame);
- `descriptors` float16 [n, d];
- `sizes` int32 [count, 4]: the reference's width and height, and the frame's; all 0 for an item without a
  reference (nothing to verify against);
- optionally `vlad_codebook` float32 [k, d] and `vlad` float16 [count, k * d]: each item's VLAD of its
  descriptors (`index.vlad`; zeros without a reference), a retrieval of its own.
The manifest's `local_features` names each set with the settings that made it (`FeatureSet`).

Writing is resumable: parts of `PART_ITEMS` items go to `features/.<name>.work/` (each written to a
temporary name and renamed, so a killed run leaves whole parts), and `finish` joins them into a new
directory; the manifest is replaced after it (`index.store.add_feature_set`), so a reader sees the old set
or the new one, whole.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict

from index.errors import IndexFormatError

FEATURES_DIR = "features"
PART_ITEMS = 64  # items per saved part (the unit a resumed run skips)
_ARRAYS = ("offsets", "points", "frame_points", "descriptors", "sizes")


class FeatureSet(BaseModel):
    """One stored set of local features, as the manifest names it."""

    model_config = ConfigDict(extra="forbid")
    name: str  # the matcher's
    directory: str  # relative to the index directory (a new one each time the set is written)
    settings: dict[str, Any]  # what made them (a reader with other settings must not use them)
    dim: int  # descriptor length
    count: int  # items (the index's count)
    keypoints: int  # in all
    vlad_dim: int = 0  # the items' VLAD length (0: none stored)


@dataclass(frozen=True)
class ItemFeatures:
    """One item's stored features (None for an item without a reference)."""

    points: np.ndarray  # [n, 2] float32
    frame_points: np.ndarray  # [n, 2] float32
    descriptors: np.ndarray  # [n, d] float16 as stored
    size: tuple[int, int]  # the reference's width, height
    frame_size: tuple[int, int]


class LocalFeatureStore:
    """A stored feature set, memory-mapped: `get(item_id)` reads one item's rows."""

    def __init__(self, directory: Path, entry: FeatureSet) -> None:
        self.directory, self.entry = directory, entry
        arrays = {}
        for name in _ARRAYS:
            path = directory / f"{name}.npy"
            try:
                arrays[name] = np.load(path, mmap_mode="r")
            except (OSError, ValueError) as exc:
                raise IndexFormatError(f"{path}: unreadable local features ({exc})") from exc
        self.offsets, self.points, self.frame_points = (
            arrays["offsets"],
            arrays["points"],
            arrays["frame_points"],
        )
        self.descriptors, self.sizes = arrays["descriptors"], arrays["sizes"]
        self.vlad = self.vlad_codebook = None
        if entry.vlad_dim:
            try:
                self.vlad = np.load(directory / "vlad.npy", mmap_mode="r")
                self.vlad_codebook = np.load(directory / "vlad_codebook.npy")
            except (OSError, ValueError) as exc:
                raise IndexFormatError(f"{directory}: unreadable VLAD vectors ({exc})") from exc
            if self.vlad.shape != (entry.count, entry.vlad_dim) or self.vlad_codebook.size != entry.vlad_dim:
                raise IndexFormatError(
                    f"{directory}: VLAD vectors do not match the manifest's {entry.name!r}"
                )
        if (
            len(self.offsets) != entry.count + 1
            or len(self.sizes) != entry.count
            or int(self.offsets[-1]) != entry.keypoints
            or len(self.points) != entry.keypoints
            or self.descriptors.shape != (entry.keypoints, entry.dim)
        ):
            raise IndexFormatError(
                f"{directory}: local features do not match the manifest's {entry.name!r} set"
            )

    @property
    def name(self) -> str:
        return self.entry.name

    def __len__(self) -> int:
        return self.entry.count

    def get(self, item_id: int) -> ItemFeatures | None:
        if not 0 <= item_id < self.entry.count:
            raise IndexError(f"item {item_id} is not in the feature set ({self.entry.count} items)")
        width, height, frame_w, frame_h = (int(v) for v in self.sizes[item_id])
        if width == 0:
            return None
        start, stop = int(self.offsets[item_id]), int(self.offsets[item_id + 1])
        return ItemFeatures(
            np.asarray(self.points[start:stop]), np.asarray(self.frame_points[start:stop]),
            np.asarray(self.descriptors[start:stop]), (width, height), (frame_w, frame_h),
        )  # fmt: skip


def open_feature_sets(index_dir: Path, entries: Sequence[FeatureSet]) -> dict[str, LocalFeatureStore]:
    return {e.name: LocalFeatureStore(index_dir / e.directory, e) for e in entries}


class FeatureWriter:
    """Writes a feature set part by part (`write_part`), resuming from the parts a killed run left when
    the settings are the same; `finish` publishes it."""

    def __init__(
        self, index_dir: Path, name: str, settings: dict[str, Any], count: int, part_items: int = PART_ITEMS
    ) -> None:
        self.index_dir, self.name, self.settings, self.count = index_dir, name, settings, count
        self.part_items = part_items
        self.work = index_dir / FEATURES_DIR / f".{name}.work"
        stamp = json.dumps({"settings": settings, "count": count, "part_items": part_items}, sort_keys=True)
        self._stamp = hashlib.sha256(stamp.encode()).hexdigest()
        marker = self.work / "settings.sha256"
        if not marker.is_file() or marker.read_text() != self._stamp:
            shutil.rmtree(self.work, ignore_errors=True)  # other settings or another index: start again
            self.work.mkdir(parents=True)
            marker.write_text(self._stamp)

    def parts(self) -> int:
        """How many parts are written (the first `parts() * part_items` items are done)."""
        done = 0
        while (self.work / f"part-{done:06d}.npz").is_file():
            done += 1
        return done

    def part_ids(self, part: int) -> range:
        """The item ids of part `part`."""
        return range(part * self.part_items, min(self.count, (part + 1) * self.part_items))

    @property
    def total_parts(self) -> int:
        return -(-self.count // self.part_items)

    def write_part(self, part: int, items: Sequence[ItemFeatures | None]) -> None:
        if part != self.parts() or len(items) != len(self.part_ids(part)):
            raise ValueError(
                f"part {part} must follow part {self.parts() - 1} with {len(self.part_ids(part))} items"
            )
        arrays = _pack(items)
        path = self.work / f"part-{part:06d}.npz"
        temporary = path.with_suffix(".tmp.npz")
        np.savez(temporary, **arrays)
        os.replace(temporary, path)

    def finish(self) -> FeatureSet:
        """Join the parts into the set's arrays; returns the manifest entry (the caller writes the manifest,
        `index.store.add_feature_set`, then `discard`s the parts)."""
        parts = self.parts()
        if parts < self.total_parts:
            raise IndexFormatError(f"{self.work}: {parts} of {self.total_parts} parts written")
        files = [np.load(self.work / f"part-{k:06d}.npz") for k in range(parts)]
        try:
            return write_feature_set(self.index_dir, self.name, self.settings, files)
        finally:
            for file in files:
                file.close()

    def discard(self) -> None:
        """Delete the parts (once the set they made is named in the manifest)."""
        shutil.rmtree(self.work, ignore_errors=True)


def write_feature_set(
    index_dir: Path, name: str, settings: dict[str, Any], chunks: Sequence[Mapping[str, np.ndarray]]
) -> FeatureSet:
    """Consecutive chunks of items (each with `_ARRAYS`, as `_pack` makes them; an npz file or a stored
    set, read lazily) written as one set, replacing any set of that name; returns its manifest entry. The
    chunks are copied one at a time into the set's files, so memory holds one chunk, not the set."""
    sizes = np.concatenate([np.asarray(c["sizes"]).reshape(-1, 4) for c in chunks]).astype(np.int32)
    counts = np.concatenate([np.diff(np.asarray(c["offsets"])) for c in chunks]).astype(np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    dims = {int(c["descriptors"].shape[1]) for c in chunks if len(c["descriptors"])}
    if len(dims) > 1:
        raise IndexFormatError(f"local features {name!r}: descriptors of lengths {sorted(dims)}")
    dim, total = (dims.pop() if dims else 0), int(offsets[-1])
    final = index_dir / FEATURES_DIR / f"{name}-{uuid.uuid4().hex[:12]}"
    staging = index_dir / FEATURES_DIR / f".{final.name}.new"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    np.save(staging / "offsets.npy", offsets)
    np.save(staging / "sizes.npy", sizes)
    rows = {
        "points": ((total, 2), np.float32),
        "frame_points": ((total, 2), np.float32),
        "descriptors": ((total, dim), np.float16),
    }
    for key, (shape, dtype) in rows.items():
        out = np.lib.format.open_memmap(staging / f"{key}.npy", mode="w+", dtype=dtype, shape=shape)
        at = 0
        for chunk in chunks:
            block = np.asarray(chunk[key]).reshape(-1, shape[1])
            out[at : at + len(block)] = block
            at += len(block)
        out.flush()
        del out
    staging.rename(final)
    directory = final.relative_to(index_dir).as_posix()
    return FeatureSet(
        name=name, directory=directory, settings=settings, dim=dim, count=len(sizes), keypoints=total
    )


def write_vlad(
    index_dir: Path, entry: FeatureSet, codebook: np.ndarray, vectors: Iterable[np.ndarray]
) -> FeatureSet:
    """Store the items' VLADs (one [k * d] vector per item, in item order, written as they come) and their
    codebook [k, d] beside a set; returns its entry naming them."""
    directory = index_dir / entry.directory
    np.save(directory / "vlad_codebook.npy", np.asarray(codebook, np.float32))
    out = np.lib.format.open_memmap(
        directory / "vlad.npy", mode="w+", dtype=np.float16, shape=(entry.count, codebook.size)
    )
    written = 0
    for written, vector in enumerate(vectors, 1):
        out[written - 1] = vector
    out.flush()
    del out
    if written != entry.count:
        raise ValueError(f"{written} VLADs for {entry.count} items")
    return entry.model_copy(update={"vlad_dim": int(codebook.size)})


def store_chunk(store: LocalFeatureStore) -> dict[str, np.ndarray]:
    """A whole stored set as one chunk for `write_feature_set` (a merge joins shards' sets this way)."""
    return {key: getattr(store, key) for key in _ARRAYS}


def _pack(items: Sequence[ItemFeatures | None]) -> dict[str, np.ndarray]:
    present = [i for i in items if i is not None]
    dim = present[0].descriptors.shape[1] if present else 0
    counts = [0 if i is None else len(i.points) for i in items]
    return {
        "offsets": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        "points": np.concatenate([i.points for i in present] or [np.zeros((0, 2))]).astype(np.float32),
        "frame_points": np.concatenate([i.frame_points for i in present] or [np.zeros((0, 2))]).astype(
            np.float32
        ),
        "descriptors": np.concatenate([i.descriptors for i in present] or [np.zeros((0, dim))]).astype(
            np.float16
        ),
        "sizes": np.array(
            [(0, 0, 0, 0) if i is None else (*i.size, *i.frame_size) for i in items], np.int32
        ).reshape(-1, 4),
    }
