"""What a 4-s music window says about its dance style: timbre, tempo, meter and rhythm features for the style heads."""

from __future__ import annotations

import math

import numpy as np

from ..config import RATES, Rates
from .beattrack import BeatCue

N_BANDS = 12
"""Coarse spectral bands of the timbre features (the 96 mel bands in 12 groups of 8)."""
PHASE_BINS = 4
"""Beat phases of the rhythm pattern: on the beat, the 16th after it, the off-beat 8th, the 16th before."""
ACF_LAGS = (0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0)
"""Lags of the onset autocorrelation, in beats: syncopation, the 8th-note subdivision, the bar."""
FEATURE_NAMES: tuple[str, ...] = (
    *(f"band{i}" for i in range(N_BANDS)),           # mean level per band, minus the window's mean (timbre)
    *(f"band_std{i}" for i in range(N_BANDS)),       # the level's std over time per band (dynamics)
    "level_std", "flatness",                         # overall loudness variation; spectral flatness proxy
    "onset_mean", "onset_cv", "onset_low_share",     # onset strength, its evenness, share below ~300 Hz
    *(f"acf{lag:g}" for lag in ACF_LAGS),            # onset autocorrelation at beat lags
    *(f"phase{i}" for i in range(PHASE_BINS)),       # onset strength by beat phase, normalised
    "tempo_log2", "tempo_sin", "tempo_cos",          # tracked tempo (log2 of bpm / 120) and folded by octave
    "triple", "confidence",                          # the tracker's meter and confidence
)
N_FEATURES = len(FEATURE_NAMES)


def onset_envelope(mel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Spectral flux of a mel window (F, M) dB: the mean positive change over all bands and over the lowest
    eighth of the bands, (F - 1,) each."""
    d = np.maximum(np.diff(np.asarray(mel, np.float64), axis=0), 0.0)
    low = max(1, d.shape[1] // 8)
    return d.mean(axis=1), d[:, :low].mean(axis=1)


def _acf(x: np.ndarray, lag: float) -> float:
    """Normalised autocorrelation of a mean-removed series at a fractional lag (linear between the two)."""
    n = x.shape[0]
    e = float(np.dot(x, x))
    if e <= 0 or lag >= n - 1 or lag <= 0:
        return 0.0
    k = int(math.floor(lag))
    f = lag - k

    def at(j: int) -> float:
        return float(np.dot(x[:-j], x[j:])) / (n - j) if j > 0 else e / n

    return ((1 - f) * at(k) + f * at(k + 1)) / (e / n)


def cue_bpm(cue: BeatCue | None, rates: Rates = RATES) -> float:
    """The tracked tempo of a window's cue in bpm; 0 when unknown (no cue, no beats)."""
    if cue is None or not cue.beats.size or not cue.period > 0:
        return 0.0
    return 60.0 * rates.mel_fps / float(cue.period)


def style_features(mel: np.ndarray, cue: BeatCue | None, rates: Rates = RATES) -> np.ndarray:
    """(N_FEATURES,) float64 of one window: ``mel`` (240, 96) dB and the beat tracker's ``cue`` for it (None or
    no beats: the tempo, meter and rhythm features are 0). Names and order: FEATURE_NAMES."""
    m = np.asarray(mel, np.float64)
    fps = rates.mel_fps
    bpm = cue_bpm(cue, rates)
    bands = m[:, : (m.shape[1] // N_BANDS) * N_BANDS].reshape(m.shape[0], N_BANDS, -1).mean(axis=2)  # (F, 12)
    prof = bands.mean(axis=0)
    level = m.mean(axis=1)
    lin = np.power(10.0, (m - m.max()) / 10.0).mean(axis=0)  # per band power, relative
    flat = float(np.exp(np.mean(np.log(lin + 1e-12))) / (lin.mean() + 1e-12))
    onset, low = onset_envelope(m)
    om = float(onset.mean())
    feats = [*(prof - prof.mean()), *bands.std(axis=0), float(level.std()), flat, om,
             float(onset.std() / om) if om > 0 else 0.0, float(low.mean() / om) if om > 0 else 0.0]
    period = 60.0 * fps / bpm if bpm > 0 else 0.0
    x = onset - onset.mean()
    feats += [_acf(x, lag * period) if period > 0 else 0.0 for lag in ACF_LAGS]
    phase = np.zeros(PHASE_BINS)
    b = np.sort(np.asarray(cue.beats, np.float64)) - cue.start if cue is not None and bpm > 0 else np.zeros(0)
    if b.size:
        frames = np.arange(onset.shape[0]) + 1.0  # onset[i] is the change into frame i + 1
        ph = ((frames - b[0]) / period) % 1.0
        idx = np.floor(ph * PHASE_BINS + 0.5).astype(np.int64) % PHASE_BINS
        counts = np.bincount(idx, weights=onset, minlength=PHASE_BINS).astype(np.float64)
        phase = counts / max(float(counts.sum()), 1e-12)
    feats += list(phase)
    known = cue is not None and bpm > 0
    lt = math.log2(bpm / 120.0) if known else 0.0
    feats += [lt, math.sin(2 * math.pi * lt) if known else 0.0, math.cos(2 * math.pi * lt) if known else 0.0,
              float(cue.triple) if cue is not None and known else 0.0,
              float(cue.confidence) if cue is not None else 0.0]
    return np.asarray(feats, np.float64)
