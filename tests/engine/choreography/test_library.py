"""Cutting performances into 8-second clips and precomputing their features (synthetic data)."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from engine.choreography.library import (
    Performance,
    build_library,
    check_performance,
    clean_clip_starts,
    clean_performance,
    clip_starts,
)
from engine.config import RATES
from engine.errors import InputError
from engine.motion.cleaning import floor_curve
from engine.motion.skeleton import Skeleton
from engine.music.features import motion_beats

FPS = RATES.motion_fps
SR = RATES.sample_rate
TINY = Skeleton("tiny-3", ("root", "knee", "toe"), (-1, 0, 1))
OTHER = Skeleton("other-3", ("root", "a", "b"), (-1, 0, 0))


def dance(n_frames: int, beat_frames: list[int], seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(joints (T, 3, 3), root (T, 3)) in metres whose mean joint speed dips at ``beat_frames``."""
    rng = np.random.default_rng(seed)
    fine = np.linspace(-1.0, n_frames, 32 * (n_frames + 1) + 1)
    speed = 1.0 - 0.8 * sum(np.exp(-0.5 * ((fine - b) / 2.0) ** 2) for b in beat_frames)
    dist = np.concatenate([[0.0], np.cumsum((speed[1:] + speed[:-1]) / 2 * np.diff(fine))]) / FPS
    path = np.interp(np.arange(n_frames, dtype=np.float64), fine, dist)
    dirs = rng.normal(size=(3, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    world = rng.normal(size=(3, 3))[None] + path[:, None, None] * dirs[None]
    root = world[:, 0].copy()
    return world - root[:, None, :], root


def perf(name: str, seconds: float, beat_every: int = 10, audio_extra_s: float | None = 0.5,
         skeleton: Skeleton = TINY, genre: str | None = "waltz", seed: int = 0) -> Performance:
    n = int(round(seconds * FPS))
    beats = list(range(5, n - 3, beat_every))
    joints, root = dance(n, beats, seed)
    audio = None
    if audio_extra_s is not None:
        rng = np.random.default_rng(seed + 100)
        audio = (0.01 * rng.standard_normal(int((seconds + audio_extra_s) * SR))).astype(np.float32)
        for t in np.arange(0.25, seconds, 0.5):  # 120 BPM clicks
            s = int(t * SR)
            audio[s: s + 200] += 0.5
    return Performance(name=name, skeleton=skeleton, joints=joints, root=root, audio=audio, genre=genre,
                       source="synthetic", credit="made up for the tests")


# ------------------------------------------------------------------ clip starts


@pytest.mark.parametrize("n_frames, expected", [(0, []), (159, []), (160, [0]), (179, [0]), (180, [0, 1]),
                                                (199, [0, 1]), (200, [0, 1, 2]), (20 * 60, list(range(53)))])
def test_clip_starts_examples(n_frames: int, expected: list[int]):
    starts = clip_starts(n_frames)
    assert starts.dtype == np.int64
    assert starts.tolist() == expected


@given(st.integers(0, 100_000))
def test_clip_starts_are_every_full_window_at_a_one_second_stride(n_frames: int):
    starts = clip_starts(n_frames)
    whole_seconds = n_frames // FPS
    assert starts.tolist() == list(range(max(0, whole_seconds - RATES.clip_seconds + 1)))
    if starts.size:
        assert starts[-1] * FPS + RATES.clip_frames <= n_frames
        assert (starts[-1] + 1) * FPS + RATES.clip_frames > n_frames - n_frames % FPS


# ------------------------------------------------------------------ build


@pytest.fixture(scope="module")
def built():
    perfs = [perf("twelve", 12.3, seed=1), perf("eight", 8.0, beat_every=7, seed=2, genre="rumba"),
             perf("silent", 9.0, audio_extra_s=None, seed=3, genre=None)]
    return perfs, build_library(perfs)


def test_clip_count_and_index(built):
    _, lib = built
    # 12.3 s keeps 12 whole seconds: starts 0..4; 8 s: start 0; 9 s: starts 0, 1
    assert lib.names == ["twelve", "eight", "silent"]
    assert lib.n_clips == 5 + 1 + 2
    assert lib.clip_perf.tolist() == [0, 0, 0, 0, 0, 1, 2, 2]
    assert lib.clip_start.tolist() == [0, 1, 2, 3, 4, 0, 0, 1]
    assert lib.clip_has_music.tolist() == [True] * 6 + [False] * 2
    assert lib.genre_names == ["rumba", "waltz"]
    assert lib.clip_genre() == ["waltz"] * 5 + ["rumba"] + [None] * 2


def test_arrays_cover_whole_seconds(built):
    perfs, lib = built
    assert [j.shape for j in lib.joints] == [(240, 3, 3), (160, 3, 3), (180, 3, 3)]
    assert all(j.dtype == np.float32 and r.dtype == np.float32 for j, r in zip(lib.joints, lib.root, strict=True))
    np.testing.assert_allclose(lib.joints[0], perfs[0].joints[:240], atol=1e-6)
    assert lib.mel[0].shape == (720, RATES.n_mels) and lib.onset[0].shape == (720,)
    assert lib.mel[2] is None and lib.onset[2] is None and lib.tempo[2] == 0.0 and lib.music_beats[2].size == 0
    assert lib.minutes() == pytest.approx((12 + 8 + 9) / 60)


def test_clip_views(built):
    _, lib = built
    j, r = lib.clip_motion(3)
    assert j.shape == (160, 3, 3) and r.shape == (160, 3)
    np.testing.assert_array_equal(j, lib.joints[0][60:220])
    assert lib.clip_mel(3).shape == (480, RATES.n_mels)
    np.testing.assert_array_equal(lib.clip_mel(3), lib.mel[0][180:660])
    with pytest.raises(InputError, match="silent"):
        lib.clip_mel(6)
    assert lib.all_clip_motion().shape == (8, 160, 3, 3)
    b = lib.clip_motion_beats(2)
    assert ((b >= 0) & (b < 160)).all()
    mb = lib.clip_music_beats(2)
    assert ((mb >= 0) & (mb < 8)).all() and mb.size >= 10  # 120 BPM clicks: 16 in 8 s


def test_motion_beats_are_the_designed_ones(built):
    perfs, lib = built
    every = {"twelve": 10, "eight": 7, "silent": 10}
    for p, kept, dbeats in zip(perfs, lib.joints, lib.motion_beats, strict=True):
        designed = range(5, p.n_frames - 3, every[p.name])
        # the motion is cut to whole seconds first: a dip in the last 3 kept frames is no minimum
        assert dbeats.tolist() == [b for b in designed if b < kept.shape[0] - 2], p.name


def test_mid_window_beat_counts(built):
    _, lib = built
    for c in range(lib.n_clips):
        p, s = int(lib.clip_perf[c]), int(lib.clip_start[c])
        lo, hi = (s + 2) * FPS, (s + 6) * FPS  # the middle 4 s of the 8-s clip
        b = lib.motion_beats[p]
        assert lib.clip_mid_beats[c] == np.count_nonzero((b >= lo) & (b < hi))
    # one beat every 10 frames: 8 in every middle window of "twelve"; every 7 frames: 11 or 12
    assert lib.clip_mid_beats[:5].tolist() == [8] * 5
    assert lib.clip_mid_beats[5] in (11, 12)
    assert lib.clip_mid_beats.dtype == np.int64


def test_music_tempo_of_the_clicks(built):
    _, lib = built
    assert lib.tempo[0] == pytest.approx(120.0, rel=0.03)


def test_too_short_performance_is_skipped_with_a_warning(caplog):
    with caplog.at_level(logging.WARNING, logger="engine.choreography.library"):
        lib = build_library([perf("short", 7.9), perf("ok", 8.2, seed=4)])
    assert lib.names == ["ok"] and lib.n_clips == 1 and lib.clip_perf.tolist() == [0]
    assert any("short" in r.getMessage() and "skipped" in r.getMessage() for r in caplog.records)


def test_nothing_long_enough_is_an_input_error():
    with pytest.raises(InputError, match="long enough"):
        build_library([perf("a", 5.0), perf("b", 7.95)])
    with pytest.raises(InputError, match="no performances"):
        build_library([])


def test_two_performances_of_one_name_are_an_input_error():
    """Names key the cleaning reports, the split and the training's lookups: two takes called "take" would hold
    each other out (before, three such BVH files left the training set empty)."""
    with pytest.raises(InputError, match=r"two performances are named 'take' \(sources 1 and 3"):
        build_library([perf("take", 9.0), perf("other", 9.0, seed=2), perf("take", 9.0, seed=3)])


def test_skeleton_mismatch_is_an_input_error():
    with pytest.raises(InputError, match=r"odd.*other-3.*tiny-3"):
        build_library([perf("even", 9.0), perf("odd", 9.0, skeleton=OTHER)])


def test_nan_is_an_input_error_naming_the_performance():
    p = perf("broken_take", 9.0, audio_extra_s=None)
    p.joints[57, 1, 2] = np.nan
    with pytest.raises(InputError, match=r"broken_take.*NaN.*frame 57"):
        build_library([perf("fine", 9.0), p])
    q = perf("broken_root", 9.0, audio_extra_s=None)
    q.root[3, 0] = np.inf
    with pytest.raises(InputError, match=r"broken_root.*frame 3"):
        check_performance(q)


def test_audio_shorter_than_motion_is_an_input_error():
    p = perf("quiet_end", 10.0, audio_extra_s=-1.0)  # 9 s of audio under 10 s of dance
    with pytest.raises(InputError, match=r"quiet_end: audio is 9.00 s, shorter than the motion \(10.00 s\)"):
        build_library([p])


def test_audio_with_nan_and_bad_shapes_are_input_errors():
    p = perf("nan_audio", 9.0)
    p.audio[100] = np.nan
    with pytest.raises(InputError, match="nan_audio: audio has NaN"):
        check_performance(p)
    q = perf("flat", 9.0)
    q.joints = q.joints[:, :2]
    with pytest.raises(InputError, match=r"flat: joints have shape"):
        check_performance(q)


def test_progress_is_reported():
    seen = []
    build_library([perf("p", 8.5, audio_extra_s=None)], progress=lambda i, n, name: seen.append((i, n, name)))
    assert seen == [(0, 1, "p"), (1, 1, "done")]


def test_fingerprint_follows_the_content(built):
    perfs, lib = built
    again = build_library(perfs)
    assert again.fingerprint() == lib.fingerprint()
    moved = [perf("twelve", 12.3, seed=9)] + list(perfs[1:])
    assert build_library(moved).fingerprint() != lib.fingerprint()


def test_motion_beats_use_world_positions(built):
    """Beats come from joints + root (a dancer gliding at constant speed still has a still moment
    only when the whole body slows down)."""
    _, lib = built
    world = lib.joints[0] + lib.root[0][:, None, :]
    np.testing.assert_array_equal(lib.motion_beats[0], motion_beats(world, FPS, lib.beat_config))


# ------------------------------------------------------------------ cleaning at import, clips left out


def test_clean_performance_levels_the_floor_and_reports_it():
    p = perf("floating", 12.0, audio_extra_s=None)
    lowest = (p.joints + p.root[:, None, :])[:, :, 1].min(axis=1)
    q = clean_performance(p)
    assert p.cleaning is None and q.cleaning is not None  # a copy; the original is left alone
    np.testing.assert_array_equal(q.joints, p.joints)  # nothing to repair in smooth synthetic motion
    assert q.cleaning.frames_repaired == 0 and q.cleaning.bad_spans == ()
    shift = p.root[:, 1] - q.root[:, 1]  # the floor under every frame, taken off the root height only
    np.testing.assert_allclose(shift, floor_curve(p.world(), FPS)[0], atol=1e-9)
    np.testing.assert_array_equal(q.root[:, [0, 2]], p.root[:, [0, 2]])
    assert q.cleaning.floor_offset_m == pytest.approx(shift.mean())
    assert (q.cleaning.floor_min_m, q.cleaning.floor_max_m) == pytest.approx((shift.min(), shift.max()))
    assert np.abs(np.median((q.joints + q.root[:, None, :])[:, :, 1].min(axis=1))) < np.abs(np.median(lowest))


def test_clips_with_impossible_motion_are_left_out_and_reported():
    """A 30-s performance whose root teleports between frames 299 and 300: the 9 clips that hold one
    of them (starts 7..15 s) are left out, the other 14 kept; the report says so."""
    p = perf("teleport", 30.0, audio_extra_s=None)
    p.root = p.root.copy()
    p.root[300:, 0] += 2.0
    q = clean_performance(p)
    assert q.cleaning is not None and q.cleaning.bad_spans == ((299, 301),)
    lib = build_library([q, perf("clean", 9.0, audio_extra_s=None, seed=3)])
    kept = lib.clip_start[lib.clip_perf == 0].tolist()
    assert kept == [s for s in range(23) if not 7 <= s <= 15]
    assert lib.cleaning["teleport"].clips_left_out == 9 and lib.cleaning["teleport"].bad_frames == 2
    assert "clean" not in lib.cleaning  # built from a Performance that was never cleaned: no report
    starts = np.arange(23)
    bad = q.cleaning.bad_mask(600)
    np.testing.assert_array_equal(clean_clip_starts(starts, bad), kept)
    np.testing.assert_array_equal(clean_clip_starts(starts, np.zeros(600, bool)), starts)


def test_a_performance_with_no_clean_clip_is_an_input_error_when_alone():
    p = perf("all_bad", 8.0, audio_extra_s=None)
    p.root = p.root.copy()
    p.root[80:, 0] += 2.0
    with pytest.raises(InputError, match="no performance is long enough for one clip"):
        build_library([clean_performance(p)])
