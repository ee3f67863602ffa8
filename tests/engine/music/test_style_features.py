"""The style features of a window: their names and ranges, and that tempo, meter and beat phase read what is played."""

import numpy as np

from engine.config import RATES
from engine.music.beattrack import BeatCue
from engine.music.style_features import FEATURE_NAMES, N_FEATURES, cue_bpm, style_features


def click_mel(bpm: float, offbeat: bool = False, seconds: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """A mel window (240, 96) dB of clicks at ``bpm`` (louder low bands), and the beat frames; with ``offbeat``
    the clicks fall half a beat after the beats (the beats stay where they were)."""
    fps = RATES.mel_fps
    n = int(seconds * fps)
    mel = np.full((n, RATES.n_mels), -60.0)
    period = 60.0 * fps / bpm
    beats = np.arange(0.0, n, period)
    for b in beats + (period / 2 if offbeat else 0.0):
        i = int(round(b))
        if i < n:
            mel[i, :] = 0.0
            mel[i, :12] = 10.0
    return mel, beats


def cue_for(beats: np.ndarray, bpm: float, triple: float = 0.0, start: float = 0.0) -> BeatCue:
    return BeatCue(beats + start, np.zeros(RATES.window_frames), 0.9, 60.0 * RATES.mel_fps / bpm, triple, start)


def test_names_and_shape() -> None:
    mel, beats = click_mel(120.0)
    f = style_features(mel, cue_for(beats, 120.0), RATES)
    assert f.shape == (N_FEATURES,) == (len(FEATURE_NAMES),)
    assert np.isfinite(f).all()
    assert len(set(FEATURE_NAMES)) == N_FEATURES


def test_tempo_meter_and_confidence_come_from_the_cue() -> None:
    mel, beats = click_mel(90.0)
    f = dict(zip(FEATURE_NAMES, style_features(mel, cue_for(beats, 90.0, triple=0.15), RATES), strict=True))
    assert abs(f["tempo_log2"] - np.log2(90.0 / 120.0)) < 1e-9
    assert f["triple"] == 0.15 and f["confidence"] == 0.9
    assert abs(f["tempo_sin"] ** 2 + f["tempo_cos"] ** 2 - 1.0) < 1e-9


def test_no_cue_leaves_the_tempo_features_zero() -> None:
    mel, _ = click_mel(120.0)
    f = dict(zip(FEATURE_NAMES, style_features(mel, None, RATES), strict=True))
    for k in ("tempo_log2", "tempo_sin", "tempo_cos", "triple", "confidence", "acf1", "phase0", "phase2"):
        assert f[k] == 0.0, k
    assert cue_bpm(None) == 0.0


def test_beat_phase_tells_on_beat_from_off_beat_clicks() -> None:
    """Clicks on the beat weigh phase 0; the same clicks half a beat late weigh phase 2 (the off-beat 8th). The
    window's absolute start (cue.start) does not change it."""
    for start in (0.0, 600.0):
        on_mel, beats = click_mel(120.0)
        on = dict(zip(FEATURE_NAMES, style_features(on_mel, cue_for(beats, 120.0, start=start)), strict=True))
        off_mel, _ = click_mel(120.0, offbeat=True)
        off = dict(zip(FEATURE_NAMES, style_features(off_mel, cue_for(beats, 120.0, start=start)), strict=True))
        assert on["phase0"] > 0.9 and off["phase2"] > 0.9


def test_onset_autocorrelation_peaks_at_the_beat() -> None:
    mel, beats = click_mel(120.0)
    f = dict(zip(FEATURE_NAMES, style_features(mel, cue_for(beats, 120.0)), strict=True))
    assert f["acf1"] > 0.5 and f["acf2"] > 0.5
    assert f["acf0.5"] < 0.2 and f["acf0.25"] < 0.2
    assert f["onset_low_share"] > 1.0  # the low bands click louder
