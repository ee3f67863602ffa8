"""The listener's harmony features: a held chord holds its peaks and its bands, a gliding voice does neither; a
hum holds them too but never renews them, chords that change do."""

from __future__ import annotations

import numpy as np

from engine.config import RATES
from engine.evaluation.soundscape import at_db, quiet_sound
from engine.music.features import LogMel
from engine.music.listen_features import FEATURE_NAMES, ListenFeatureConfig, ListenFeatures

SR = RATES.sample_rate


def _tones(f0: np.ndarray, harmonics: int = 6) -> np.ndarray:
    """(n,) a harmonic tone following the per-sample fundamental ``f0`` (Hz), harmonics falling 1/h."""
    phase = 2 * np.pi * np.cumsum(f0) / SR
    return sum(np.sin(h * phase) / h for h in range(1, harmonics + 1))


def soft_waltz(seconds: float, rng: np.random.Generator) -> np.ndarray:
    """Sustained three-note chords changing every 1.5 s, swelling once per beat (0.5 s): soft strings."""
    n = int(seconds * SR)
    t = np.arange(n) / SR
    chords = ((220.0, 277.2, 329.6), (196.0, 246.9, 293.7), (174.6, 220.0, 261.6), (196.0, 246.9, 329.6))
    y = np.zeros(n)
    for i in range(int(np.ceil(seconds / 1.5))):
        a, b = int(i * 1.5 * SR), min(int((i + 1) * 1.5 * SR), n)
        for f in chords[int(rng.integers(len(chords)))]:
            y[a:b] += _tones(np.full(b - a, f))
    env = 0.55 + 0.45 * np.cos(2 * np.pi * t / 0.5) ** 2
    return y * env


def gliding_voice(seconds: float, rng: np.random.Generator) -> np.ndarray:
    """A voice-like tone: its fundamental glides (100-180 Hz), syllables of 0.12-0.3 s with short gaps."""
    n = int(seconds * SR)
    t = np.arange(n) / SR
    f0 = 140.0 + 40.0 * np.sin(2 * np.pi * 2.7 * t) * np.sin(2 * np.pi * 0.31 * t + 1.0)
    gate = np.zeros(n)
    at = 0
    while at < n:
        syl = int(rng.uniform(0.12, 0.3) * SR)
        gate[at: at + syl] = np.hanning(syl)[: n - at]
        at += syl + int(rng.uniform(0.03, 0.12) * SR)
    return _tones(f0) * gate


def _feature(audio: np.ndarray, name: str, cfg: ListenFeatureConfig | None = None) -> np.ndarray:
    mel = LogMel(RATES).offline(np.asarray(audio, np.float32))
    return ListenFeatures(RATES, cfg or ListenFeatureConfig()).feed(mel)[:, FEATURE_NAMES.index(name)]


def test_a_held_chord_holds_and_recurs_a_gliding_voice_does_not() -> None:
    rng = np.random.default_rng(0)
    room = quiet_sound("room", 12.0, rng, -60.0)
    chord = _feature(at_db(soft_waltz(12.0, rng), -30.0) + room, "hold3")[30:]
    voice = _feature(at_db(gliding_voice(12.0, rng), -30.0) + room, "hold3")[30:]
    assert np.nanmedian(chord) > 0.3 > 0.1 > np.nanmedian(voice), (np.nanmedian(chord), np.nanmedian(voice))
    chord = _feature(at_db(soft_waltz(12.0, rng), -30.0) + room, "recur")[30:]
    voice = _feature(at_db(gliding_voice(12.0, rng), -30.0) + room, "recur")[30:]
    assert np.nanmedian(chord) > np.nanmedian(voice) + 0.1, (np.nanmedian(chord), np.nanmedian(voice))


def test_harmony_features_wait_for_their_windows() -> None:
    """NaN until the current sound has lasted long enough (0.6 s for hold3, 1.5 s for recur), then in [0, 1]."""
    rng = np.random.default_rng(1)
    y = np.concatenate([quiet_sound("silence", 2.0, rng, -90.0), at_db(soft_waltz(4.0, rng), -20.0)])
    for name, ready in (("hold3", 0.6), ("recur", 1.5), ("renew", 1.5)):
        v = _feature(y, name)
        start = 20  # the chord starts at listener frame 20 (2 s; the mel frame before it hears its onset)
        assert np.isnan(v[start: start + round(ready * 10) - 2]).all(), (name, v[start: start + 20])
        later = v[start + round(ready * 10) + 1:]
        assert np.isfinite(later).all() and ((later >= 0) & (later <= 1)).all(), name


def test_changing_chords_renew_a_hum_does_not() -> None:
    rng = np.random.default_rng(2)
    chord = _feature(at_db(soft_waltz(12.0, rng), -30.0) + quiet_sound("room", 12.0, rng, -60.0), "renew")[30:]
    hum = _feature(quiet_sound("hum", 12.0, rng, -40.0), "renew")[30:]
    hum_hold = _feature(quiet_sound("hum", 12.0, rng, -40.0), "hold3")[30:]
    assert np.nanmedian(hum_hold) > 0.5  # a hum is held: hold3 alone cannot tell it from music
    assert np.nanmax(hum) < 0.05 < np.nanmean(chord), (np.nanmax(hum), np.nanmean(chord))


def test_held_changing_notes_do_not_raise_the_noise_floor() -> None:
    """A soft waltz of held chords stays further above the floor it came in on than it would if the floor rose
    through it (a floor that never calls a block tonal); a steady noise and a hum still become the floor."""
    rng = np.random.default_rng(3)
    room = quiet_sound("room", 4.0, rng, -65.0)
    y = np.concatenate([room, at_db(soft_waltz(14.0, rng), -40.0)])
    waltz = _feature(y, "excess")
    rising = _feature(y, "excess", ListenFeatureConfig(floor_hold=2.0))
    noise = _feature(np.concatenate([room, quiet_sound("pink", 14.0, rng, -40.0)]), "excess")
    hum = _feature(np.concatenate([room, quiet_sound("hum", 14.0, rng, -40.0)]), "excess")
    late = slice(40 + 80, None)  # 8 s into the sound: a 5-s floor has long adapted to a room's sound
    assert np.median(waltz[late]) > np.median(rising[late]) + 2.0, (np.median(waltz[late]), np.median(rising[late]))
    assert np.median(noise[late]) < 2.0 and np.median(hum[late]) < 2.0, (np.median(noise[late]), np.median(hum[late]))
