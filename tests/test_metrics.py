"""`retrieval_metrics` against the protocol's reference values and the per-query formulation."""

import numpy as np
import pytest
import torch

from model.evaluate import (
    METRIC_KEYS,
    reference_retrieval_metrics,
    retrieval_metrics,
    select_gallery,
    top1_percent_index,
)


def ranked_gallery(good_ranks: list[int], size: int = 12):
    """One query (label 1) and a gallery whose scores put the good items exactly at `good_ranks`."""
    scores = np.linspace(1.0, 0.0, size)  # gallery index i has 0-based rank i
    labels = np.full(size, 0)
    labels[good_ranks] = 1
    # 2-d unit features reproducing those scores against the query (1, 0).
    angles = np.arccos(scores * 0.999)
    gallery = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return np.array([[1.0, 0.0]]), np.array([1]), gallery, labels


@pytest.mark.parametrize(
    ("good_ranks", "expected_ap"),
    [
        ([0], 1.0),
        ([1], 0.25),
        ([2], 1 / 6),
        ([4], 0.1),
        ([9], 0.05),
        ([0, 2], 0.791667),
        ([1, 3, 4], 0.405556),
    ],
)
def test_reference_ap_values(good_ranks, expected_ap):
    result = retrieval_metrics(*ranked_gallery(good_ranks))
    assert result["AP"] == pytest.approx(100 * expected_ap, abs=1e-4)
    assert result["R@1"] == (100.0 if good_ranks[0] == 0 else 0.0)
    assert result["R@5"] == (100.0 if good_ranks[0] < 5 else 0.0)
    assert result["R@10"] == (100.0 if good_ranks[0] < 10 else 0.0)


def test_top1_percent_index_matches_university1652_sizes():
    assert top1_percent_index(951) == 10
    assert top1_percent_index(51355) == 514


def test_recall_at_top1_percent_uses_cmc_at_round_one_percent():
    # 951 gallery items: R@top1% = CMC[10], so a first hit at rank 10 counts and one at rank 11 does not.
    for first_hit, expected in ((10, 100.0), (11, 0.0)):
        result = retrieval_metrics(*ranked_gallery([first_hit], size=951))
        assert result["R@top1"] == expected
        assert result["R@10"] == 0.0


def random_problem(rng, queries, gallery, dim, classes, junk_share=0.0, per_class=1):
    gallery_labels = rng.integers(0, classes, gallery)
    gallery_labels[rng.random(gallery) < junk_share] = -1
    query_labels = rng.integers(0, classes + 3, queries)  # some queries have no good item at all
    centres = rng.normal(size=(classes + 3, dim))
    qf = centres[query_labels] + rng.normal(size=(queries, dim)) * 1.5
    gf = centres[np.maximum(gallery_labels, 0)] + rng.normal(size=(gallery, dim)) * 1.5
    qf /= np.linalg.norm(qf, axis=1, keepdims=True)
    gf /= np.linalg.norm(gf, axis=1, keepdims=True)
    return qf.astype(np.float32), query_labels, gf.astype(np.float32), gallery_labels


@pytest.mark.parametrize(
    ("queries", "gallery", "classes", "junk"),
    [
        (300, 40, 40, 0.0),  # one positive per query (drone -> satellite shape)
        (30, 900, 30, 0.0),  # many positives per query (satellite -> drone shape)
        (120, 500, 25, 0.2),
    ],  # junk labels
)
def test_matches_per_query_reference(queries, gallery, classes, junk):
    rng = np.random.default_rng(queries + gallery)
    problem = random_problem(rng, queries, gallery, 24, classes, junk)
    fast, slow = retrieval_metrics(*problem), reference_retrieval_metrics(*problem)
    assert set(fast) == set(METRIC_KEYS)
    for key in METRIC_KEYS:
        assert fast[key] == pytest.approx(slow[key], abs=1e-9), key
    assert 0 < fast["R@1"] < 100  # a non-trivial problem


def test_chunking_does_not_change_results(monkeypatch):
    rng = np.random.default_rng(7)
    problem = random_problem(rng, 200, 300, 16, 20, 0.1)
    whole = retrieval_metrics(*problem)
    monkeypatch.setattr("model.evaluate.CHUNK_ELEMENTS", 700)  # two queries per chunk
    assert retrieval_metrics(*problem) == pytest.approx(whole, abs=1e-12)


def test_accepts_torch_tensors():
    rng = np.random.default_rng(8)
    problem = random_problem(rng, 50, 60, 8, 10)
    as_torch = [torch.from_numpy(np.asarray(x)) for x in problem]
    assert retrieval_metrics(*as_torch) == pytest.approx(retrieval_metrics(*problem), abs=1e-12)


def test_junk_items_are_removed_from_the_ranking():
    # The good item sits at rank 2 behind two junk items: with junk removed it is rank 0.
    qf, ql, gf, gl = ranked_gallery([2], size=10)
    gl[:2] = -1
    result = retrieval_metrics(qf, ql, gf, gl)
    assert result["R@1"] == 100.0 and result["AP"] == pytest.approx(100.0)


def test_distractors_stay_in_the_ranking():
    # Label 7 belongs to no query: a distractor above the good item still pushes it down.
    qf, ql, gf, gl = ranked_gallery([1], size=10)
    gl[0] = 7
    assert retrieval_metrics(qf, ql, gf, gl)["R@1"] == 0.0


def test_ties_count_against_the_good_item():
    features = np.ones((4, 8), dtype=np.float32) / np.sqrt(8)  # a collapsed model: every score is equal
    result = retrieval_metrics(features, [0, 1, 2, 3], features, [0, 1, 2, 3])
    assert result["R@1"] == 0.0
    assert result == pytest.approx(
        reference_retrieval_metrics(features, [0, 1, 2, 3], features, [0, 1, 2, 3])
    )


def test_query_without_good_item_counts_as_miss():
    qf, _, gf, gl = ranked_gallery([0], size=5)
    two_queries = (np.concatenate([qf, qf]), np.array([1, 99]), gf, gl)
    result = retrieval_metrics(*two_queries)
    assert result["R@1"] == 50.0 and result["AP"] == pytest.approx(50.0)


def test_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="shapes"):
        retrieval_metrics(np.zeros((2, 3)), [0, 1], np.zeros((2, 4)), [0, 1])
    with pytest.raises(ValueError, match="label"):
        retrieval_metrics(np.zeros((2, 3)), [0], np.zeros((2, 3)), [0, 1])


# --- gallery protocols -----------------------------------------------------------------------------------


def with_distractors(rng, queries, per_class, classes=10, distractors=10, dim=16):
    """Queries of `classes` classes and a gallery of those classes plus `distractors` classes no query
    has, each a near twin of a query class: the distractors are the only confusers there are."""
    centres = rng.normal(size=(classes, dim))
    twins = centres[rng.integers(0, classes, distractors)] + rng.normal(size=(distractors, dim)) * 0.3
    query_labels = rng.integers(0, classes, queries)
    gallery_labels = np.repeat(np.arange(classes + distractors), per_class)
    all_centres = np.concatenate([centres, twins])
    qf = centres[query_labels] + rng.normal(size=(queries, dim)) * 0.6
    gf = all_centres[gallery_labels] + rng.normal(size=(len(gallery_labels), dim)) * 0.6
    qf /= np.linalg.norm(qf, axis=1, keepdims=True)
    gf /= np.linalg.norm(gf, axis=1, keepdims=True)
    return qf.astype(np.float32), query_labels, gf.astype(np.float32), gallery_labels


@pytest.mark.parametrize("per_class", [1, 6])  # drone -> satellite and satellite -> drone shapes
def test_query_only_is_the_gallery_that_never_had_the_distractors(per_class):
    qf, ql, gf, gl = with_distractors(np.random.default_rng(per_class), 200, per_class)
    without = gl < 10  # what a gallery built without the distractor classes would hold
    query_only = retrieval_metrics(qf, ql, gf, gl, gallery="query-only")
    assert query_only == retrieval_metrics(qf, ql, gf[without], gl[without])
    assert query_only == pytest.approx(
        reference_retrieval_metrics(qf, ql, gf[without], gl[without]), abs=1e-9
    )
    full = retrieval_metrics(qf, ql, gf, gl)
    assert full == retrieval_metrics(qf, ql, gf, gl, gallery="full")  # the default is the full gallery
    assert query_only["R@1"] > full["R@1"] and query_only["AP"] > full["AP"]  # the twins took some rank 1s


@pytest.mark.parametrize("seed", range(3))
def test_dropping_distractors_never_lowers_recall(seed):
    # Queries of 40 classes against a gallery of 25: the other gallery classes are distractors.
    qf, ql, gf, gl = random_problem(np.random.default_rng(seed), 150, 400, 12, 40)
    ql = ql % 25
    full, query_only = (
        retrieval_metrics(qf, ql, gf, gl),
        retrieval_metrics(qf, ql, gf, gl, gallery="query-only"),
    )
    assert all(query_only[k] >= full[k] for k in ("R@1", "R@5", "R@10", "AP")), (full, query_only)


def test_select_gallery_keeps_only_query_classes():
    features = np.eye(5, dtype=np.float32)
    labels = np.array([3, -1, 7, 3, 9])
    kept_features, kept_labels = select_gallery("query-only", [3, 9, 3], features, labels)
    assert kept_labels.tolist() == [3, 3, 9]  # junk and the distractor 7 dropped, order kept
    assert torch.equal(kept_features, torch.from_numpy(features[[0, 3, 4]]))
    full_features, full_labels = select_gallery("full", [3], features, labels)
    assert full_labels.tolist() == labels.tolist() and len(full_features) == 5


def test_unknown_or_empty_query_only_gallery_is_an_error():
    features = np.eye(3, dtype=np.float32)
    with pytest.raises(ValueError, match="query-only"):
        retrieval_metrics(features, [0, 1, 2], features, [0, 1, 2], gallery="distractor-free")
    with pytest.raises(ValueError, match="empty"):
        retrieval_metrics(features, [5, 6, 7], features, [0, 1, 2], gallery="query-only")
