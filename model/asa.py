"""Adaptive Semantic Aggregation (the paper's §3.3) and the two hard-partition baselines of its Table 2.

All three strategies share the first step: a 1-D "semantic" value per patch, Q_i = mean_d P_i^d (eq. 4).
Discrete choices (k-means assignments, anchors, chunk membership) are made on Q without gradients; the part
features themselves are differentiable functions of the patch tokens. Everything is batched over images
and patches; the only Python loop is over k-means rounds.

Every operation has an ONNX form (`model.export`): sorted values come from `topk`, stable orders from
pairwise comparisons (ONNX has no stable sort), and the k-means can run a fixed number of rounds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

import torch
from torch import Tensor, nn

Strategy = Literal["soft", "kmeans-hard", "uniform"]
STRATEGIES: tuple[str, ...] = get_args(Strategy)


def check_strategy(strategy: str) -> None:
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown ASA strategy {strategy!r}; choose one of {STRATEGIES}")


def semantic_values(tokens: Tensor) -> Tensor:
    """Q = channel mean per patch (eq. 4): [B, N, D] -> [B, N]."""
    return tokens.mean(dim=-1)


def initial_centres(q: Tensor, num_parts: int) -> Tensor:
    """Eq. 5: centre k (k = 1..K) is Q at 0-based position floor((2k-1)N / 2K) of Q sorted descending."""
    n = q.shape[1]
    positions = [(2 * k - 1) * n // (2 * num_parts) for k in range(1, num_parts + 1)]
    # The largest values in descending order are exactly the head of the sorted Q (ties give equal values).
    return q.topk(positions[-1] + 1, dim=1).values[:, positions]


def stable_descending_rank(values: Tensor) -> Tensor:
    """Rank of each entry of [B, M] in a stable descending sort: the number of larger entries plus the
    number of equal ones before it ([B, M], 0 = largest). Pairwise, so O(M^2) per row: M is K or N."""
    larger = values.unsqueeze(1) > values.unsqueeze(2)  # [b, i, j]: v_j > v_i
    equal_before = (values.unsqueeze(1) == values.unsqueeze(2)).tril(diagonal=-1)  # v_j == v_i, j < i
    return (larger | equal_before).sum(dim=2)


# Distances within this fraction of an image's largest |Q| count as ties. Ties are structural, not rare: a
# cluster of two patches has its centre at their midpoint, and rounding noise (batch size, device, kernel)
# would otherwise pick the anchor. Treating them as ties makes "lowest index wins" reproducible.
TIE_TOLERANCE = 1e-5


def first_argmin(distances: Tensor, scale: Tensor, dim: int) -> Tensor:
    """Index of the minimum along `dim`; values within TIE_TOLERANCE * scale of it tie, the first one wins."""
    best = distances.min(dim=dim, keepdim=True).values
    within = distances <= best + TIE_TOLERANCE * scale
    return within.to(torch.uint8).argmax(dim=dim)  # argmax returns the first maximal index


def tie_scale(q: Tensor) -> Tensor:
    """Per-image magnitude of Q ([B, 1, 1]) that tie tolerances are relative to."""
    return q.abs().amax(dim=1).view(-1, 1, 1)


def nearest_centre(q: Tensor, centres: Tensor) -> Tensor:
    """Index of the nearest centre per patch ([B, N]); a tie goes to the lower k."""
    return first_argmin((q.unsqueeze(2) - centres.unsqueeze(1)).abs(), tie_scale(q), dim=2)


def kmeans_1d(
    q: Tensor, num_parts: int, iters: int = 50, until_converged: bool = True
) -> tuple[Tensor, Tensor]:
    """Lloyd's k-means on the 1-D values q [B, N] from the eq. 5 initialisation.

    Returns (centres [B, K], assignment [B, N]). A round updates every centre to the mean of its members (an
    empty cluster keeps its centre) and reassigns; rounds stop when no image's assignment changes or after
    `iters` rounds. An image that has converged is a fixed point, so iterating the batch together gives
    each image exactly its own result, and so does running all `iters` rounds (`until_converged=False`,
    a graph without data-dependent control flow, as ONNX export needs).
    """
    centres = initial_centres(q, num_parts)
    assign = nearest_centre(q, centres)
    ones = torch.ones_like(q)
    for _ in range(iters):
        counts = torch.zeros_like(centres).scatter_add_(1, assign, ones)
        sums = torch.zeros_like(centres).scatter_add_(1, assign, q)
        centres = torch.where(counts > 0, sums / counts.clamp(min=1), centres)
        new_assign = nearest_centre(q, centres)
        if until_converged and torch.equal(new_assign, assign):
            break
        assign = new_assign
    return centres, assign


def order_by_centre(centres: Tensor, assign: Tensor) -> tuple[Tensor, Tensor]:
    """Renumber clusters so that part 0 has the highest centre (parts then correspond across images)."""
    rank_of_old = stable_descending_rank(centres)  # old k -> new k
    new_k = torch.arange(centres.shape[1], device=centres.device).view(1, -1, 1)
    order = (rank_of_old.unsqueeze(1) == new_k).to(torch.uint8).argmax(dim=2)  # new k -> old k
    return centres.gather(1, order), rank_of_old.gather(1, assign)


def anchor_indices(q: Tensor, centres: Tensor) -> Tensor:
    """Patch whose Q is closest to each centre ([B, K]); ties go to the lowest patch index."""
    return first_argmin((q.unsqueeze(1) - centres.unsqueeze(2)).abs(), tie_scale(q), dim=2)


def soft_attention(tokens: Tensor, anchors: Tensor, alpha: float, beta: float) -> Tensor:
    """Eq. 6-7: A[b, k, i] = alpha * cos(normalised ||P_i - P_anchor_k|| * pi/2) + beta, shape [B, K, N].

    Distances are min-max normalised per (image, part); where all distances are equal A = alpha + beta.
    """
    anchor_tokens = tokens.gather(1, anchors.unsqueeze(-1).expand(-1, -1, tokens.shape[-1]))  # [B, K, D]
    diff = tokens.unsqueeze(1) - anchor_tokens.unsqueeze(2)  # [B, K, N, D]
    # sqrt(x + 0) has an infinite gradient at 0 (the anchor itself); the clamp keeps gradients finite and
    # moves no distance above 1e-12.
    dist = diff.pow(2).sum(dim=-1).clamp(min=1e-24).sqrt()
    d_min = dist.min(dim=2, keepdim=True).values
    d_range = dist.max(dim=2, keepdim=True).values - d_min
    flat = d_range <= 0
    normalised = (dist - d_min) / torch.where(flat, torch.ones_like(d_range), d_range)
    attention = alpha * torch.cos(normalised * (math.pi / 2)) + beta
    return torch.where(flat, torch.full_like(attention, alpha + beta), attention)


def uniform_chunks(q: Tensor, num_parts: int) -> Tensor:
    """FSRA's partition: part of each patch when Q is sorted descending and cut into K chunks of floor(N/K),
    the last chunk taking the remainder ([B, N])."""
    n = q.shape[1]
    chunk = n // num_parts
    return (stable_descending_rank(q) // chunk).clamp(max=num_parts - 1)


@dataclass(frozen=True)
class PartMaps:
    """How ASA splits one batch of patches into parts: what `aggregate_parts` weighs and what
    `model.explain` draws. `weights[b, k]` sums to 1 over the patches."""

    semantic: Tensor  # [B, N] Q, the semantic value of each patch (eq. 4)
    assignment: Tensor  # [B, N] the part of each patch (k-means, or the uniform split)
    anchors: Tensor | None  # [B, K] each part's anchor patch (None for `uniform`)
    weights: Tensor  # [B, K, N] each part's weights over the patches: A_k (soft) or its membership


def part_maps(
    patches: Tensor,
    num_parts: int,
    strategy: Strategy = "soft",
    alpha: float = 1.0,
    beta: float = 0.0,
    iters: int = 50,
    until_converged: bool = True,
) -> PartMaps:
    """The part structure of float32 patch tokens [B, N, D] (see `aggregate_parts`)."""
    q = semantic_values(patches.detach())
    if strategy == "uniform":
        assign = uniform_chunks(q, num_parts)
        return _normalised(q, assign, None, _membership(assign, num_parts, patches.dtype))
    centres, assign = order_by_centre(*kmeans_1d(q, num_parts, iters, until_converged))
    anchors = anchor_indices(q, centres)
    if strategy == "kmeans-hard":
        weights = _membership(assign, num_parts, patches.dtype)
        empty = weights.sum(dim=2) == 0  # an empty cluster: its anchor patch alone
        weights = torch.where(
            empty.unsqueeze(-1), nn.functional.one_hot(anchors, q.shape[1]).to(weights.dtype), weights
        )
    else:
        weights = soft_attention(patches, anchors, alpha, beta)  # [B, K, N]
    return _normalised(q, assign, anchors, weights)


def _normalised(q: Tensor, assign: Tensor, anchors: Tensor | None, weights: Tensor) -> PartMaps:
    return PartMaps(q, assign, anchors, weights / weights.sum(dim=2, keepdim=True))


def _membership(assign: Tensor, num_parts: int, dtype: torch.dtype) -> Tensor:
    return nn.functional.one_hot(assign, num_parts).to(dtype).transpose(1, 2)  # [B, K, N]


def aggregate_parts(
    tokens: Tensor,
    num_parts: int,
    strategy: Strategy = "soft",
    alpha: float = 1.0,
    beta: float = 0.0,
    iters: int = 50,
    until_converged: bool = True,
) -> Tensor:
    """Aggregate patch tokens [B, N, D] (no CLS) into part features [B, K, D].

    `soft` is ASA (eq. 4-8), `kmeans-hard` averages each k-means cluster (an empty cluster gives its anchor
    patch), `uniform` is FSRA's sorted equal-size split. Parts are ordered so that part 0 holds the highest
    semantic values, matching part k across views. `iters` / `until_converged`: see `kmeans_1d`. Computed
    in at least float32 (fp16 squared distances overflow and min-max ratios lose precision), returned in
    the input dtype.
    """
    check_strategy(strategy)
    n = tokens.shape[1]
    if not 1 <= num_parts <= n:
        raise ValueError(f"num_parts must be in 1..{n} (the number of patches), got {num_parts}")
    with torch.autocast(device_type=tokens.device.type, enabled=False):
        patches = tokens.to(torch.promote_types(tokens.dtype, torch.float32))
        maps = part_maps(patches, num_parts, strategy, alpha, beta, iters, until_converged)
        return torch.einsum("bkn,bnd->bkd", maps.weights, patches).to(tokens.dtype)


class AdaptiveSemanticAggregation(nn.Module):
    """`aggregate_parts` as a module holding its hyper-parameters (it has no weights)."""

    def __init__(
        self,
        num_parts: int,
        strategy: Strategy = "soft",
        alpha: float = 1.0,
        beta: float = 0.0,
        iters: int = 50,
    ) -> None:
        super().__init__()
        check_strategy(strategy)  # at construction, not at the first forward
        self.num_parts, self.strategy, self.alpha, self.beta, self.iters = (
            num_parts,
            strategy,
            alpha,
            beta,
            iters,
        )
        self.until_converged = True  # False: always `iters` k-means rounds (the exported graph's form)

    def forward(self, tokens: Tensor) -> Tensor:
        return aggregate_parts(
            tokens, self.num_parts, self.strategy, self.alpha, self.beta, self.iters, self.until_converged
        )

    def extra_repr(self) -> str:
        return f"num_parts={self.num_parts}, strategy={self.strategy}, alpha={self.alpha}, beta={self.beta}"
