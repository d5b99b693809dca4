"""locate.kalman: the constant-velocity smoother through fixes of mixed quality."""

from __future__ import annotations

import numpy as np
import pytest

from locate.kalman import kalman_track

DT = 3.0


def turning_path(frames: int) -> np.ndarray:
    """10 m/s along a 300 m-radius turn, a frame every DT seconds."""
    heading = np.cumsum(np.full(frames, 0.1))
    return np.cumsum(30 * np.stack([np.sin(heading), np.cos(heading)], axis=1), axis=0)


def errors(track, path) -> np.ndarray:
    return np.linalg.norm(track.positions - path, axis=1)


def test_smoothing_noisy_fixes_beats_the_fixes():
    rng = np.random.default_rng(0)
    path = turning_path(40)
    fixes = path + rng.normal(0, 10, path.shape)
    track = kalman_track(np.arange(40) * DT, fixes, np.full(40, 10.0))
    assert np.median(errors(track, path)) < 0.7 * np.median(np.linalg.norm(fixes - path, axis=1))
    assert track.used.all()


def test_precise_fixes_carry_the_track_across_frames_without_one():
    rng = np.random.default_rng(1)
    path = turning_path(41)
    sigmas = np.full(41, np.inf)
    sigmas[::4] = 2.0  # a verified fix every fourth frame (the first and the last too), nothing between
    fixes = np.where(np.isfinite(sigmas)[:, None], path + rng.normal(0, 2, path.shape), np.nan)
    track = kalman_track(np.arange(41) * DT, fixes, sigmas)
    # held still between fixes it would be up to 60 m off; on straight chords up to the arc's 6 m sagitta
    assert errors(track, path).max() < 8.0
    between, at = track.radii_m[2::4], track.radii_m[::4]
    assert between.mean() > at.mean()  # less sure between fixes
    assert np.all(errors(track, path) <= track.radii_m * 1.5)  # radii are of the right size


def test_a_gross_outlier_is_gated_out():
    path = turning_path(30)
    fixes = path.copy()
    fixes[15] += (300.0, 0.0)  # a false fix, claiming to be precise
    track = kalman_track(np.arange(30) * DT, fixes, np.full(30, 3.0))
    assert not track.used[15] and track.used.sum() == 29
    assert errors(track, path)[15] < 5.0


def test_filtering_alone_uses_only_the_past():
    path = turning_path(20)
    jumped = path.copy()
    jumped[10:] += (50.0, 0.0)  # from frame 10 on, the fixes move (a live filter cannot know before)
    times, sigmas = np.arange(20) * DT, np.full(20, 30.0)
    live = [kalman_track(times, f, sigmas, smooth=False).positions for f in (path, jumped)]
    recorded = [kalman_track(times, f, sigmas).positions for f in (path, jumped)]
    assert live[0][:10] == pytest.approx(live[1][:10], abs=1e-9)
    assert np.linalg.norm(recorded[0][9] - recorded[1][9]) > 5.0


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="as many"):
        kalman_track(np.arange(3.0), np.zeros((2, 2)), np.ones(3))


def test_a_wrong_start_yields_to_the_first_fix_that_disagrees_with_it():
    from locate.kalman import KalmanFilter

    path = turning_path(12)
    kf = KalmanFilter()
    assert kf.step(0.0, path[0] + (500.0, 0.0), 3.0).used  # a precise but wrong first fix
    used = [kf.step(t * DT, path[t], 3.0).used for t in range(1, 12)]
    assert all(used)  # the lone fix it stood on weighs no more than the next: the track restarts there
    assert np.linalg.norm(kf.position - path[-1]) < 5.0
    ahead, radius = kf.predict(DT)
    assert radius > kf.radius_m and np.linalg.norm(ahead - (2 * path[-1] - path[-2])) < 10.0


def test_a_track_built_on_several_fixes_needs_several_disagreeing_ones_to_restart():
    from locate.kalman import REINIT_AFTER, KalmanFilter

    path = turning_path(12)
    kf = KalmanFilter()
    used = [kf.step(t * DT, path[t], 3.0).used for t in range(4)]
    used += [kf.step(t * DT, path[t] + (500.0, 0.0), 3.0).used for t in range(4, 12)]
    assert all(used[:4]) and not any(used[4 : 3 + REINIT_AFTER])  # gated until REINIT_AFTER disagree ...
    assert (
        used[3 + REINIT_AFTER] and np.linalg.norm(kf.position - path[-1] - (500.0, 0.0)) < 5.0
    )  # ... then on


def test_a_track_on_a_minority_of_stray_fixes_goes_back_to_the_majority():
    """Every third fix from elsewhere (500 m off, consistent with one another) and a wrong start on them:
    the right fixes are rejected two at a time, each run broken by an accepted stray one; the majority
    rule still restarts the track on the right ones, and from then on the stray fixes are gated out."""
    from locate.kalman import KalmanFilter

    path = turning_path(30)
    stray = [t % 3 == 2 for t in range(30)]
    fixes = [path[t] + ((500.0, 0.0) if stray[t] or t == 0 else (0.0, 0.0)) for t in range(30)]
    kf = KalmanFilter()
    used = [kf.step(t * DT, fixes[t], 3.0).used for t in range(30)]
    assert np.linalg.norm(kf.position - path[-1]) < 5.0
    assert not any(u for u, s in zip(used[15:], stray[15:], strict=True) if s)  # strays gated
    assert all(u for u, s in zip(used[15:], stray[15:], strict=True) if not s)
