"""`asa-features`'s work: a matcher's features of every gallery item's reference (`locate.references`),
extracted once and stored in the index directory (`index.local_features`), so that verification reads
them instead of reading pixels and extracting per candidate; and each item's VLAD of them (`index.vlad`),
a retrieval that needs no training.

Resumable: the work is saved every `index.local_features.PART_ITEMS` items, and a run that was stopped
picks up after the last saved part when the index and the matcher's settings are the same.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

from index.errors import IndexConfigError
from index.gallery import GalleryIndex
from index.local_features import PART_ITEMS, FeatureWriter, ItemFeatures, LocalFeatureStore
from index.records import GalleryRecord
from index.store import add_feature_set
from index.vlad import store_gallery_vlads
from locate.references import item_features, reference_of, stored_settings
from locate.verify import Matcher


@dataclass(frozen=True)
class FeatureReport:
    name: str
    directory: str  # in the index directory
    items: int  # in the index
    with_reference: int  # items that have a reference (the others cannot be verified)
    keypoints: int
    bytes: int  # on disk
    resumed_items: int  # done by an earlier run
    seconds: float


def extract_gallery_features(
    index_dir: str | Path, matcher: Matcher, progress: bool = True, part_items: int = PART_ITEMS
) -> FeatureReport:
    """Extract, store and name in the manifest `matcher`'s features of the gallery's references (saved
    every `part_items` items)."""
    started = time.perf_counter()
    index_dir = Path(index_dir).resolve()
    gallery = GalleryIndex.open(index_dir)
    try:
        count = len(gallery)
        if count == 0:
            raise IndexConfigError(f"{index_dir}: the index is empty")
        writer = FeatureWriter(index_dir, matcher.name, stored_settings(matcher), count, part_items)
        first = writer.parts()
        resumed = min(count, first * part_items)
        bar = _bar(count, resumed, matcher.name, progress)
        for part in range(first, writer.total_parts):
            ids = list(writer.part_ids(part))
            records = gallery.table.records(ids)
            writer.write_part(part, [_features_of(records[i], matcher) for i in ids])
            bar.update(len(ids))
        bar.close()
        entry = store_gallery_vlads(index_dir, writer.finish())
    finally:
        gallery.close()
    add_feature_set(index_dir, entry)
    writer.discard()
    store = LocalFeatureStore(index_dir / entry.directory, entry)
    size = sum(f.stat().st_size for f in store.directory.iterdir())
    with_reference = int((store.sizes[:, 0] > 0).sum())
    return FeatureReport(
        entry.name, entry.directory, count, with_reference, entry.keypoints, size,
        resumed, time.perf_counter() - started,
    )  # fmt: skip


def _features_of(record: GalleryRecord, matcher: Matcher) -> ItemFeatures | None:
    patch = reference_of(record)
    return None if patch is None else item_features(matcher.reference(patch.image))


def _bar(total: int, initial: int, name: str, progress: bool):
    from tqdm import tqdm

    disable = None if progress else True  # None: shown only on a terminal
    return tqdm(
        total=total, initial=initial, desc=f"{name} features", unit="item", disable=disable, file=sys.stderr
    )
