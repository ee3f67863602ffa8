"""The listen features' restarts: a new sound restarts the content windows where it began, swelling in or not."""

from __future__ import annotations

import dataclasses

import numpy as np

from engine.config import RATES
from engine.music.listen_features import FEATURE_NAMES, ListenFeatureConfig, ListenFeatures

HOP = ListenFeatureConfig().frame_hop  # mel frames per listener frame
RAMP = dataclasses.replace(ListenFeatureConfig(), jump_ramp=2)  # the rise rule on (off by default)


def _mel(rise: list[float], rng: np.random.Generator) -> np.ndarray:
    """3 s of a steady hum (log-mel within 1 dB), then listener frames ``rise`` dB above it, then a sound 25 dB
    above it that varies as a voice does; (n, n_mels) dB."""
    base = -70.0 + rng.uniform(-0.5, 0.5, (30 * HOP, 1))
    ramp = np.repeat(np.asarray(rise, float), HOP).reshape(-1, 1) - 70.0
    voice = -45.0 + rng.uniform(-8.0, 8.0, (40 * HOP, 1))
    return np.vstack([base, ramp, voice]) + rng.uniform(-0.2, 0.2, (1, RATES.n_mels))


def _evar(mel: np.ndarray, cfg: ListenFeatureConfig | None = None) -> np.ndarray:
    """The listener frames' evar (its window restarts with the sound; NaN for its first 0.5 s)."""
    x = ListenFeatures(RATES, cfg or ListenFeatureConfig()).feed(mel.astype(np.float32))
    return x[:, FEATURE_NAMES.index("evar")]


def test_a_sound_that_swells_in_restarts_the_windows_where_it_began() -> None:
    """A voice's first syllable often rises over a frame or two (one speech start over a hum rose 6.7 dB, then
    10): the content windows restart at the start of the rise, as they do at a jump, so the voice is judged on the
    voice alone. Without the rise rule (jump_ramp 0, the default) the windows run on over the hum."""
    rng = np.random.default_rng(0)
    ready = 5  # listener frames of a sound before evar is defined (0.5 s)
    for rise in ([], [7.0], [7.0, 9.0]):
        mel = _mel(rise, rng)
        start, jump = 30, 30 + len(rise)  # the listener frames where the sound began and where it jumped
        ev = _evar(mel, RAMP)
        # causal: the frames of the rise were judged before the jump was heard; from the jump on, the windows
        # hold the sound from its start only (had they restarted at the jump, evar would wait 0.5 s from there)
        assert np.isnan(ev[jump: start + ready - 1]).all() and np.isfinite(ev[start + ready - 1:]).all(), \
            (rise, ev[start - 2: start + 8])
        old = _evar(mel, dataclasses.replace(ListenFeatureConfig(), jump_ramp=0))
        restarted = bool(np.isnan(old[jump]))
        assert restarted == (not rise), (rise, old[start - 2: start + 8])  # a plain jump restarts without the rule


def test_a_rise_within_the_steady_stretch_is_part_of_it() -> None:
    """A frame that rises less than steady_db over the stretch keeps it steady: the windows restart at the jump."""
    rng = np.random.default_rng(1)
    for rise in ([0.3, 0.0], [4.0]):
        ev = _evar(_mel(rise, rng), RAMP)
        jump = 30 + len(rise)
        assert np.isfinite(ev[jump - 1]) and np.isnan(ev[jump: jump + 4]).all() and np.isfinite(ev[jump + 4]), \
            (rise, ev[28: 40])
