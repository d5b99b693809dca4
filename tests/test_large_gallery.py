"""Tracks over a gallery too large to hold as states (`locate.states`: more than MAX_STATES items): the
recorded pass over the states around the frames' candidates, and live tracks whose states follow them, on
a gallery of the flight's world among look-alikes, against the same flight tracked over the world alone.
MAX_STATES is lowered so that a gallery of a few thousand counts as large."""

from __future__ import annotations

import numpy as np
import pytest

import locate.states as states_module
from index.build.options import BuildOptions
from index.describer import describe_files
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
    alone, large, flight = world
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

    dense, _ = run(GalleryStates.of(alone))
    sparse, sizes = run(LargeGallery(large))
    assert max(sizes) < len(large) / 2
    a, b = metre_errors(dense, flight.truth), metre_errors(sparse, flight.truth)
    assert b["median_m"] <= a["median_m"] + 10 and b["p95_m"] <= a["p95_m"] + 20, (b, a)


def test_states_that_follow_read_only_the_items_they_did_not_hold(world, monkeypatch):
    _, large, _ = world
    before, after = np.arange(0, 3000, 2), np.arange(1000, 4000, 3)
    first = GalleryStates.of(large, before)
    read: list[int] = []
    stored = large.vectors

    def spy(ids):
        read.extend(int(i) for i in ids)
        return stored(ids)

    monkeypatch.setattr(large, "vectors", spy)
    moved = GalleryStates.following(first, large, after)
    fresh = GalleryStates.of(large, after)
    assert np.array_equal(moved.ids, after) and np.array_equal(moved.latlon, fresh.latlon)
    assert np.array_equal(moved.vectors, fresh.vectors)
    assert sorted(read[: len(read) - len(after)]) == sorted(set(after.tolist()) - set(before.tolist()))
    some = int(after[7])
    assert moved.records[some] == large.table.records([some])[some] and len(moved.records) == len(after)
    with pytest.raises(KeyError):
        moved.records[1]  # not one of the states
    centre = (float(first.latlon[:, 0].mean()), float(first.latlon[:, 1].mean()))  # one plane for both
    placed = GalleryStates.following(GalleryStates.of(large, before, centre), large, after, centre)
    assert placed.known_plane is not None  # the held states' metres carried, the fresh ones projected
    np.testing.assert_allclose(placed.plane.states, GalleryStates.of(large, after, centre).plane.states)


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
