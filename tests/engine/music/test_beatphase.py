"""Beat, not off-beat: a synthetic trap (kick on the beat, a louder hi-hat on the off-beat), a bar of silence or room
noise inside a charted song, and the phase check's switch (with no flapping) on the causal beat tracker."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.signal import butter, sosfilt

from engine.config import RATES
from engine.music.beattrack import BeatTrackConfig, BeatTracker
from engine.music.features import LogMel

SR = RATES.sample_rate
FPS = RATES.mel_fps
CHARTS = {"Ace_of_Beat_-_B-Happy.ogg": (134.0, 0.0), "Juan_Linietsky_-_The_Second_Comeback.ogg": (116.052, 8.283)}
LEAD_S = 0.3  # the server's lead: at latency 0 the node for second t is chosen from the audio up to t - 0.3 s


def trap(seconds: float, bpm: float, hat_gain: float = 2.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A kick (150 -> 50 Hz sweep) on every beat and a hi-hat (noise above 4 kHz, ``hat_gain`` times the kick's peak)
    on every off-beat, over faint noise. Returns (audio float32, beat times s)."""
    rng = np.random.default_rng(seed)
    n = int(seconds * SR)
    y = rng.normal(0, 0.003, n)
    tk = np.arange(int(0.25 * SR)) / SR
    kick = np.sin(2 * np.pi * np.cumsum(50 + 100 * np.exp(-tk / 0.03)) / SR) * np.exp(-tk / 0.12)
    sos = butter(4, 4000, "highpass", fs=SR, output="sos")
    th = np.arange(int(0.06 * SR)) / SR
    beat = 60.0 / bpm
    times = np.arange(0.5, seconds - 0.3, beat)
    for t in times:
        i = int(t * SR)
        y[i: i + kick.size] += 0.4 * kick[: n - i]
        j = int((t + beat / 2) * SR)
        hat = sosfilt(sos, rng.normal(0, 1, th.size)) * np.exp(-th / 0.015)
        y[j: j + th.size] += (hat / np.abs(hat).max() * 0.4 * hat_gain)[: max(0, n - j)]
    return y.astype(np.float32), times


def stream_beats(mel: np.ndarray, cfg: BeatTrackConfig | None = None) -> np.ndarray:
    """Beat times (s) as the stream gives them at latency 0: node t's beats in [t, t + 1) from what was heard up to
    t - LEAD_S (the mel frames complete by then), the same feeding as MusicTracker."""
    tr = BeatTracker(RATES, cfg or BeatTrackConfig())
    out = []
    for t in range(-(-mel.shape[0] // FPS)):
        samples = int(round((t - LEAD_S) * SR))
        heard = min(mel.shape[0], max(0, (samples - RATES.n_fft // 2) // RATES.mel_hop + 1))
        if heard > tr.n_frames:
            tr.feed(mel[tr.n_frames: heard])
        out.append(tr.beats(t * FPS, (t + 1) * FPS) / FPS)
    return np.concatenate(out)


def f_measure(est: np.ndarray, ref: np.ndarray, tol: float = 0.07) -> float:
    """One-to-one matches within ``tol`` s, F = 2PR / (P + R)."""
    est, ref = np.sort(est), np.sort(ref)
    used = np.zeros(ref.size, bool)
    hits = 0
    for e in est:
        i = int(np.searchsorted(ref, e))
        cands = [j for j in (i - 1, i) if 0 <= j < ref.size and not used[j] and abs(ref[j] - e) <= tol]
        if cands:
            used[min(cands, key=lambda c: abs(ref[c] - e))] = True
            hits += 1
    return 0.0 if hits == 0 else 2 * hits / (est.size + ref.size)


def off_share(est: np.ndarray, bpm: float, first: float) -> float:
    """Beats nearer the half-beat than the beat."""
    ph = ((est - first) * bpm / 60.0) % 1.0
    return float(((ph > 0.25) & (ph < 0.75)).mean())


@pytest.mark.parametrize("bpm", [100.0, 120.0, 128.0])
def test_the_trap_kick_on_the_beat_and_a_louder_hi_hat_on_the_off_beat(bpm: float) -> None:
    y, times = trap(40.0, bpm)
    mel = LogMel(RATES).offline(y)
    est = stream_beats(mel)
    est = est[est >= times[0] - 0.07]
    assert f_measure(est, times) >= 0.9
    assert off_share(est, bpm, times[0]) < 0.1
    tr = BeatTracker()
    tr.feed(mel)
    assert tr.offbeat_chain in (True, False) and tr.phase_evidence != 0.0  # the check ran


def test_the_check_switches_once_and_does_not_flap() -> None:
    """Hi-hats alone for 12 s (nothing tells beat from off-beat), then the kick comes in on the other phase:
    the output moves to the kick within a few seconds and stays there."""
    bpm = 120.0
    y, times = trap(36.0, bpm)
    hats_only, _ = trap(36.0, bpm, seed=1)
    rng = np.random.default_rng(2)
    sos = butter(4, 4000, "highpass", fs=SR, output="sos")
    hats = sosfilt(sos, hats_only).astype(np.float32)  # the trap's hats (and its noise floor), no kick
    y = np.concatenate([hats[: 12 * SR], y[12 * SR:]]) + rng.normal(0, 0.001, y.size).astype(np.float32)
    mel = LogMel(RATES).offline(y)
    est = stream_beats(mel)
    late = est[est >= 18.0]
    assert f_measure(late, times[times >= 18.0]) >= 0.95
    tr = BeatTracker()
    states = []
    for k in range(0, mel.shape[0], 30):
        tr.feed(mel[k: k + 30])
        if k >= 18 * FPS:
            states.append(tr.beats(tr.n_frames - 60, tr.n_frames).size and off_share(
                tr.beats(tr.n_frames - 60, tr.n_frames) / FPS, bpm, times[0]) < 0.5)
    assert all(states)  # on the kick at every check from 18 s on: no flapping back


def song(music_dir: Path, name: str) -> np.ndarray:
    from stream.storage.audio_io import load_audio

    p = music_dir / name
    if not p.exists():
        pytest.skip(f"{p} not found")
    return load_audio(p, SR)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CHARTS))
def test_both_charted_songs_at_latency_0(music_dir: Path, name: str) -> None:
    bpm, first = CHARTS[name]
    y = song(music_dir, name)
    est = stream_beats(LogMel(RATES).offline(y))
    dur = y.size / SR
    est = est[(est >= first - 0.07) & (est < dur)]
    ref = first + np.arange(int((dur - first) * bpm / 60) + 1) * 60 / bpm
    assert f_measure(est, ref[ref < dur]) >= 0.9
    assert off_share(est, bpm, first) < 0.1


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["silence", "room noise"])
@pytest.mark.parametrize("name", sorted(CHARTS))
def test_a_bar_of_silence_or_room_noise_keeps_tempo_and_phase(music_dir: Path, name: str, kind: str) -> None:
    """Issue 20: the song stops for one bar (silence, or a quiet room at -50 dBFS) and resumes on its beat."""
    bpm, first = CHARTS[name]
    y = song(music_dir, name)
    bar = 4 * 60.0 / bpm
    at = first + 32 * bar  # a bar line about a minute in
    z = y[: int((at + 30) * SR)].copy()
    n = int(round(bar * SR))
    z[int(at * SR): int(at * SR) + n] = 0.0 if kind == "silence" else np.random.default_rng(0).normal(
        0, 10 ** (-50 / 20), n).astype(np.float32)
    mel = LogMel(RATES).offline(z)
    tr = BeatTracker()
    tr.feed(mel[: int(at * FPS)])
    before = tr.bpm
    tr.feed(mel[int(at * FPS): int((at + bar) * FPS)])
    assert tr.bpm == pytest.approx(before, rel=0.002)  # the tempo has not drifted over the break
    est = stream_beats(mel)
    lo, hi = at + bar, at + bar + 20.0
    ref = first + np.arange(int(hi * bpm / 60) + 2) * 60 / bpm
    got = est[(est >= lo) & (est < hi)]
    assert f_measure(got, ref[(ref >= lo) & (ref < hi)]) >= 0.9
    assert f_measure(got[got < lo + 4], ref[(ref >= lo) & (ref < lo + 4)]) >= 0.8  # on its beat at once
