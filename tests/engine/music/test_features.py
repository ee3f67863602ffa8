"""Music features (log-mel at exactly 60 fps, onsets, librosa beats) and motion beats."""

from __future__ import annotations

import numpy as np
import pytest

from engine.config import RATES
from engine.music.features import (
    DB_MAX,
    DB_MIN,
    LogMel,
    MotionBeatConfig,
    joint_speed,
    motion_beats,
    music_beats,
    onset_strength,
)

SR = RATES.sample_rate
HOP = RATES.mel_hop
MEL_FRAME_S = 1.0 / RATES.mel_fps


@pytest.fixture(scope="module")
def logmel() -> LogMel:
    return LogMel()


def click_track(bpm: float, seconds: float = 20.0, first: float = 0.5, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Short 1 kHz clicks (10 ms, 2 ms decay) at ``bpm`` over quiet white noise (-60 dB), 24 kHz."""
    rng = np.random.default_rng(seed)
    y = (1e-3 * rng.standard_normal(int(seconds * SR))).astype(np.float32)
    n = int(0.010 * SR)
    k = np.arange(n)
    click = (0.8 * np.sin(2 * np.pi * 1000.0 * k / SR) * np.exp(-k / (0.002 * SR))).astype(np.float32)
    times = np.arange(first, seconds - 0.1, 60.0 / bpm)
    for t in times:
        s = int(round(t * SR))
        y[s: s + n] += click
    return y, times


# ------------------------------------------------------------------ log-mel


@pytest.mark.parametrize("n", [1, 399, 400, 401, 799, 800, 24_000, 24_001, 100_003])
def test_logmel_frame_count_is_ceil_n_over_hop(logmel: LogMel, n: int):
    y = np.random.default_rng(n).normal(0, 0.1, n).astype(np.float32)
    mel = logmel.offline(y)
    assert logmel.n_frames(n) == -(-n // 400)
    assert mel.shape == (-(-n // 400), RATES.n_mels)
    assert mel.dtype == np.float32
    assert (mel >= DB_MIN).all() and (mel <= DB_MAX).all()


def test_logmel_of_nothing_is_empty(logmel: LogMel):
    assert logmel.offline(np.zeros(0, np.float32)).shape == (0, RATES.n_mels)


def test_mel_rate_is_exactly_60_fps(logmel: LogMel):
    """Hop 400 samples at 24 kHz, and frame k is centred on sample 400 k: a tone burst centred on
    sample 400 k is loudest in frame k, for bursts anywhere in the signal."""
    assert HOP * RATES.mel_fps == SR and RATES.mel_per_motion == 3
    n = 10 * SR
    for k in (7, 150, 333, 598):
        y = np.zeros(n, np.float32)
        c = k * HOP
        w = np.hanning(801)
        y[c - 400: c + 401] = (w * np.sin(2 * np.pi * 2000.0 * np.arange(-400, 401) / SR)).astype(np.float32)
        mel = logmel.offline(y)
        assert mel.shape[0] == 600
        assert int(np.argmax((10.0 ** (mel / 10.0)).sum(axis=1))) == k  # mel power, not dB


def stream_frames(logmel: LogMel, y: np.ndarray, block_sizes: list[int]) -> np.ndarray:
    """What a live stream computes: blocks arrive one by one, each ready frame is computed as soon
    as its window is complete (frames_for on the buffered, zero-led signal), zeros close the end."""
    r = logmel.rates
    buf = np.zeros(r.n_fft // 2, np.float32)  # the zeros before sample 0
    out, pos = [], 0
    blocks = []
    for size in block_sizes:
        if pos >= y.shape[0]:
            break
        blocks.append(y[pos: pos + size])
        pos += size
    blocks.append(y[pos:])
    blocks.append(np.zeros(r.n_fft, np.float32))  # the zeros after the last sample
    for block in blocks:
        buf = np.concatenate([buf, block])
        if buf.shape[0] >= r.n_fft:
            ready = (buf.shape[0] - r.n_fft) // r.mel_hop + 1
            out.append(logmel.frames_for(buf[: (ready - 1) * r.mel_hop + r.n_fft]))
            buf = buf[ready * r.mel_hop:]
    return np.concatenate(out)[: logmel.n_frames(y.shape[0])]


@pytest.mark.parametrize("sizes", ["one", "hops", "random", "tiny"])
def test_blocks_give_the_same_frames_as_the_whole_signal(logmel: LogMel, sizes: str):
    rng = np.random.default_rng(3)
    y = (0.2 * rng.standard_normal(3 * SR + 123)).astype(np.float32)
    y[SR: SR + 2000] *= 20  # something loud, so the frames differ from each other
    block_sizes = {"one": [y.shape[0]], "hops": [HOP] * 400, "random": list(rng.integers(1, 5000, 200)),
                   "tiny": [37] * 3000}[sizes]
    whole = logmel.offline(y)
    streamed = stream_frames(logmel, y, block_sizes)
    assert streamed.shape == whole.shape
    # identical up to float32 rounding in the mel matrix product (BLAS blocks by row count)
    np.testing.assert_allclose(streamed, whole, rtol=0, atol=1e-4)


# ------------------------------------------------------------------ onsets and music beats


def test_onset_strength_shape_and_silence(logmel: LogMel):
    mel = logmel.offline(np.zeros(2 * SR, np.float32))
    on = onset_strength(mel)
    assert on.shape == (120,) and on.dtype == np.float32
    assert not on.any()
    assert music_beats(on) == (0.0, pytest.approx(np.zeros(0)))
    assert onset_strength(np.zeros((0, RATES.n_mels), np.float32)).shape == (0,)


def test_onset_peaks_on_the_click_frame(logmel: LogMel):
    y, times = click_track(120.0, seconds=6.0)
    on = onset_strength(logmel.offline(y))
    for t in times[1:-1]:
        k = int(round(t * RATES.mel_fps))
        window = on[k - 10: k + 11]
        assert abs(int(np.argmax(window)) - 10) <= 1, t


@pytest.mark.parametrize("bpm", [120.0, 95.0])
def test_librosa_beats_on_a_click_track(logmel: LogMel, bpm: float):
    y, clicks = click_track(bpm)
    tempo, beats = music_beats(onset_strength(logmel.offline(y)))
    period = 60.0 / bpm
    assert tempo == pytest.approx(bpm, rel=0.03)
    assert np.median(np.diff(beats)) == pytest.approx(period, rel=0.03)
    # every beat on a click, within 1.5 mel frames (25 ms); without the onset envelope's centring
    # compensation they came 2 frames early
    dist = np.abs(beats[:, None] - clicks[None, :]).min(axis=1)
    assert dist.max() <= 1.5 * MEL_FRAME_S, dist.max()
    # and no click left out, apart from at most one at each end (librosa trims weak edge beats)
    assert beats.shape[0] >= clicks.shape[0] - 2


# ------------------------------------------------------------------ motion beats


def speed_dips(n_frames: int, dips: list[int], fps: float = 20.0, seed: int = 0) -> np.ndarray:
    """(T, 5, 3) world motion in metres whose mean joint speed (1 m/s) dips to 0.2 m/s at exactly
    the frames in ``dips``: each joint moves on its own straight line with that speed profile."""
    t = np.arange(n_frames, dtype=np.float64)
    fine = np.linspace(-1.0, n_frames, 64 * (n_frames + 1) + 1)
    speed = 1.0 - 0.8 * sum(np.exp(-0.5 * ((fine - d) / 2.0) ** 2) for d in dips)
    dist = np.concatenate([[0.0], np.cumsum((speed[1:] + speed[:-1]) / 2 * np.diff(fine))]) / fps
    path = np.interp(t, fine, dist)  # metres along the line, at the frames
    dirs = np.random.default_rng(seed).normal(size=(5, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    start = np.random.default_rng(seed + 1).normal(size=(5, 3))
    return start[None] + path[:, None, None] * dirs[None]


def test_joint_speed_is_metres_per_second_and_centred():
    fps = 20.0
    t = np.arange(50) / fps
    world = np.zeros((50, 2, 3))
    world[:, 0, 0] = 1.5 * t  # 1.5 m/s
    world[:, 1, 2] = 0.5 * t ** 2  # speed t m/s: at frame k, k / 20
    v = joint_speed(world, fps)
    np.testing.assert_allclose(v, (1.5 + t) / 2, atol=0.5 * 0.5 / fps + 1e-9)
    np.testing.assert_allclose(v[1:-1], (1.5 + t[1:-1]) / 2, atol=1e-9)  # central differences are exact here
    assert joint_speed(world[:1], fps).shape == (1,)


def test_motion_beats_at_the_speed_minima():
    dips = [12, 31, 47, 70, 88, 103, 131, 150]
    world = speed_dips(170, dips)
    beats = motion_beats(world, 20.0)
    assert beats.dtype == np.int64
    np.testing.assert_array_equal(beats, dips)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_motion_beats_under_mocap_noise(seed: int):
    dips = [15, 40, 58, 85, 110, 140]
    world = speed_dips(160, dips, seed=seed)
    world = world + np.random.default_rng(seed + 10).normal(0, 0.0005, world.shape)  # 0.5 mm jitter
    beats = motion_beats(world, 20.0)
    assert beats.shape == (len(dips),)
    assert np.abs(beats - dips).max() <= 1


def test_motion_beats_respect_distance_and_prominence():
    # two dips 3 frames apart (0.15 s) count as one; a dip shallower than the prominence is not a beat
    world = speed_dips(120, [30, 33, 80])
    assert len(motion_beats(world, 20.0)) == 2
    still = np.ones((100, 5, 3))
    assert motion_beats(still, 20.0).shape == (0,)
    shallow = speed_dips(100, [50]) * 0.01  # the dip is now 0.008 m/s deep
    assert motion_beats(shallow, 20.0).shape == (0,)
    assert motion_beats(shallow, 20.0, MotionBeatConfig(prominence=0.001)).tolist() == [50]
    assert motion_beats(np.zeros((2, 5, 3)), 20.0).shape == (0,)


def test_the_mel_filterbank_is_librosas() -> None:
    """LogMel's own filterbank is librosa.filters.mel's, number for number (so the library's mel, computed
    before, and the models trained on it see the same frames)."""
    import librosa.filters

    from engine.music.features import mel_filterbank

    ref = librosa.filters.mel(sr=RATES.sample_rate, n_fft=RATES.n_fft, n_mels=RATES.n_mels, fmin=RATES.fmin,
                              fmax=RATES.fmax).astype(np.float32)
    got = mel_filterbank(RATES)
    assert got.dtype == np.float32 and got.shape == ref.shape
    np.testing.assert_array_equal(got, ref)
