"""ASA and the two hard-partition baselines on a worked example, plus batching, gradient and dtype checks."""

import math

import pytest
import torch

from model.asa import (
    aggregate_parts,
    anchor_indices,
    initial_centres,
    kmeans_1d,
    order_by_centre,
    stable_descending_rank,
)

# Six patches, D = 2, with dyadic values so every mean below is exact in float32.
# Q (channel means) = [0.75, 6, 0, 0.625, 1, 0.25].
PATCHES = [(1.5, 0.0), (6.0, 6.0), (0.0, 0.0), (0.0, 1.25), (2.0, 0.0), (0.5, 0.0)]


def close(actual: torch.Tensor, expected) -> None:
    torch.testing.assert_close(actual, torch.tensor(expected, dtype=actual.dtype), rtol=1e-5, atol=1e-6)


def example(dtype=torch.float32) -> torch.Tensor:
    return torch.tensor([PATCHES], dtype=dtype)


def mean_of(indices):
    return [sum(PATCHES[i][d] for i in indices) / len(indices) for d in range(2)]


def test_kmeans_worked_example():
    # Q sorted descending: 6, 1, 0.75, 0.625, 0.25, 0. Eq. 5 with N=6, K=2 picks positions 1 and 4 -> centres
    # 1 and 0.25. First assignment: 0.625 is 0.375 from both centres; the tie goes to k=1, so cluster 1 =
    # {6, 1, .75, .625} (mean 2.09375), cluster 2 = {.25, 0} (mean .125). Reassigning moves 1, .75, .625 to
    # cluster 2: {6} and {1, .75, .625, .25, 0} (mean .525), which is stable.
    q = example().mean(-1)
    centres, assign = kmeans_1d(q, 2, iters=50)
    close(centres, [[6.0, 0.525]])
    assert assign.tolist() == [[1, 0, 1, 1, 1, 1]]
    centres0, assign0 = kmeans_1d(q, 2, iters=0)
    assert centres0.tolist() == [[1.0, 0.25]]
    assert assign0.tolist() == [[0, 0, 1, 0, 0, 1]]  # the tie at 0.625 went to the lower k


def test_kmeans_hard_worked_example():
    parts = aggregate_parts(example(), 2, "kmeans-hard")
    close(parts[0], [[6.0, 6.0], mean_of([0, 2, 3, 4, 5])])  # = (0.8, 0.25)
    # With no k-means round the initial assignment (tie at 0.625 -> part 1) is used.
    parts0 = aggregate_parts(example(), 2, "kmeans-hard", iters=0)
    close(parts0[0], [mean_of([0, 1, 3, 4]), mean_of([2, 5])])


def test_uniform_worked_example():
    # FSRA: sorted descending P1 (6), P4 (1), P0 (.75) | P3 (.625), P5 (.25), P2 (0), chunks of floor(6/2).
    parts = aggregate_parts(example(), 2, "uniform")
    close(parts[0], [mean_of([1, 4, 0]), mean_of([3, 5, 2])])
    # N=7, K=2: chunks of 3 and 4 (the last chunk takes the remainder).
    seven = torch.tensor([[[7.0], [6.0], [5.0], [4.0], [3.0], [2.0], [1.0]]])
    close(aggregate_parts(seven, 2, "uniform")[0, :, 0], [6.0, 2.5])


def test_soft_worked_example():
    # Final centres 6 and .525 -> anchors: P1 (Q 6) and P3 (Q .625 is nearest to .525).
    anchors = [1, 3]
    expected = []
    for a in anchors:
        dist = [math.dist(p, PATCHES[a]) for p in PATCHES]
        lo, hi = min(dist), max(dist)
        att = [math.cos((d - lo) / (hi - lo) * math.pi / 2) for d in dist]  # alpha 1, beta 0
        expected.append(
            [sum(w * p[d] for w, p in zip(att, PATCHES, strict=True)) / sum(att) for d in range(2)]
        )
    parts = aggregate_parts(example(), 2, "soft")
    close(parts[0], expected)
    # alpha and beta enter as alpha*cos(.)+beta.
    a = anchors[0]
    dist = [math.dist(p, PATCHES[a]) for p in PATCHES]
    att = [2.0 * math.cos(d / max(dist) * math.pi / 2) + 0.5 for d in dist]
    part0 = [sum(w * p[d] for w, p in zip(att, PATCHES, strict=True)) / sum(att) for d in range(2)]
    close(aggregate_parts(example(), 2, "soft", alpha=2.0, beta=0.5)[0, 0], part0)


def test_anchor_tie_goes_to_lowest_patch_and_empty_cluster_keeps_centre():
    # Q = [1, 0, 1, 1], K = 3: eq. 5 picks sorted positions 0, 2, 3 -> centres 1, 1, 0. Every Q=1 patch ties
    # between clusters 1 and 2 and goes to cluster 1; cluster 2 stays empty with centre 1, and its anchor is
    # the lowest-index patch with Q = 1 (patch 0), which kmeans-hard returns for the empty part.
    tokens = torch.tensor([[[1.0, 1.0], [0.0, 0.0], [2.0, 0.0], [0.5, 1.5]]])
    centres, assign = order_by_centre(*kmeans_1d(tokens.mean(-1), 3))
    assert centres.tolist() == [[1.0, 1.0, 0.0]]
    assert assign.tolist() == [[0, 2, 0, 0]]
    parts = aggregate_parts(tokens, 3, "kmeans-hard")[0]
    close(parts, [[7 / 6, 5 / 6], [1.0, 1.0], [0.0, 0.0]])


def test_parts_are_ordered_by_centre_highest_first():
    torch.manual_seed(0)
    tokens = torch.randn(5, 49, 8)
    for strategy in ("kmeans-hard", "uniform"):
        parts = aggregate_parts(tokens, 4, strategy)
        means = parts.mean(-1)  # a hard part's channel mean is the mean Q of its members
        assert (means[:, :-1] >= means[:, 1:]).all(), strategy


@pytest.mark.parametrize("strategy", ["soft", "kmeans-hard", "uniform"])
def test_batched_equals_per_image_and_is_deterministic(strategy):
    torch.manual_seed(1)
    tokens = torch.randn(6, 64, 16) * torch.linspace(0.1, 3, 6).view(6, 1, 1)
    batched = aggregate_parts(tokens, 3, strategy)
    singles = torch.cat([aggregate_parts(t.unsqueeze(0), 3, strategy) for t in tokens])
    torch.testing.assert_close(batched, singles, rtol=1e-5, atol=1e-6)
    assert torch.equal(batched, aggregate_parts(tokens, 3, strategy))


@pytest.mark.parametrize("strategy", ["soft", "kmeans-hard", "uniform"])
@pytest.mark.parametrize("k", range(1, 9))
def test_shapes_for_every_k(strategy, k):
    tokens = torch.randn(2, 16, 12)
    parts = aggregate_parts(tokens, k, strategy)
    assert parts.shape == (2, k, 12)
    assert torch.isfinite(parts).all()


@pytest.mark.parametrize("strategy", ["soft", "kmeans-hard", "uniform"])
def test_n_equal_k_and_constant_inputs(strategy):
    tokens = torch.randn(3, 4, 5)
    parts = aggregate_parts(tokens, 4, strategy)
    assert parts.shape == (3, 4, 5) and torch.isfinite(parts).all()
    constant = torch.full((2, 16, 6), 0.3)
    torch.testing.assert_close(aggregate_parts(constant, 3, strategy), torch.full((2, 3, 6), 0.3))


def test_k1_soft_is_attention_weighted_not_plain_mean():
    tokens = torch.randn(2, 16, 6)
    parts = aggregate_parts(tokens, 1, "soft")
    assert not torch.allclose(parts[:, 0], tokens.mean(1))
    torch.testing.assert_close(aggregate_parts(tokens, 1, "uniform")[:, 0], tokens.mean(1))


@pytest.mark.parametrize("strategy", ["soft", "kmeans-hard", "uniform"])
def test_gradients_flow_into_tokens(strategy):
    tokens = torch.randn(2, 25, 6, requires_grad=True)
    aggregate_parts(tokens, 2, strategy).square().sum().backward()
    assert torch.isfinite(tokens.grad).all()
    assert (tokens.grad.abs().sum(-1) > 0).float().mean() > 0.5  # most patches receive gradient


def test_soft_gradient_matches_finite_differences():
    torch.manual_seed(3)
    tokens = torch.randn(2, 10, 4, dtype=torch.float64, requires_grad=True)
    # Generic inputs: a small perturbation changes no discrete choice, so the function is smooth there.
    assert torch.autograd.gradcheck(lambda t: aggregate_parts(t, 2, "soft"), (tokens,), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("strategy", ["soft", "kmeans-hard", "uniform"])
def test_half_precision_inputs_do_not_overflow(dtype, strategy):
    torch.manual_seed(4)
    reference = torch.randn(2, 64, 384) * 40  # squared distances ~1e6: inf in float16
    low = reference.to(dtype)
    parts = aggregate_parts(low, 2, strategy)
    assert parts.dtype == dtype and torch.isfinite(parts).all()
    torch.testing.assert_close(parts.float(), aggregate_parts(low.float(), 2, strategy), rtol=1e-2, atol=0.05)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.isfinite(aggregate_parts(low, 2, strategy)).all()


def test_rejects_bad_arguments():
    with pytest.raises(ValueError, match="strategy"):
        aggregate_parts(torch.randn(1, 4, 2), 2, "median")
    with pytest.raises(ValueError, match="num_parts"):
        aggregate_parts(torch.randn(1, 4, 2), 5)


def test_two_member_cluster_anchor_tie_is_resolved_by_index_despite_rounding():
    # The centre of a two-patch cluster is their midpoint, so both patches tie for the anchor; in float32
    # the computed distances differ by rounding. The lower patch index must win every time.
    torch.manual_seed(5)
    q = torch.rand(1000, 2)
    centre = q.mean(dim=1, keepdim=True)
    assert (anchor_indices(q, centre) == 0).all()
    raw = (q - centre).abs().argmin(dim=1)
    assert (raw == 1).any()  # plain argmin would be decided by rounding


def test_stable_descending_rank_is_a_stable_sort_with_ties():
    values = torch.tensor([[0.5, 2.0, 0.5, -1.0, 2.0, 0.5], [3.0, 3.0, 3.0, 3.0, 3.0, 3.0]])
    expected = values.argsort(dim=1, descending=True, stable=True).argsort(dim=1)
    assert torch.equal(stable_descending_rank(values), expected)
    assert stable_descending_rank(values)[0].tolist() == [2, 0, 3, 5, 1, 4]  # equal values keep their order
    rough = torch.randint(0, 5, (8, 40)).float()  # many ties
    assert torch.equal(
        stable_descending_rank(rough), rough.argsort(dim=1, descending=True, stable=True).argsort(dim=1)
    )


def test_initial_centres_are_the_sorted_values_at_eq5_positions():
    q = torch.randn(4, 64)
    ranked = q.sort(dim=1, descending=True).values
    assert torch.equal(initial_centres(q, 3), ranked[:, [10, 32, 53]])  # floor((2k-1) * 64 / 6)


@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_fixed_rounds_equal_rounds_until_converged(k):
    """The exported graph runs every round (no data-dependent stop): a converged assignment is a fixed
    point, so 200 fixed rounds give what stopping at convergence (within 50) gives, on clustered and on
    structureless Q."""
    generator = torch.Generator().manual_seed(k)
    clustered = torch.cat([torch.randn(16, 30, generator=generator) * 0.1 + c for c in (-2.0, 0.0, 3.0)], 1)
    for q in (clustered, torch.randn(16, 400, generator=generator)):
        converged = kmeans_1d(q, k, iters=50)
        fixed = kmeans_1d(q, k, iters=200, until_converged=False)
        assert torch.equal(converged[1], fixed[1]) and torch.equal(converged[0], fixed[0])


def test_one_round_is_not_enough_on_unclustered_values():
    """The fixed-rounds test above could fail: stopping early changes some assignments."""
    q = torch.randn(64, 400, generator=torch.Generator().manual_seed(0))
    assert not torch.equal(kmeans_1d(q, 3, iters=1)[1], kmeans_1d(q, 3, iters=50)[1])
