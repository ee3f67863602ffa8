"""Inference exports: written beside checkpoints, read without torch, rebuilt (with a warning) when stale or missing."""

import logging
import subprocess
import sys

import numpy as np
import pytest
from conftest import music_of

from engine.errors import CheckpointError
from stream.storage.inference_io import export_path, read_export, write_export
from stream.storage.model_io import (
    DEFAULT_MODELS,
    HEADS_FILE,
    LISTENER_FILE,
    STYLE_FILE,
    TEMPO_FILE,
    load_listener,
    load_music_models,
    load_style_heads,
    save_models,
)


def test_shipped_exports_are_fresh() -> None:
    for name in (STYLE_FILE, TEMPO_FILE, LISTENER_FILE, HEADS_FILE):
        src = DEFAULT_MODELS / name
        assert read_export(export_path(src), src) is not None, f"{export_path(src).name} is stale: re-export it"


def test_saved_models_come_with_exports_that_match_torch(random_models, tmp_path, caplog) -> None:
    save_models(random_models, tmp_path, {"note": "test"})
    assert export_path(tmp_path / STYLE_FILE).is_file() and export_path(tmp_path / TEMPO_FILE).is_file()
    with caplog.at_level(logging.WARNING):
        music = load_music_models(tmp_path)
    assert caplog.text == ""  # fresh exports: nothing rebuilt
    mel = np.random.default_rng(0).normal(-40, 15, (3, 240, 96)).astype(np.float32)
    want = music_of(random_models)
    np.testing.assert_array_equal(music.music_density(mel), want.music_density(mel))
    np.testing.assert_array_equal(music.music_style_and_beats(mel)[0], want.music_style_and_beats(mel)[0])
    assert music.s_m_digest == want.s_m_digest and music.skeleton == random_models.skeleton


def test_stale_or_missing_exports_are_rebuilt_with_a_warning(random_models, tmp_path, caplog) -> None:
    save_models(random_models, tmp_path, {"note": "first"})
    old = read_export(export_path(tmp_path / TEMPO_FILE))
    other = random_models.to_checkpoints({"note": "retrained"})
    from stream.storage.model_io import save_checkpoint

    save_checkpoint(other["tempo"], tmp_path / TEMPO_FILE)  # a checkpoint replaced without its export
    assert read_export(export_path(tmp_path / TEMPO_FILE), tmp_path / TEMPO_FILE) is None
    with caplog.at_level(logging.WARNING):
        load_music_models(tmp_path)
    assert "stale" in caplog.text and "tempo.infer.npz" in caplog.text
    new = read_export(export_path(tmp_path / TEMPO_FILE), tmp_path / TEMPO_FILE)
    assert new is not None and new["meta"] == {"note": "retrained"} and old is not None
    export_path(tmp_path / STYLE_FILE).unlink()
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        load_music_models(tmp_path)
    assert "no inference export" in caplog.text and export_path(tmp_path / STYLE_FILE).is_file()


def test_bad_exports_are_refused(random_models, tmp_path) -> None:
    save_models(random_models, tmp_path, {})
    exp = export_path(tmp_path / STYLE_FILE)
    exp.write_bytes(b"not an npz")
    with pytest.raises(CheckpointError, match="style.infer.npz"):
        load_music_models(tmp_path)
    save_models(random_models, tmp_path, {})
    exp.write_bytes(exp.read_bytes()[: exp.stat().st_size // 2])  # an interrupted copy: a zip without its end
    with pytest.raises(CheckpointError, match="corrupt or unreadable inference export"):
        load_music_models(tmp_path)
    np.savez(exp, something=np.zeros(3))
    with pytest.raises(CheckpointError, match="not a ChoreoGraph inference export"):
        load_music_models(tmp_path)
    ck = random_models.to_checkpoints({})["style"]
    write_export({**ck, "state": {"beat_head": ck["state"]["beat_head"]}}, tmp_path / STYLE_FILE)
    with pytest.raises(CheckpointError, match="music_style"):
        load_music_models(tmp_path)


def test_listener_and_heads_load_from_exports_alone(tmp_path) -> None:
    import shutil

    for name in (LISTENER_FILE, HEADS_FILE):
        shutil.copy(export_path(DEFAULT_MODELS / name), tmp_path)
    lst, heads = load_listener(tmp_path), load_style_heads(tmp_path)
    assert heads is not None and heads.s_m_digest == load_style_heads().s_m_digest  # type: ignore[union-attr]
    x = np.random.default_rng(0).normal(size=(4, len(lst.features)))
    np.testing.assert_array_equal(lst.log_proba(x), load_listener().log_proba(x))


def test_serving_loads_without_torch() -> None:
    code = ("import sys; from stream.storage.loader import load_all; from stream.net import server; "
            "from stream.live import sources; load_all(); print(sorted(m for m in sys.modules if m == 'torch'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stderr
