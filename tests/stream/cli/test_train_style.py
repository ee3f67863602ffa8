"""`choreograph train-style` leaves out the songs the models' split holds out, so the heads never saw them."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import soundfile as sf

from engine.config import RATES
from stream.cli.train_style import collect, held_out_songs
from stream.storage.model_io import load_models


def test_the_split_s_held_out_songs_are_named() -> None:
    models = SimpleNamespace(meta={"split": {"train": ["DANCE_W_1"], "held_out": ["DANCE_W_7", "gBR_x"]}})
    assert held_out_songs(models) == {"DANCE_W_7", "gBR_x"}
    assert held_out_songs(SimpleNamespace(meta=None)) == set()


def test_collect_leaves_out_the_songs_named(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    for name in ("kept", "held"):
        sf.write(tmp_path / f"{name}.wav", (0.1 * rng.standard_normal(5 * RATES.sample_rate)).astype(np.float32),
                 RATES.sample_rate)
    songs = collect([], [str(tmp_path)], load_models(), exclude={"held"})
    assert sorted(songs) == ["kept"]
    assert songs["kept"].s_m.shape[0] >= 4  # one row per hop of the 5-s song
