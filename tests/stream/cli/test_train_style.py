"""`choreograph train-style` leaves out the songs the models' split holds out, so the heads never saw them."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import soundfile as sf

from engine.config import RATES
from engine.errors import InputError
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


def test_two_songs_of_one_name_or_one_family_only_are_refused_before_decoding(tmp_path: Path, capsys) -> None:
    from stream.cli.main import main

    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        (tmp_path / d / "x.wav").write_bytes(b"never decoded")  # the checks come before any decoding
    assert main(["train-style", "--ballroom", str(tmp_path / "a"), "--street", str(tmp_path / "b"),
                 "--out", str(tmp_path / "h.pt")]) == 2
    assert "are both named 'x'" in capsys.readouterr().err
    assert main(["train-listener", "--music", str(tmp_path / "a"), "--speech", str(tmp_path / "b"),
                 "--out", str(tmp_path / "l.pt")]) == 2
    assert "are both named 'x'" in capsys.readouterr().err
    (tmp_path / "b" / "x.wav").rename(tmp_path / "b" / "y.wav")
    with pytest.raises(InputError, match="need songs of both families"):  # street only
        collect([], [str(tmp_path / "a"), str(tmp_path / "b")], None, need_both=True)
