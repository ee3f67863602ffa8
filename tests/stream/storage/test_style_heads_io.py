"""The style heads on disk: the shipped ones load and fit the shipped S_m; heads fit on another S_m are not used."""

import logging
from pathlib import Path

import numpy as np
import pytest
from conftest import music_of

from engine.errors import CheckpointError
from engine.models.style_heads import BALLROOM_GENRES, StyleHeads, style_digest
from engine.music.style_features import N_FEATURES
from stream.storage.loader import checked_heads
from stream.storage.model_io import HEADS_FILE, load_models, load_music_models, load_style_heads, save_style_heads


def test_shipped_heads_fit_the_shipped_models() -> None:
    heads = load_style_heads()
    assert heads is not None, "stream/assets/models/style_heads.pt is missing (choreograph train-style)"
    models = load_models()
    assert heads.s_m_digest == style_digest(models.music_style)
    assert load_music_models().s_m_digest == heads.s_m_digest
    assert checked_heads(heads, load_music_models(), Path("stream/assets/models")) is heads
    assert set(heads.genres) <= set(BALLROOM_GENRES) and "waltz" in heads.genres


def test_heads_of_another_s_m_are_refused_with_a_warning(random_models, tmp_path, caplog) -> None:
    d = random_models.music_style_and_beats(np.zeros((1, 240, 96), np.float32))[0].shape[1] + N_FEATURES
    heads = StyleHeads(BALLROOM_GENRES, np.zeros(d), np.ones(d), np.zeros(d), 0.0,
                       np.zeros((4, d)), np.zeros(4), s_m_digest="0123456789abcdef")
    save_style_heads(heads, tmp_path / HEADS_FILE)
    back = load_style_heads(tmp_path)
    assert back is not None and back.s_m_digest == "0123456789abcdef"
    with caplog.at_level(logging.WARNING):
        assert checked_heads(back, music_of(random_models), tmp_path) is None
    assert "train-style" in caplog.text
    assert load_style_heads(tmp_path / "nothing-here") is None  # a folder without heads: none


def test_a_corrupt_heads_file_names_itself(tmp_path) -> None:
    (tmp_path / HEADS_FILE).write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=HEADS_FILE):
        load_style_heads(tmp_path)
