"""The causal beat tracker: locks to click tracks, follows a tempo change, keeps its tempo in silence, and its
state does not depend on how the frames were split; the tempo target it gives the warper."""

from __future__ import annotations

import numpy as np
import pytest

from engine.choreography.choreographer import EngineConfig
from engine.choreography.target import tempo_target
from engine.config import RATES
from engine.errors import ConfigError
from engine.models.warper import beat_curve
from engine.music.beattrack import BeatCue, BeatTrackConfig, BeatTracker, window_beats, window_cue
from engine.music.features import LogMel
from engine.music.streaming import MelWindows, MusicTracker, node_music_beats

SR = RATES.sample_rate
FPS = RATES.mel_fps


def clicks(seconds: float, bpm: float | list[tuple[float, float]], first: float = 0.3, seed: int = 0
           ) -> tuple[np.ndarray, np.ndarray]:
    """Noise bursts (33 ms) on a beat grid over faint noise; bpm: constant, or [(until_s, bpm), ...].
    Returns (audio (n,) float32, click times (b,) s)."""
    rng = np.random.default_rng(seed)
    y = rng.normal(0, 0.01, int(round(SR * seconds))).astype(np.float32)
    segments = [(seconds, float(bpm))] if np.isscalar(bpm) else list(bpm)  # type: ignore[arg-type]
    times, t = [], first
    for until, b in segments:
        while t < min(until, seconds):
            times.append(t)
            t += 60.0 / b
    for b in times:
        i = int(b * SR)
        y[i: i + 800] += rng.normal(0, 0.5, len(y[i: i + 800])).astype(np.float32)
    return y, np.array(times)


def mel_of(y: np.ndarray) -> np.ndarray:
    return LogMel(RATES).offline(y)


def phase_errors(beats_frames: np.ndarray, click_s: np.ndarray) -> np.ndarray:
    """Seconds from each beat to the nearest click."""
    b = beats_frames / FPS
    return np.abs(b[:, None] - click_s[None, :]).min(axis=1)


@pytest.mark.parametrize("bpm", [95.0, 120.0, 134.0])
def test_click_tracks_lock_to_tempo_and_phase_within_a_few_seconds(bpm: float) -> None:
    y, times = clicks(16.0, bpm)
    mel = mel_of(y)
    tr = BeatTracker()
    tr.feed(mel[: 6 * FPS])  # six seconds heard
    assert tr.bpm == pytest.approx(bpm, rel=0.01)
    past = tr.beats(2 * FPS, 6 * FPS)  # the heard beats of the last four seconds
    ahead = tr.beats(6 * FPS, 8 * FPS)  # predicted: two seconds not heard yet
    assert past.size == pytest.approx(4 * bpm / 60, abs=1) and ahead.size == pytest.approx(2 * bpm / 60, abs=1)
    assert phase_errors(past, times).max() < 0.05 and phase_errors(ahead, times).max() < 0.05
    assert tr.confidence > 0.8
    tr.feed(mel[6 * FPS:])
    assert tr.bpm == pytest.approx(bpm, rel=0.01)
    assert phase_errors(tr.beats(8 * FPS, 16 * FPS), times).max() < 0.05


def test_a_tempo_change_is_followed() -> None:
    y, times = clicks(40.0, [(20.0, 100.0), (40.0, 130.0)])
    mel = mel_of(y)
    tr = BeatTracker()
    tr.feed(mel[: 20 * FPS])
    assert tr.bpm == pytest.approx(100.0, rel=0.01)
    tr.feed(mel[20 * FPS: 32 * FPS])  # twelve seconds after the change
    assert tr.bpm == pytest.approx(130.0, rel=0.01)
    assert phase_errors(tr.beats(28 * FPS, 32 * FPS), times).max() < 0.05
    tr.feed(mel[32 * FPS:])
    assert phase_errors(tr.beats(34 * FPS, 40 * FPS), times).max() < 0.05


def test_silence_keeps_the_last_tempo_and_the_confidence_fades() -> None:
    y, _ = clicks(12.0, 134.0)
    mel = mel_of(np.concatenate([y, np.zeros(30 * SR, np.float32)]))
    tr = BeatTracker()
    tr.feed(mel[: 12 * FPS])
    conf = tr.confidence
    assert conf > 0.8
    tr.feed(mel[12 * FPS: 14 * FPS])  # the last clicks leave the last second heard
    bpm = tr.bpm
    assert bpm == pytest.approx(134.0, rel=0.01)
    tr.feed(mel[14 * FPS:])
    assert tr.bpm == bpm  # exactly: 28 s of silence do not move the tempo
    assert tr.confidence < 0.05 * conf
    ahead = tr.beats(tr.n_frames, tr.n_frames + 4 * FPS)  # the grid still carries on at the kept tempo
    assert np.allclose(np.diff(ahead), tr.period)


def test_the_state_does_not_depend_on_how_the_frames_were_split() -> None:
    y, _ = clicks(30.0, [(14.0, 110.0), (30.0, 128.0)], seed=3)
    mel = mel_of(y)
    one = BeatTracker()
    one.feed(mel)
    rng = np.random.default_rng(7)
    for _ in range(3):
        cuts = np.sort(rng.choice(np.arange(1, mel.shape[0]), size=25, replace=False))
        other = BeatTracker()
        for block in np.split(mel, cuts):
            other.feed(block)
        assert other.n_frames == one.n_frames
        for k in ("_odf", "_lodf", "_loud", "_cs", "_back", "_post", "_flt", "_prev", "_ints"):
            assert np.array_equal(getattr(other, k), getattr(one, k)), k
        assert np.array_equal(other.beats(600, 1900), one.beats(600, 1900))


def test_seeded_and_deterministic_and_copies_are_independent() -> None:
    y, _ = clicks(14.0, 120.0, seed=5)
    mel = mel_of(y)
    a, b = BeatTracker(), BeatTracker()
    a.feed(mel[:400])
    c = a.copy()
    a.feed(mel[400:])
    b.feed(mel)
    assert np.array_equal(a.beats(300, 900), b.beats(300, 900)) and a.bpm == b.bpm
    assert c.n_frames == 400  # the copy did not move with the original
    c.feed(mel[400:])
    assert np.array_equal(c.beats(300, 900), a.beats(300, 900))
    a.reset()
    assert a.n_frames == 0 and a.beats(0, 100).size == 0


def test_noise_gives_a_low_confidence_and_silence_no_beats() -> None:
    rng = np.random.default_rng(1)
    tr = BeatTracker()
    tr.feed(mel_of(rng.normal(0, 0.1, 20 * SR).astype(np.float32)))
    assert tr.confidence < 0.2
    quiet = BeatTracker()
    quiet.feed(mel_of(np.zeros(10 * SR, np.float32)))
    assert quiet.beats(0, quiet.n_frames + 240).size == 0 and quiet.confidence == 0.0


def test_history_that_was_overwritten_is_refused() -> None:
    tr = BeatTracker(cfg=BeatTrackConfig(ring_seconds=16))
    y, _ = clicks(30.0, 120.0)
    tr.feed(mel_of(y))
    with pytest.raises(ValueError):
        tr.beats(0, 100)


def test_config_is_checked() -> None:
    with pytest.raises(ConfigError):
        BeatTrackConfig(min_bpm=130.0)
    with pytest.raises(ConfigError):
        BeatTrackConfig(alpha=1.0)
    with pytest.raises(ConfigError):
        BeatTrackConfig(chain_margin=-0.1)


def test_the_chain_followed_is_kept_until_another_scores_clearly_above_it() -> None:
    """Two chains a quarter of a beat apart (a pickup before every beat) whose scores are within a few per cent: the
    newest pickup leading for a moment does not move the chain; a clear lead, or no hysteresis, does."""
    from engine.music.beatcore import chain_end

    period, ring = 31.0, 512
    cs = np.zeros(ring)
    for b in (100, 131):  # the beats of the chain followed
        cs[b - 2: b + 3] = [0.5, 1.2, 1.89, 1.2, 0.5]
    cs[154] = 1.945  # the pickup, 8 frames before the next beat (162), heard 3 frames ago
    assert chain_end(cs, 157, period, 1.25, 131, 0.05) == 131
    assert chain_end(cs, 157, period, 1.25, 131, 0.0) == 154  # no hysteresis: the chain jumps to the pickup
    assert chain_end(cs, 157, period, 1.25, -1, 0.05) == 154  # nothing followed yet: the best score
    cs[154] = 2.2  # a clear lead (16 %) moves it
    assert chain_end(cs, 157, period, 1.25, 131, 0.05) == 154
    cs[154] = 1.945
    cs[160: 165] = [0.5, 1.2, 1.92, 1.2, 0.5]  # the next beat heard with its eighth: the chain goes on to it, though
    assert chain_end(cs, 168, period, 1.25, 131, 0.05) == 162  # the pickup still scores a little more
    assert chain_end(cs, 168, period, 1.25, 131, 0.0) == 154


def test_past_the_end_the_beats_are_mirrored_like_the_music() -> None:
    y, _ = clicks(10.0, 120.0)
    mel = mel_of(y)
    n = mel.shape[0]
    tr = BeatTracker()
    tr.feed(mel)
    t = 8  # window [8 s, 12 s): 2 s past the end
    got = window_beats(tr, t * FPS, t * FPS + 240, total=n)
    real = tr.beats(0, n)
    head = got[got < n]
    assert np.array_equal(head, real[real >= t * FPS])
    tail = got[got >= n]
    mirrored = 2 * n - 1 - real
    assert tail.size and np.allclose(np.sort(2 * n - 1 - tail), real[(mirrored >= n) & (mirrored < (t + 4) * FPS)])


def test_the_window_cue_and_the_node_beats() -> None:
    y, times = clicks(12.0, 120.0)
    mel = mel_of(y)
    wins = MelWindows(RATES)
    wins.extend(mel[: 9 * FPS])
    music = MusicTracker(RATES)
    cue = music.cue(wins, 5)  # window [5, 9) s: all heard
    assert music.tracker.n_frames == 9 * FPS
    assert cue.bumps.shape == (80,) and cue.period == pytest.approx(30.0, rel=0.01)
    assert np.allclose(cue.bumps, beat_curve((cue.beats - 5 * FPS) / 3, 80))
    s = node_music_beats(cue, 5, RATES)
    assert s.size == 2 and ((s >= 0) & (s < 1)).all()
    assert phase_errors(5 * FPS + s * FPS, times).max() < 0.05
    later = music.cue(wins, 7)  # window [7, 11) s: its last two seconds are carried on, not heard
    assert music.tracker.n_frames == 9 * FPS and (later.beats > 9 * FPS).any()
    assert phase_errors(later.beats, times).max() < 0.05
    with pytest.raises(RuntimeError):
        MusicTracker(RATES).cue(wins, 12, base_frames=60)  # a tracker behind the kept mel says so


def test_tempo_target_weights_each_source_by_its_confidence() -> None:
    d = np.linspace(0.2, 0.9, 80)
    bumps = beat_curve(np.arange(5.0, 80.0, 10.0), 80)
    cue = BeatCue(np.arange(5.0, 80.0, 10.0) * 3, bumps, 1.0, 30.0)
    near, far = np.full(100, 0.05), np.full(100, 1.0)  # music like the training songs / unlike them
    q, w = tempo_target(d, cue, far, EngineConfig())
    assert w == pytest.approx(1.0, abs=1e-6) and np.allclose(q, bumps, atol=1e-6)  # T_m out of its domain
    q, w = tempo_target(d, cue, near, EngineConfig())
    assert 0.4 < w < 0.6 and np.allclose(q, w * bumps + (1 - w) * d)
    unsure = BeatCue(cue.beats, bumps, 0.1, 30.0)
    _, w_unsure = tempo_target(d, unsure, near, EngineConfig())
    assert w_unsure < w
    q, w = tempo_target(d, cue, far, EngineConfig(tempo_target="tm"))
    assert w == 0.0 and np.array_equal(q, d)  # the paper's variant
    q, w = tempo_target(d, cue, near, EngineConfig(tempo_target="tracker"))
    assert w == 1.0 and np.array_equal(q, bumps)
    none = BeatCue(np.zeros(0), np.zeros(80), 0.0, 30.0)
    q, w = tempo_target(d, none, far, EngineConfig(tempo_target="tracker"))
    assert w == 0.0 and np.array_equal(q, d)
    with pytest.raises(ConfigError):
        EngineConfig(tempo_target="beats")


def test_window_cue_of_an_empty_tracker() -> None:
    cue = window_cue(BeatTracker(), 0)
    assert cue.beats.size == 0 and np.array_equal(cue.bumps, np.zeros(80)) and cue.confidence == 0.0


def accented(seconds: float, bpm: float, bar: int, seed: int = 0) -> np.ndarray:
    """Clicks on every beat, the first of every ``bar`` beats four times as loud (a bar of three or four)."""
    rng = np.random.default_rng(seed)
    y = rng.normal(0, 0.01, int(round(SR * seconds))).astype(np.float32)
    for k, t in enumerate(np.arange(0.3, seconds, 60.0 / bpm)):
        i = int(t * SR)
        y[i: i + 800] += rng.normal(0, 0.5 if k % bar == 0 else 0.12, len(y[i: i + 800])).astype(np.float32)
    return y


@pytest.mark.parametrize("bpm", [90.0, 120.0])
def test_the_meter_of_a_bar_of_three_leans_triple_and_of_four_duple(bpm: float) -> None:
    out = {}
    for bar in (3, 4):
        tr = BeatTracker(RATES)
        tr.feed(mel_of(accented(16.0, bpm, bar)))
        out[bar] = tr.triple_meter()
        assert abs(tr.bpm / bpm - 1.0) < 0.05 or abs(tr.bpm / bpm - 2.0) < 0.1 or abs(tr.bpm / bpm - 0.5) < 0.05
    assert out[3] > 0.05 and out[4] < 0.0, out
    assert BeatTracker(RATES).triple_meter() == 0.0  # nothing heard yet
    cue = window_cue(tr, 8)
    assert cue.triple == tr.triple_meter()
