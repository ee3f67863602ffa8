"""The listener's numba kernel gives the numpy formulas' features (tests/engine/music/listen_reference.py), NaN where
they are NaN, on music, speech, a quiet room and the restarts between them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from listen_reference import reference_vector

from engine.config import RATES
from engine.evaluation.soundscape import Part, at_db, build_mix, quiet_sound
from engine.music.features import LogMel
from engine.music.listen_features import FEATURE_NAMES, ListenFeatures

SR = RATES.sample_rate


class _Reference(ListenFeatures):
    def _vector(self, n: int) -> np.ndarray:
        return reference_vector(self, n)


def test_the_kernel_gives_the_numpy_features(music_dir: Path, shared_data: Path) -> None:
    from stream.storage.audio_io import load_audio

    song = load_audio(music_dir / "Kevin_MacLeod_-_Vibe_Ace.hq.ogg", SR)[20 * SR: 34 * SR]
    speech = [load_audio(f, SR)[: 8 * SR] for f in sorted((shared_data / "speech").glob("*.ogg"))[:1]]
    rng = np.random.default_rng(0)
    parts = [Part(quiet_sound("room", 3.0, rng, -60.0), "quiet"), Part(at_db(song[: 8 * SR], -16.0), "music"),
             Part(quiet_sound("hum", 4.0, rng, -50.0), "quiet")]
    parts += [Part(at_db(s, -20.0), "speech") for s in speech]
    parts += [Part(at_db(song[8 * SR:], -6.0), "music")]
    mel = LogMel(RATES).offline(build_mix(parts).audio)
    kernel, numpy_ = ListenFeatures(RATES).feed(mel), _Reference(RATES).feed(mel)
    assert kernel.shape == numpy_.shape == (mel.shape[0] // 6, len(FEATURE_NAMES))
    np.testing.assert_array_equal(np.isnan(kernel), np.isnan(numpy_))
    # every feature is defined somewhere, and some are undefined after the restarts (the content windows restart)
    assert np.isfinite(kernel).any(axis=0).all() and np.isnan(kernel[:, 2:]).any()
    np.testing.assert_allclose(np.nan_to_num(kernel), np.nan_to_num(numpy_), rtol=1e-9, atol=1e-9)
