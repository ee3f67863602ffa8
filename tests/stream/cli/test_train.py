"""`choreograph train --quick` end to end: losses fall, checkpoints load strictly, resume, corrupt files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from engine.errors import CheckpointError
from stream.cli.main import main
from stream.storage.model_io import STYLE_FILE, TEMPO_FILE, load_checkpoint, load_models


@pytest.fixture(scope="module")
def trained(small_library_path: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("quick_models")
    assert main(["train", "--quick", "--library", str(small_library_path), "--out", str(out), "--epochs", "4"]) == 0
    return out


@pytest.mark.slow  # trains models (minutes on 2 cores)
def test_quick_training_writes_loadable_models_and_split(trained: Path, small_library):
    b = load_models(trained)
    assert b.skeleton == small_library.skeleton
    split = json.loads((trained / "split.json").read_text())
    assert set(split["train"]).isdisjoint(split["held_out"])
    assert set(split["train"]) | set(split["held_out"]) == set(small_library.names)
    assert b.meta is not None and b.meta["split"] == split


@pytest.mark.slow  # trains models (minutes on 2 cores)
def test_losses_fall(trained: Path):
    hist = load_models(trained).meta["history"]  # type: ignore[index]
    for stage in ("style", "motion_tempo", "music_tempo"):
        losses = [h["train_loss"] for h in hist if h["stage"] == stage]
        assert len(losses) == 4
        assert losses[-1] < losses[0], (stage, losses)


@pytest.mark.slow  # trains models (minutes on 2 cores)
def test_training_is_deterministic_under_a_seed(trained: Path, small_library_path: Path, tmp_path: Path):
    args = ["train", "--quick", "--library", str(small_library_path), "--out", str(tmp_path), "--epochs", "4"]
    assert main(args) == 0
    a = load_checkpoint(trained / TEMPO_FILE)["state"]["music_tempo"]
    b = load_checkpoint(tmp_path / TEMPO_FILE)["state"]["music_tempo"]
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.mark.slow  # trains models (minutes on 2 cores)
def test_rerun_resumes_and_finishes_at_once(trained: Path, small_library_path: Path, capsys):
    args = ["train", "--quick", "--library", str(small_library_path), "--out", str(trained), "--epochs", "4"]
    assert main(args) == 0
    assert "resuming" in capsys.readouterr().out


@pytest.mark.slow  # trains models (minutes on 2 cores)
def test_a_rerun_that_cannot_resume_changes_nothing_in_the_folder(trained: Path, small_library_path: Path,
                                                                  tmp_path: Path, capsys):
    """Another seed, or the same library file with other bytes (its motion fingerprint samples only some
    frames), is refused before anything is written: the folder's split still matches its models."""
    import shutil

    split = (trained / "split.json").read_bytes()
    base = ["train", "--quick", "--out", str(trained), "--epochs", "4"]
    assert main([*base, "--library", str(small_library_path), "--seed", "7"]) == 2
    assert "use --fresh" in capsys.readouterr().err
    other = tmp_path / "library.npz"
    shutil.copy(small_library_path, other)
    with other.open("ab") as f:  # the same content as far as the fingerprint reads, other bytes
        f.write(b"\0")
    assert main([*base, "--library", str(other)]) == 2
    assert "use --fresh" in capsys.readouterr().err
    assert (trained / "split.json").read_bytes() == split


@pytest.mark.slow  # trains models (minutes on 2 cores)
def test_corrupt_and_truncated_checkpoints_give_a_clear_error(trained: Path, tmp_path: Path, capsys):
    for name, data in (("garbage", b"not a checkpoint"), ("truncated", (trained / STYLE_FILE).read_bytes()[:500])):
        d = tmp_path / name
        d.mkdir()
        (d / STYLE_FILE).write_bytes(data)
        (d / TEMPO_FILE).write_bytes((trained / TEMPO_FILE).read_bytes())
        with pytest.raises(CheckpointError, match="corrupt or unreadable"):
            load_models(d)
    import numpy as np
    import soundfile as sf

    wav = tmp_path / "x.wav"
    sf.write(wav, np.zeros(24000, np.float32), 24000)
    assert main(["dance", str(wav), "-o", str(tmp_path / "o.npz"), "--models", str(tmp_path / "garbage")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "corrupt" in err


def test_missing_model_folder(tmp_path: Path):
    with pytest.raises(CheckpointError, match="no such model folder"):
        load_models(tmp_path / "nope")
