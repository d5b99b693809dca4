"""locate.grid: the grid filter on scripted score sequences (outliers, a gap, smoothing, boundedness)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from locate.grid import MotionModel, NeighbourGrid, TrackFilter, Transition, point_evidence, smooth

STRIDE, SPEED, DT = 35.0, 10.0, 3.0
GRID = np.arange(-490, 491, STRIDE)
POSITIONS = np.stack([v.ravel() for v in np.meshgrid(GRID, GRID)], axis=1)  # 29 x 29 states
TEMPERATURE = 0.02
MOTION = MotionModel(max_speed_m_s=15.0, sigma_m=25.0)


def truth_path(frames: int) -> np.ndarray:
    """A turning path at SPEED, a frame every DT seconds: a circle of 300 m radius inside the grid."""
    heading = np.cumsum(np.full(frames, 0.1))
    steps = SPEED * DT * np.stack([np.sin(heading), np.cos(heading)], axis=1)
    return np.array([-300.0, 0.0]) + np.cumsum(steps, axis=0)


def scores_at(point: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Descriptor-like scores: a bump of ~60 m at `point` over a noisy floor."""
    d = np.linalg.norm(POSITIONS - point, axis=1)
    return 0.6 + 0.25 * np.exp(-((d / 60) ** 2)) + rng.normal(0, 0.02, len(POSITIONS))


def error(fix, point) -> float:
    return math.hypot(fix.east - point[0], fix.north - point[1])


def test_the_filter_beats_single_frames_and_ignores_outlier_frames():
    rng = np.random.default_rng(1)
    path = truth_path(40)
    outliers = {8, 17, 26}  # frames that look like somewhere 600 m away
    scores = [scores_at(p + (600.0 if t in outliers else 0.0), rng) for t, p in enumerate(path)]
    track = TrackFilter(POSITIONS, MOTION, TEMPERATURE)
    filtered = [error(track.step(s, DT), p) for s, p in zip(scores, path, strict=True)]
    single = [np.linalg.norm(POSITIONS[np.argmax(s)] - p) for s, p in zip(scores, path, strict=True)]
    assert max(single[t] for t in outliers) > 500  # the outlier frames alone are far off ...
    assert max(filtered[t] for t in outliers) < 60, [filtered[t] for t in outliers]  # ... the track is not
    assert np.median(filtered[3:]) < np.median(single[3:])
    assert abs(track.belief.sum() - 1) < 1e-9 and np.isfinite(track.belief).all()


def test_the_track_recovers_after_a_gap_and_after_a_wrong_start():
    rng = np.random.default_rng(2)
    path = truth_path(40)
    track = TrackFilter(POSITIONS, MOTION, TEMPERATURE)
    for t in range(3):  # a wrong start: three frames that look like elsewhere
        track.step(scores_at(path[t] + 500.0, rng), DT)
    errors = [error(track.step(scores_at(path[t], rng), DT), path[t]) for t in range(3, 20)]
    assert max(errors[3:]) < 60, errors  # recovered within three frames
    gap = 10  # no frames for 30 s
    errors = [error(track.step(scores_at(path[20 + gap], rng), DT * (gap + 1)), path[20 + gap])]
    errors += [error(track.step(scores_at(path[t], rng), DT), path[t]) for t in range(21 + gap, 40)]
    assert max(errors[2:]) < 60, errors


def test_smoothing_is_at_least_as_good_as_filtering_on_a_recorded_flight():
    rng = np.random.default_rng(3)
    path = truth_path(30)
    scores = [scores_at(p + (600.0 if t == 12 else 0.0), rng) for t, p in enumerate(path)]
    track = TrackFilter(POSITIONS, MOTION, TEMPERATURE)
    filtered = [error(track.step(s, DT), p) for s, p in zip(scores, path, strict=True)]
    fixes = smooth(POSITIONS, scores, [DT] * len(scores), MOTION, TEMPERATURE)
    smoothed = [error(f, p) for f, p in zip(fixes, path, strict=True)]
    assert len(fixes) == len(path)
    # both sit within a few metres of the truth on a 35 m grid: equal up to a metre of quantisation
    assert np.mean(smoothed) <= np.mean(filtered) + 1.0
    assert smoothed[12] < filtered[12]  # the frames after the wrong one correct it
    assert all(f.radius_m > 0 and 0 < f.confidence <= 1 for f in fixes)


def test_a_known_displacement_moves_the_belief_by_it():
    transition = Transition(POSITIONS, MotionModel(sigma_m=10.0, restart_p=0.0))
    belief = np.zeros(len(POSITIONS))
    start = np.argmin(np.linalg.norm(POSITIONS, axis=1))  # the state at the origin
    belief[start] = 1.0
    moved = transition.predict(belief, DT, displacement=(70.0, -35.0))
    assert moved.sum() == pytest.approx(1.0)
    assert POSITIONS[np.argmax(moved)] == pytest.approx([70.0, -35.0])
    pulled = transition.pull(moved, DT, displacement=(70.0, -35.0))
    assert np.argmax(pulled) == start  # the backward message points back to where it came from


def test_a_verified_fix_sharpens_an_ambiguous_track_and_a_false_one_does_not_pull_it():
    rng = np.random.default_rng(5)
    path = truth_path(30)
    flat = [0.6 + rng.normal(0, 0.02, len(POSITIONS)) for _ in path]  # frames that match nothing
    evidence = [None] * len(path)
    evidence[10] = point_evidence(POSITIONS, path[10], 15.0, MOTION.outlier_p)  # a verified frame
    fixes = smooth(POSITIONS, flat, [DT] * len(path), MOTION, TEMPERATURE, evidence=evidence)
    assert error(fixes[10], path[10]) < 20 and fixes[10].confidence > 0.5
    assert error(fixes[11], path[11]) < 40  # the fix informs its neighbours through the motion
    scores = [scores_at(p, rng) for p in path]  # a good track ...
    evidence = [None] * len(path)
    evidence[20] = point_evidence(POSITIONS, path[20] + 500.0, 15.0, MOTION.outlier_p)  # ... one false fix
    fixes = smooth(POSITIONS, scores, [DT] * len(path), MOTION, TEMPERATURE, evidence=evidence)
    assert error(fixes[20], path[20]) < 60


def test_live_filter_takes_evidence_and_predicts_the_next_frame():
    rng = np.random.default_rng(6)
    path = truth_path(12)
    track = TrackFilter(POSITIONS, MOTION, TEMPERATURE)
    for t in range(10):
        track.step(scores_at(path[t], rng), DT)
    ahead = track.predict(DT)
    assert error(ahead, path[10]) < 60 and ahead.radius_m > track.predict(0.0).radius_m
    sharp = point_evidence(POSITIONS, path[10], 15.0, MOTION.outlier_p)
    fix = track.step(0.6 + rng.normal(0, 0.02, len(POSITIONS)), DT, evidence=sharp)
    assert error(fix, path[10]) < 25


def test_the_sparse_transition_equals_the_dense_kernel_it_truncates():
    rng = np.random.default_rng(7)
    positions = rng.uniform(-400, 400, (300, 2))  # an irregular gallery
    motion = MotionModel(max_speed_m_s=12.0, sigma_m=20.0, restart_p=0.02)
    belief = rng.random(300)
    belief /= belief.sum()
    transition = Transition(positions, motion)
    # 3.5 s: the pairs of 3 s (the same radius) weighed again for its reach; 3 s again: weighed back
    for dt, move in ((3.0, None), (0.0, None), (3.5, None), (3.0, None), (5.0, (60.0, -30.0))):
        start = positions + (move if move is not None else 0.0)
        reach = 0.0 if move is not None else 12.0 * dt
        d = np.linalg.norm(start[:, None] - positions[None], axis=2)
        dense = np.exp(-0.5 * (np.maximum(d - reach, 0) / 20.0) ** 2)
        totals = dense.sum(axis=1)
        expected = 0.98 * (belief / totals) @ dense + 0.02 / 300
        pulled = 0.98 * (dense @ belief) / totals + 0.02 * belief.mean()
        got = transition.predict(belief, dt, move)
        assert got == pytest.approx(expected, rel=1e-4, abs=1e-9)
        assert got.sum() == pytest.approx(1.0)
        assert transition.pull(belief, dt, move) == pytest.approx(pulled, rel=1e-4, abs=1e-9)


def test_a_carried_transition_has_the_pairs_of_one_computed_afresh():
    rng = np.random.default_rng(3)
    old = rng.uniform(-500, 500, (400, 2))
    motion = MotionModel(max_speed_m_s=15.0, sigma_m=20.0)
    before = Transition(old, motion)
    belief = np.full(400, 1 / 400)
    for dt in (2.0, 6.0):  # two cached step lengths
        before.predict(belief, dt)
    kept = np.sort(rng.choice(400, 250, replace=False))  # the states still held, then 150 new ones
    positions = np.concatenate([old[kept], rng.uniform(-500, 500, (150, 2))])
    rows = np.concatenate([kept, np.full(150, -1)])
    carried, afresh = before.carried(positions, rows), Transition(positions, motion)
    probe = rng.random(400)
    assert carried.predict(probe, 2.0) == pytest.approx(afresh.predict(probe, 2.0), rel=1e-9)
    assert carried.predict(probe, 6.0) == pytest.approx(afresh.predict(probe, 6.0), rel=1e-9)
    assert carried._cache.keys() == afresh._cache.keys() and len(afresh._cache) == 2
    for ours, theirs in zip(carried._cache.values(), afresh._cache.values(), strict=True):
        pairs = [
            np.array(sorted(zip(*(a.tolist() for a in (p.rows, p.cols, p.d, p.weights)), strict=True)))
            for p in (ours, theirs)
        ]
        np.testing.assert_allclose(pairs[0], pairs[1])  # the same (from, to, distance, weight) pairs
        np.testing.assert_allclose(ours.totals, theirs.totals)


def test_neighbour_pairs_are_every_pair_within_the_radius_and_no_other():
    rng = np.random.default_rng(3)
    positions = rng.uniform(-800, 800, (600, 2))
    at_radius = positions[:5] + np.array([100.0, 0.0])  # exactly at the radius of a position
    queries = np.concatenate([rng.uniform(-900, 900, (150, 2)), at_radius])
    found = NeighbourGrid(positions, 100.0).pairs(queries)
    d = np.linalg.norm(queries[:, None] - positions[None], axis=2)
    rows, cols = np.nonzero(d <= 100.0)
    assert sorted(zip(found[0].tolist(), found[1].tolist(), strict=True)) == sorted(
        zip(rows.tolist(), cols.tolist(), strict=True)
    )
    assert len(rows) > 500  # many pairs, across cells of either sign
    np.testing.assert_allclose(found[2], d[found[0], found[1]])
