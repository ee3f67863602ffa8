"""`choreograph train-motion-style`: a new style.pt whose S_m is the old one, the rest of the folder as it was."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from stream.cli.main import main
from stream.storage.model_io import STYLE_FILE, TEMPO_FILE, load_checkpoint, load_music_models, save_models


@pytest.fixture()
def models_with_split(random_models, tiny_library, tmp_path: Path) -> Path:
    d = tmp_path / "from"
    split = {"train": list(tiny_library.names[:2]), "held_out": list(tiny_library.names[2:])}
    save_models(random_models, d, {"split": split, "note": "random weights for tests"})
    (d / "split.json").write_text("{}\n")
    return d


def test_it_writes_a_style_checkpoint_with_the_same_s_m(models_with_split: Path, tiny_library_path: Path,
                                                         tmp_path: Path, capsys):
    out = tmp_path / "out"
    args = ["train-motion-style", "--models", str(models_with_split), "--library", str(tiny_library_path),
            "--out", str(out), "--steps", "3", "--genre-weight", "4"]
    assert main(args) == 0
    assert "training S_d for 3 steps on the 2 performances" in capsys.readouterr().out
    old, new = load_checkpoint(models_with_split / STYLE_FILE), load_checkpoint(out / STYLE_FILE)
    for k in ("music_style", "beat_head"):
        assert all(torch.equal(old["state"][k][p], new["state"][k][p]) for p in old["state"][k]), k
    assert not all(torch.equal(old["state"]["motion_style"][p], new["state"]["motion_style"][p])
                   for p in old["state"]["motion_style"])
    tune = new["meta"]["motion_style_tune"]
    assert tune["config"]["steps"] == 3 and tune["config"]["genre_weight"] == 4.0 and tune["history"]
    assert new["meta"]["split"] == old["meta"]["split"]
    assert (out / TEMPO_FILE).read_bytes() == (models_with_split / TEMPO_FILE).read_bytes()
    assert (out / "split.json").is_file()
    # the style heads check the S_m they read by its digest: unchanged, so heads fit before stay valid
    assert load_music_models(out).s_m_digest == load_music_models(models_with_split).s_m_digest


def test_models_without_a_split_are_refused(random_models_dir: Path, tiny_library_path: Path, tmp_path: Path,
                                            capsys):
    args = ["train-motion-style", "--models", str(random_models_dir), "--library", str(tiny_library_path),
            "--out", str(tmp_path / "out"), "--steps", "2"]
    assert main(args) == 2
    assert "carry no split" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_bad_settings_are_refused(models_with_split: Path, tmp_path: Path, capsys):
    assert main(["train-motion-style", "--models", str(models_with_split), "--out", str(tmp_path / "o"),
                 "--steps", "0"]) == 2
    assert "steps >= 1" in capsys.readouterr().err


def test_a_library_the_split_does_not_train_on_is_refused(random_models, tiny_library_path: Path, tmp_path: Path,
                                                          capsys):
    d = tmp_path / "from"
    save_models(random_models, d, {"split": {"train": ["nobody"], "held_out": []}})
    args = ["train-motion-style", "--models", str(d), "--library", str(tiny_library_path), "--out",
            str(tmp_path / "out"), "--steps", "2"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "none of the split's training performances" in err
    assert not (tmp_path / "out" / STYLE_FILE).exists()
