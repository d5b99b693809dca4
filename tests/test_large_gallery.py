"""Tracks over a gallery too large to hold as states (`locate.states`: more than MAX_STATES items): the
recorded pass over the states around the frames' candidates, and live tracks whose states follow them, on
a gallery of the flight's world among look-alikes, against the same flight tracked over the world alone
(recorded) or over every item of the same gallery (live). MAX_STATES is lowered so that a gallery of a few
thousand counts as large."""

from __future__ import annotations

import numpy as np
import pytest

import locate.live as live_module
import locate.states as states_module
from index.build.options import BuildOptions
from index.describer import describe_files
from index.errors import IndexConfigError
from index.gallery import GalleryIndex
from index.torch_describer import TorchDescriber
from locate.flight import frame_scores, read_frames, track_flight
from locate.grid import MotionModel
from locate.live import LiveTrack
from locate.posterior import DEFAULT_TEMPERATURE
from locate.states import GalleryStates, LargeGallery
from model.checkpoint import DEMO_CHECKPOINT
from model.metres import metre_errors
from tests.support.bench import load_bench_script
from tests.support.flights import flight_world

MOTION = MotionModel(20.0)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A flight's world (441 tiles), and a gallery of that world among 11 look-alike worlds beside it
    (bench_scale's replicas of its real descriptors: 5,292 tiles)."""
    root = tmp_path_factory.mktemp("large")
    flight_world(root, "--flight-length-m", "400", "--frame-spacing-m", "40", size=64, stride_m=70)
    flight = root / "set" / "flights" / "flight-01"
    scale = load_bench_script("bench_scale")
    base = scale.Base.of_index(root / "index")
    gallery = scale.GeneratedGallery(base, 12 * len(base.vectors))
    flat = BuildOptions(view="satellite", factory="Flat", workers=0)
    scale.build(root / "large", gallery, flat, progress=False)
    return (
        GalleryIndex.open(root / "index"),
        GalleryIndex.open(root / "large"),
        read_frames(flight, flight / "poses.csv"),
    )


@pytest.fixture
def small_limit(monkeypatch):
    """A gallery of more than 1,000 items counts as large."""
    monkeypatch.setattr(states_module, "MAX_STATES", 1000)


def fused_errors(index, flight) -> tuple[dict, int]:
    describer = TorchDescriber.from_checkpoint(DEMO_CHECKPOINT, "cpu")
    scored = frame_scores(describer, index, flight)
    estimates = track_flight(scored.latlon, scored.scores, flight.times_s, DEFAULT_TEMPERATURE, MOTION)
    return metre_errors(estimates["fused"], flight.truth), len(scored.states)


def test_a_recorded_flight_over_a_large_gallery_uses_the_states_around_its_candidates(world, small_limit):
    alone, large, flight = world
    dense, every = fused_errors(alone, flight)
    sparse, held = fused_errors(large, flight)
    assert every == len(alone) and held < len(large) / 2  # not the whole gallery
    assert sparse["median_m"] <= dense["median_m"] + 10 and sparse["p95_m"] <= dense["p95_m"] + 20, (
        sparse,
        dense,
    )


def test_a_live_track_over_a_large_gallery_follows_its_states(world, small_limit):
    _, large, flight = world
    describer = TorchDescriber.from_checkpoint(DEMO_CHECKPOINT, "cpu")
    descriptors = describe_files(describer, [str(p) for p in flight.paths])

    def run(gallery) -> tuple[np.ndarray, list[int]]:
        track = LiveTrack(gallery, MOTION, DEFAULT_TEMPERATURE, max_frames=100)
        fixes, sizes = [], []
        for descriptor, t in zip(descriptors, flight.times_s, strict=True):
            fix = track.step(descriptor, None, float(t))
            fixes.append((fix.lat, fix.lon))
            sizes.append(len(track.gallery))
        return np.array(fixes), sizes

    # The sparse states against the filter over every item of the same gallery (the look-alikes cost both
    # the same: over the world alone the median is ~7 m lower)
    dense, _ = run(GalleryStates.of(large, np.arange(len(large))))
    sparse, sizes = run(LargeGallery(large))
    assert max(sizes) < len(large) / 2
    a, b = metre_errors(dense, flight.truth), metre_errors(sparse, flight.truth)
    assert b["median_m"] <= a["median_m"] + 10 and b["p95_m"] <= a["p95_m"] + 20, (b, a)


def test_states_that_follow_read_only_the_items_they_did_not_hold(world, monkeypatch):
    _, large, _ = world
    before, after = np.arange(0, 3000, 2), np.arange(1000, 4000, 3)
    gallery = LargeGallery(large)
    first = gallery.states(before)
    read: list[int] = []
    stored = large.vectors

    def spy(ids):
        read.extend(int(i) for i in ids)
        return stored(ids)

    monkeypatch.setattr(large, "vectors", spy)
    moved = gallery.states(after, first)
    assert sorted(read) == sorted(set(after.tolist()) - set(before.tolist()))
    fresh = GalleryStates.of(large, after, gallery.centre)
    assert np.array_equal(moved.ids, after) and np.array_equal(moved.latlon, fresh.latlon)
    assert np.array_equal(moved.vectors, fresh.vectors)
    np.testing.assert_allclose(moved.plane.states, fresh.plane.states, atol=1e-6)  # one plane for both
    some = int(after[7])
    assert moved.records[some] == large.table.records([some])[some] and len(moved.records) == len(after)
    with pytest.raises(KeyError):
        moved.records[1]  # not one of the states
    assert moved.spacing_m == pytest.approx(70.0, abs=0.5)  # the gallery's stride, not the states'
    with pytest.raises(IndexConfigError, match="has a position"):
        gallery.states(np.zeros(0, np.int64))  # nothing placed near a frame's candidates


def test_a_steps_states_reach_as_far_as_it_can_move_the_belief(world, small_limit):
    _, large, _ = world
    track = LiveTrack(LargeGallery(large), MOTION, DEFAULT_TEMPERATURE, max_frames=10)
    sigmas = live_module.SUPPORT_SIGMAS * MOTION.sigma_m
    assert track.support_margin_m(4.0, None) == 80.0 + sigmas  # 20 m/s over 4 s
    assert track.support_margin_m(4.0, (30.0, 40.0)) == 50.0 + sigmas  # the autopilot's move
    assert track.support_margin_m(None, None) == sigmas
    assert track.support_margin_m(3600.0, None) == live_module.MAX_SUPPORT_M
    gallery = track.large
    support = gallery.places.metres[[100, 2000]]
    ids = gallery.ids_around(large.vectors([5])[0], support, 160.0)
    placed = gallery.places.metres[: len(large)]
    d = np.linalg.norm(placed[:, None, :] - support[None], axis=2).min(axis=1)
    assert set(np.flatnonzero(d <= 160.0)) <= set(ids.tolist())  # around the support
    hits = [h.id for h in large.search(large.vectors([5]), states_module.FRAME_CANDIDATES)[0]]
    near_hit = np.linalg.norm(placed - placed[hits[0]], axis=1) <= gallery.window_m
    assert set(np.flatnonzero(near_hit)) <= set(ids.tolist())  # and around the frame's hits
    assert gallery.window_m == pytest.approx(3 * 70.0, abs=2)  # three strides of this gallery (> 150 m)


def test_states_that_enter_a_track_start_from_how_well_the_recent_frames_fit_them():
    rng = np.random.default_rng(0)
    vectors = rng.standard_normal((40, 16)).astype(np.float32)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    latlon = np.stack([np.full(40, 47.0), 8.0 + 0.001 * np.arange(40)], axis=1)
    states = GalleryStates(np.arange(40), latlon, vectors, {})
    track = LiveTrack(states, MOTION, DEFAULT_TEMPERATURE, max_frames=10)
    for _ in range(3):  # recent frames that look like state 35, one of those entering
        frame = vectors[35] + 0.05 * rng.standard_normal(16).astype(np.float32)
        track.recent.append(frame / np.linalg.norm(frame))
    new = np.arange(40) >= 30
    carried = np.where(new, 0.0, 1 / 30)
    entered = track._entering(states, new, carried)
    np.testing.assert_array_equal(entered[~new], carried[~new])  # the held keep their belief
    assert entered[35] == entered[new].max() and entered[35] > carried[~new].mean() > np.median(entered[new])
