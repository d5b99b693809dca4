"""The University-1652 evaluation protocol (notes §2); the `asa-eval` command is model/cli/evaluate.py.

`retrieval_metrics` is vectorised: per chunk of queries it needs one score-matrix product and O(G log n)
work per query (n = number of good gallery items), instead of the baseline's per-query full sort. It ranks
exactly as the baseline does except on exact score ties, which it resolves against the good item (a
collapsed model whose scores are all equal gets R@1 = 0, not 100).

Two gallery protocols (`GALLERY_PROTOCOLS`): "full" ranks every gallery item, distractor classes included
(the University-1652 baseline, FSRA, the paper, QDFL); "query-only" first drops the gallery items whose
label no query has (Sample4Geo, DAC, CAMP, MEAN), then applies the same rules to what is left.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import get_args

import numpy as np
import torch
from torch import Tensor

from model.config import GalleryProtocol
from model.geotags import Geotag, positions, read_geotags
from model.metres import metre_errors
from model.runtime import worker_init_for

METRIC_KEYS = ("R@1", "R@5", "R@10", "R@top1", "AP")
GALLERY_PROTOCOLS: tuple[GalleryProtocol, ...] = get_args(GalleryProtocol)
# Who ranks against which gallery (notes §7): said in asa-eval's table so figures are compared like for like.
GALLERY_DESCRIPTIONS = {
    "full": "every gallery class ranked, distractors included (University-1652 baseline, FSRA, ASA paper)",
    "query-only": "gallery classes without a query dropped before ranking (Sample4Geo, DAC, CAMP, MEAN)",
}
# Score-matrix elements per chunk: bounds memory (a few hundred MB of temporaries) whatever the sizes.
CHUNK_ELEMENTS = 1 << 23


def _as_tensor(x: np.ndarray | Tensor, dtype: torch.dtype) -> Tensor:
    return torch.as_tensor(np.asarray(x) if not isinstance(x, Tensor) else x.detach().cpu(), dtype=dtype)


def top1_percent_index(gallery_size: int) -> int:
    """0-based CMC index of "Recall@top1%": Python's round(0.01 * N) (951 -> 10, 51,355 -> 514)."""
    return round(0.01 * gallery_size)


class _GoodItems:
    """Where each query's good gallery items are, found from labels alone (no pass over the score matrix).

    The gallery is grouped by label once; a query's good items are the group of its label (junk, label -1,
    never is one). `indices(queries)` gives them padded to the chunk's largest group.
    """

    def __init__(self, gallery_labels: Tensor) -> None:
        self.order = gallery_labels.argsort(stable=True)
        labels, counts = gallery_labels[self.order].unique_consecutive(return_counts=True)
        starts = counts.cumsum(0) - counts
        keep = labels != -1
        # A sentinel group of size 0 keeps lookups valid when the gallery has no labelled item.
        sentinel = torch.tensor([torch.iinfo(torch.int64).max])
        self.labels = torch.cat([labels[keep], sentinel])
        self.counts = torch.cat([counts[keep], torch.zeros(1, dtype=torch.int64)])
        self.starts = torch.cat([starts[keep], torch.zeros(1, dtype=torch.int64)])

    def indices(self, query_labels: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(gallery indices [Q, n_max], valid mask [Q, n_max], counts [Q]) of each query's good items."""
        pos = torch.searchsorted(self.labels, query_labels).clamp(max=len(self.labels) - 1)
        counts = torch.where(self.labels[pos] == query_labels, self.counts[pos], 0)
        n_max = max(int(counts.max()) if len(counts) else 0, 1)
        offsets = torch.arange(n_max)
        valid = offsets < counts.unsqueeze(1)
        flat = (self.starts[pos].unsqueeze(1) + offsets).masked_fill(~valid, 0)
        return self.order[flat], valid, counts


def _good_ranks(scores: Tensor, good_index: Tensor, valid: Tensor, counts: Tensor, junk: Tensor) -> Tensor:
    """0-based ranks (junk removed) of each query's good items, best first: [Q, n_max] float64, +inf padded.

    Rank of the i-th best good item = i + the number of other non-junk items scoring >= it. One
    searchsorted per row against the few good scores sorted ascending tells every gallery item how many good
    items it outranks or ties; a histogram of that count, with the good and junk items' own entries taken
    out, gives the items above each good item.
    """
    q, n_max = valid.shape
    good_scores = scores.gather(1, good_index).masked_fill(~valid, float("inf")).sort(dim=1).values
    bins = n_max + 1
    row_offsets = (torch.arange(q, dtype=torch.int32) * bins).unsqueeze(1)

    def histogram(values: Tensor, weights: Tensor | None = None) -> Tensor:
        beaten = torch.searchsorted(good_scores, values.contiguous(), right=True, out_int32=True)
        flat = (beaten + row_offsets).flatten()
        w = None if weights is None else weights.flatten().to(torch.float64)
        return torch.bincount(flat, weights=w, minlength=q * bins).view(q, bins).to(torch.int64)

    hist = histogram(scores) - histogram(good_scores, valid)
    if junk.any():
        hist -= histogram(scores[:, junk])
    # above[j] = items ranked above the good item at ascending position j = sum of hist[c] for c > j.
    above = hist.flip(1).cumsum(1).flip(1)[:, 1:]
    desc = (counts.unsqueeze(1) - 1 - torch.arange(n_max)).clamp(min=0)  # i-th best -> ascending position
    ranks = torch.arange(n_max).unsqueeze(0) + above.gather(1, desc)
    return ranks.double().masked_fill(~valid, float("inf"))


def _trapezoid_ap(ranks: Tensor, counts: Tensor) -> Tensor:
    """Baseline AP per query: sum_i (1/n) (P_old_i + P_i) / 2, P_i = (i+1)/(r_i+1), P_old_i = i/r_i or 1."""
    i = torch.arange(ranks.shape[1], dtype=torch.float64).unsqueeze(0)
    valid = torch.isfinite(ranks)
    r = ranks.masked_fill(~valid, 1.0)
    precision = (i + 1) / (r + 1)
    precision_old = torch.where(r > 0, i / r.clamp(min=1), torch.ones_like(r))
    terms = ((precision + precision_old) / 2).masked_fill(~valid, 0.0)
    return terms.sum(dim=1) / counts.clamp(min=1)


def check_gallery_protocol(gallery: str) -> GalleryProtocol:
    """`gallery` itself if it names a protocol; else a ValueError listing them."""
    if gallery not in GALLERY_PROTOCOLS:
        raise ValueError(f"unknown gallery protocol {gallery!r}; valid: {', '.join(GALLERY_PROTOCOLS)}")
    return gallery  # type: ignore[return-value]


def select_gallery(
    gallery: GalleryProtocol,
    query_labels: np.ndarray | Tensor,
    gallery_features: np.ndarray | Tensor,
    gallery_labels: np.ndarray | Tensor,
) -> tuple[Tensor, Tensor]:
    """The gallery (features, labels) a protocol ranks: all of it ("full"), or only the items whose label
    some query has ("query-only": distractor classes, and junk, are dropped, so R@top1's 1% is of what
    remains)."""
    gf, gl = _as_tensor(gallery_features, torch.float32), _as_tensor(gallery_labels, torch.int64)
    if check_gallery_protocol(gallery) == "full":
        return gf, gl
    if len(gf) != len(gl):
        raise ValueError("one label per feature row is required")
    keep = torch.isin(gl, _as_tensor(query_labels, torch.int64).unique())
    if not keep.any():
        raise ValueError("query-only gallery is empty: no gallery item has a query's label")
    return gf[keep], gl[keep]


def retrieval_metrics(
    query_features: np.ndarray | Tensor,
    query_labels: np.ndarray | Tensor,
    gallery_features: np.ndarray | Tensor,
    gallery_labels: np.ndarray | Tensor,
    *,
    gallery: GalleryProtocol = "full",
) -> dict[str, float]:
    """Recall@1/5/10, Recall@top1% and mean AP in percent, by the University-1652 protocol.

    Features are L2-normalised descriptors (score = dot product). A gallery label of -1 is junk and removed
    from the ranking; distractors stay in it unless `gallery="query-only"` drops them first
    (`select_gallery`). A query without any good gallery item counts as a miss (AP 0) in the means, as in
    the baseline.
    """
    gf, gl = select_gallery(gallery, query_labels, gallery_features, gallery_labels)
    qf, ql = _as_tensor(query_features, torch.float32), _as_tensor(query_labels, torch.int64)
    if qf.ndim != 2 or gf.ndim != 2 or qf.shape[1] != gf.shape[1]:
        raise ValueError(f"feature shapes {tuple(qf.shape)} and {tuple(gf.shape)} are not [Q, D] and [G, D]")
    if len(ql) != len(qf) or len(gl) != len(gf):
        raise ValueError("one label per feature row is required")
    if len(qf) == 0 or len(gf) == 0:
        raise ValueError("need at least one query and one gallery item")
    cutoffs = torch.tensor([0, 4, 9, top1_percent_index(len(gf))], dtype=torch.float64)
    hits = torch.zeros(len(cutoffs), dtype=torch.float64)
    ap_sum = 0.0
    junk = gl == -1
    good_items = _GoodItems(gl)
    step = max(1, CHUNK_ELEMENTS // max(len(gf), 1))
    for start in range(0, len(qf), step):
        scores = qf[start : start + step] @ gf.T
        good_index, valid, counts = good_items.indices(ql[start : start + step])
        ranks = _good_ranks(scores, good_index, valid, counts, junk)
        hits += (ranks[:, :1] <= cutoffs).sum(dim=0)  # first good rank within each cutoff; inf never is
        ap_sum += float(_trapezoid_ap(ranks, counts).sum())
    values = torch.cat([hits, torch.tensor([ap_sum], dtype=torch.float64)]) * (100.0 / max(len(qf), 1))
    return dict(zip(METRIC_KEYS, values.tolist(), strict=True))


def reference_retrieval_metrics(
    query_features: np.ndarray,
    query_labels: np.ndarray,
    gallery_features: np.ndarray,
    gallery_labels: np.ndarray,
) -> dict[str, float]:
    """The baseline's per-query formulation, kept as the executable specification that tests and benchmarks
    compare `retrieval_metrics` against. Ties are broken against good items, as there."""
    qf, gf = np.asarray(query_features, np.float32), np.asarray(gallery_features, np.float32)
    ql, gl = np.asarray(query_labels), np.asarray(gallery_labels)
    top1 = top1_percent_index(len(gf))
    cmc = np.zeros(max(len(gf), 10, top1 + 1))  # a gallery under 10 items still has an R@10
    ap_total = 0.0
    for q in range(len(qf)):
        scores = gf @ qf[q]
        good_flags = gl == ql[q]
        order = np.lexsort((good_flags, -scores))  # by score descending, good items last among ties
        order = order[gl[order] != -1]
        good_ranks = np.flatnonzero(gl[order] == ql[q])
        if len(good_ranks) == 0:
            continue
        cmc[good_ranks[0] :] += 1
        n = len(good_ranks)
        for i, r in enumerate(good_ranks):
            precision_old = i / r if r > 0 else 1.0
            ap_total += (precision_old + (i + 1) / (r + 1)) / 2 / n
    values = [cmc[0], cmc[4], cmc[9], cmc[top1], ap_total]
    return {k: 100.0 * v / len(qf) for k, v in zip(METRIC_KEYS, values, strict=True)}


# --- descriptor extraction and evaluation of a model --------------------------------------------------------


def extract_descriptors(
    model: torch.nn.Module,
    loader: torch.utils.data.DataLoader,
    device: torch.device,
    desc: str = "describe",
    flip: bool = True,
) -> tuple[Tensor, Tensor]:
    """Descriptors and labels of every item of a (image, label) loader, with a progress bar."""
    from tqdm import tqdm

    model.eval()
    features, labels = [], []
    for images, batch_labels in tqdm(loader, desc=desc, unit="batch", leave=False, file=sys.stderr):
        features.append(model.describe(images.to(device, non_blocking=True), flip=flip).cpu())
        labels.append(torch.as_tensor(batch_labels))
    return torch.cat(features), torch.cat(labels)


def describe_dataset(
    model: torch.nn.Module,
    dataset: torch.utils.data.Dataset,
    batch_size: int = 64,
    workers: int = 2,
    flip: bool = True,
    desc: str = "describe",
) -> tuple[Tensor, Tensor]:
    """`extract_descriptors` of an (image, label) dataset, batched on the model's device."""
    device = next(model.parameters()).device
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, num_workers=workers, pin_memory=device.type == "cuda",
        worker_init_fn=worker_init_for(device),
    )  # fmt: skip
    return extract_descriptors(model, loader, device, desc=desc, flip=flip)


DIRECTIONS = {
    "drone->satellite": ("query_drone", "gallery_satellite"),
    "satellite->drone": ("query_satellite", "gallery_drone"),
}


def top1_indices(query_features: Tensor, gallery_features: Tensor) -> Tensor:
    """Index of the best-scoring gallery item per query (chunked like `retrieval_metrics`)."""
    step = max(1, CHUNK_ELEMENTS // max(len(gallery_features), 1))
    return torch.cat(
        [
            (query_features[start : start + step] @ gallery_features.T).argmax(dim=1)
            for start in range(0, len(query_features), step)
        ]
    )


def localization_errors(
    query_features: Tensor,
    query_labels: Tensor,
    gallery_features: Tensor,
    gallery_labels: Tensor,
    geotags: dict[int, Geotag],
) -> dict[str, float | int]:
    """`model.metres.metre_errors` between each query's true location and its top-1 gallery location."""
    top1 = gallery_labels[top1_indices(query_features.float(), gallery_features.float())]
    truth, found = positions(geotags, query_labels.numpy()), positions(geotags, top1.numpy())
    return metre_errors(found, truth)


def evaluate_direction(
    query: tuple[Tensor, Tensor],
    gallery: tuple[Tensor, Tensor],
    protocol: GalleryProtocol = "full",
    geotags: dict[int, Geotag] | None = None,
) -> dict[str, float | int | str]:
    """One direction's metrics on (descriptors, labels) pairs, with the protocol and the sizes it ranked
    (`gallery`, `queries`, `gallery_size`); with geotags, metre errors of the top-1 in that same gallery."""
    gallery_features, gallery_labels = select_gallery(protocol, query[1], *gallery)
    result: dict[str, float | int | str] = dict(retrieval_metrics(*query, gallery_features, gallery_labels))
    result |= {"gallery": protocol, "queries": len(query[1]), "gallery_size": len(gallery_labels)}
    if geotags is not None:
        result |= localization_errors(*query, gallery_features, gallery_labels, geotags)
    return result


def evaluate_model(
    model: torch.nn.Module,
    data_root: str | Path,
    batch_size: int = 64,
    workers: int = 2,
    flip: bool = True,
    geotags: dict[int, Geotag] | None = None,
    gallery: GalleryProtocol = "full",
) -> dict[str, dict[str, float | int | str]]:
    """Both retrieval directions of a model on a University-1652-layout test root, each ranked against the
    `gallery` protocol's gallery; with geotags, the drone->satellite direction also gets metre-level errors.
    Besides the metrics each direction says `gallery` (the protocol), `queries` and `gallery_size`."""
    from model.data import University1652Test
    from model.errors import DatasetError
    from model.transforms import EvalTransform

    check_gallery_protocol(gallery)  # before any inference
    transform = EvalTransform.for_model(model.config)  # the input the checkpoint was trained on
    splits = {
        split: University1652Test(data_root, split, transform=transform)
        for pair in DIRECTIONS.values()
        for split in pair
    }  # opened up front: a missing split fails before any inference
    descriptors = {
        split: describe_dataset(model, dataset, batch_size, workers, flip, desc=split)
        for split, dataset in splits.items()
    }
    results = {}
    for name, (query, target) in DIRECTIONS.items():
        if gallery == "query-only" and not torch.isin(descriptors[target][1], descriptors[query][1]).any():
            raise DatasetError(f"{data_root}: no {target} building is among the {query} buildings")
        tags = geotags if name == "drone->satellite" else None
        results[name] = evaluate_direction(descriptors[query], descriptors[target], gallery, tags)
    return results


def evaluate_checkpoint(
    checkpoint: str | Path,
    data_root: str | Path,
    batch_size: int = 64,
    workers: int = 2,
    device: str = "auto",
    flip: bool = True,
    geotags: str | Path | None = None,
    gallery: GalleryProtocol = "full",
) -> dict[str, dict[str, float | int | str]]:
    """`evaluate_model` for a checkpoint file (and a geotag table path)."""
    from model.checkpoint import load_checkpoint
    from model.runtime import resolve_device

    check_gallery_protocol(gallery)
    tags = read_geotags(geotags) if geotags else None  # read first: a bad table fails before inference
    model = load_checkpoint(checkpoint, resolve_device(device))
    return evaluate_model(model, data_root, batch_size, workers, flip, tags, gallery)
