"""The phase evidence tells a kick from a bass: a trance pattern (a louder sustained bass on the off-beat), a bass
line that fills the beat, a quiet intro whose low band is a small part of it; and a syncopated passage is not a
song change. All on synthetic signals, through the causal beat tracker as the stream feeds it."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import butter, sosfilt
from test_beatphase import f_measure, off_share, stream_beats

from engine.config import RATES
from engine.music.beattrack import BeatTrackConfig, BeatTracker
from engine.music.features import LogMel

SR = RATES.sample_rate
FPS = RATES.mel_fps


def _kick(rng: np.random.Generator, click: float = 0.3) -> np.ndarray:
    """150 -> 50 Hz sweep (amplitude decay 0.12 s) with a 1-4 kHz click."""
    tk = np.arange(int(0.25 * SR)) / SR
    kick = np.sin(2 * np.pi * np.cumsum(50 + 100 * np.exp(-tk / 0.03)) / SR) * np.exp(-tk / 0.12)
    c = sosfilt(butter(2, [1000, 4000], "bandpass", fs=SR, output="sos"), rng.normal(0, 1, tk.size))
    c *= np.exp(-tk / 0.004)
    return kick + click * c / np.abs(c).max()


def _hat(rng: np.random.Generator) -> np.ndarray:
    th = np.arange(int(0.06 * SR)) / SR
    h = sosfilt(butter(4, 4000, "highpass", fs=SR, output="sos"), rng.normal(0, 1, th.size)) * np.exp(-th / 0.015)
    return h / np.abs(h).max()


def _bass(beats: float, bpm: float, hz: float = 55.0) -> np.ndarray:
    """A saw note low-passed at 250 Hz, ``beats`` long, 5 ms attack, 10 ms release, peak 1."""
    tb = np.arange(int(beats * 60.0 / bpm * SR)) / SR
    env = np.minimum(1, tb / 0.005) * np.minimum(1, (tb[-1] - tb) / 0.01)
    b = sosfilt(butter(4, 250, "lowpass", fs=SR, output="sos"), (2 * ((hz * tb) % 1.0) - 1) * env)
    return b / np.abs(b).max()


def _add(y: np.ndarray, x: np.ndarray, t: float) -> None:
    i = int(t * SR)
    if i < y.size:
        y[i: i + x.size] += x[: y.size - i]


def trance(seconds: float, bpm: float, bass_gain: float = 2.0, note: float = 0.4, seed: int = 0
           ) -> tuple[np.ndarray, np.ndarray]:
    """Kick on the beat; on the off-beat a sustained bass (``note`` beats, ``bass_gain`` x the kick's peak) and a
    hi-hat twice the kick's peak (bench/bench_beats.py's ``trance``). Returns (audio float32, beat times s)."""
    rng = np.random.default_rng(seed)
    y = rng.normal(0, 0.003, int(seconds * SR))
    beat = 60.0 / bpm
    times = np.arange(0.5, seconds - 0.3, beat)
    kick, bass = _kick(rng), _bass(note, bpm)
    for t in times:
        _add(y, 0.4 * kick, t)
        _add(y, 0.8 * _hat(rng), t + beat / 2)
        _add(y, 0.4 * bass_gain * bass, t + beat / 2)
    return y.astype(np.float32), times


@pytest.mark.parametrize("bpm", [120.0, 138.0])
def test_trance_a_louder_sustained_bass_on_the_off_beat_does_not_outvote_the_kick(bpm: float) -> None:
    y, times = trance(40.0, bpm)
    mel = LogMel(RATES).offline(y)
    est = stream_beats(mel)
    est = est[est >= times[0] - 0.07]
    assert f_measure(est, times) >= 0.9
    assert off_share(est, bpm, times[0]) < 0.1


def test_trance_without_the_decay_cue_locks_on_the_bass() -> None:
    """What the decay weighting does: with every low-band onset counted alike the bass (twice the kick) wins."""
    y, times = trance(40.0, 120.0)
    est = stream_beats(LogMel(RATES).offline(y), BeatTrackConfig(decay_db=0.0))
    assert off_share(est[est >= times[0]], 120.0, times[0]) > 0.5


def _checks(mel: np.ndarray, cfg: BeatTrackConfig | None = None, after_s: float = 10.0) -> list[tuple[bool, float]]:
    """(output on the chain's half-beats, phase evidence) at every tempo update from ``after_s`` on."""
    tr = BeatTracker(RATES, cfg or BeatTrackConfig())
    out = []
    for k in range(0, mel.shape[0], 30):
        tr.feed(mel[k: k + 30])
        if tr.n_frames >= after_s * FPS:
            out.append((tr.offbeat_chain, tr.phase_evidence))
    return out


def test_a_bass_line_that_fills_the_beat_is_no_evidence() -> None:
    """Hi-hats on the beat over a rolling bass (a note on every sixteenth, the off-beat's as loud as the rest):
    the low band has onsets all over the beat, so the output stays on the hats' beat."""
    bpm, seconds = 128.0, 30.0
    rng = np.random.default_rng(3)
    y = rng.normal(0, 0.003, int(seconds * SR))
    beat = 60.0 / bpm
    note = _bass(0.25, bpm)
    for t in np.arange(0.5, seconds - 0.3, beat):
        _add(y, 0.8 * _hat(rng), t)
        for q in range(4):
            _add(y, 0.4 * note, t + q * beat / 4)
    checks = _checks(LogMel(RATES).offline(y.astype(np.float32)))
    assert not any(off for off, _ in checks)
    assert max(abs(d) for _, d in checks) < BeatTrackConfig().phase_margin


def test_the_low_band_of_a_quiet_intro_is_no_evidence() -> None:
    """A loud pad (440 and 660 Hz) with hi-hats on the beat and a low thump on the off-beat 25 dB under the pad:
    the low band is a small part of the music, so its onsets move nothing; counted in full (low_share_db off)
    they would move the output to the thump."""
    bpm, seconds = 120.0, 24.0
    rng = np.random.default_rng(4)
    n = int(seconds * SR)
    t = np.arange(n) / SR
    y = 0.3 * (np.sin(2 * np.pi * 440 * t) + np.sin(2 * np.pi * 660 * t)) + rng.normal(0, 0.003, n)
    beat = 60.0 / bpm
    thump = _kick(rng, click=0.0) * 10 ** (-25 / 20) * 0.6
    for b in np.arange(0.5, seconds - 0.3, beat):
        _add(y, 0.3 * _hat(rng), b)
        _add(y, thump, b + beat / 2)
    mel = LogMel(RATES).offline(y.astype(np.float32))
    assert not any(off for off, _ in _checks(mel))
    assert any(off for off, _ in _checks(mel, BeatTrackConfig(low_share_db=(0.0, 0.0))))


def _clicks(times: np.ndarray, seconds: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    y = rng.normal(0, 0.003, int(seconds * SR))
    th = np.arange(int(0.03 * SR)) / SR
    for t in times:
        _add(y, 0.5 * rng.normal(0, 1, th.size) * np.exp(-th / 0.005), t)
    return y.astype(np.float32)


@pytest.mark.parametrize("step", [0.75, 1.5])
def test_a_syncopated_passage_is_not_a_song_change(step: float) -> None:
    """A click on every beat at 120 BPM, then 8 s of a dotted pattern (a click every ``step`` beats, on the same
    sixteenth grid), then the beat again: no song change inside the passage (its onsets stay on the tracked
    sixteenths); without that guard (change_coherence 1) the tempo restarts inside it."""
    beat, a, b, seconds = 0.5, 16.0, 24.0, 40.0
    t1 = np.arange(0.5, a, beat)
    t2 = a + np.arange(0.0, b - a, step * beat)
    t3 = np.arange(t1[-1] + beat * np.ceil((b - t1[-1]) / beat), seconds - 0.3, beat)
    mel = LogMel(RATES).offline(_clicks(np.concatenate([t1, t2, t3]), seconds))

    def changes(cfg: BeatTrackConfig) -> list[int]:
        tr, out = BeatTracker(RATES, cfg), []
        for k in range(0, mel.shape[0], 30):
            tr.feed(mel[k: k + 30])
            if tr.last_change is not None and (not out or out[-1] != tr.last_change):
                out.append(tr.last_change)
        return out

    def inside(cfg: BeatTrackConfig) -> list[int]:  # changes detected while the passage plays (4 s after their start)
        return [c for c in changes(cfg) if a * FPS <= c + 4 * FPS < (b + 2) * FPS]

    assert inside(BeatTrackConfig()) == []
    assert inside(BeatTrackConfig(change_coherence=1.0))


def test_the_new_evidence_does_not_depend_on_how_the_frames_were_split() -> None:
    """The decay weighting (written a tenth of a second late) and the low band's share keep it split-invariant."""
    y, _ = trance(20.0, 128.0)
    mel = LogMel(RATES).offline(y)
    whole = BeatTracker()
    whole.feed(mel)
    parts = BeatTracker()
    rng = np.random.default_rng(5)
    k = 0
    while k < mel.shape[0]:
        step = int(rng.integers(1, 50))
        parts.feed(mel[k: k + step])
        k += step
    for name in ("_ints", "_flt", "_odf", "_lodf", "_loud", "_tot", "_cs", "_back", "_post"):
        np.testing.assert_array_equal(getattr(whole, name), getattr(parts, name))
    np.testing.assert_array_equal(whole.beats(mel.shape[0] - 240, mel.shape[0] + 60),
                                  parts.beats(mel.shape[0] - 240, mel.shape[0] + 60))
