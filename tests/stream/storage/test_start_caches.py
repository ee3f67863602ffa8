"""What a start would recompute comes from caches: the clip index's derived arrays and an old library's idle spans."""

from pathlib import Path

import numpy as np

from engine.choreography.clipindex import ClipIndex
from stream.storage.clipcache import SHIPPED_FEATURES, features_key, read_features
from stream.storage.libfile import DEFAULT_LIBRARY, load_library
from stream.storage.model_io import DEFAULT_MODELS, load_music_models


def test_the_shipped_cache_holds_what_build_derives(default_library) -> None:
    lib, music = default_library, load_music_models()
    f = read_features(DEFAULT_MODELS / SHIPPED_FEATURES, features_key(lib, DEFAULT_LIBRARY, DEFAULT_MODELS))
    assert f is not None, "stream/assets/models/clipfeatures.npz is stale: regenerate it"
    fresh = ClipIndex.build(lib, music, f.learned, music_ref=f.music_ref, energy=f.energy)
    cached = ClipIndex.build(lib, music, f.learned, music_ref=f.music_ref, energy=f.energy, beat_cum=f.beat_cum,
                             max_rate=f.max_rate, idle=f.idle, speeds=f.speeds, lift=f.lift)
    np.testing.assert_array_equal(cached.beat_cum, fresh.beat_cum)
    np.testing.assert_array_equal(cached.max_rate, fresh.max_rate)
    np.testing.assert_array_equal(cached.frame_speed, fresh.frame_speed)
    np.testing.assert_array_equal(cached.second_speed, fresh.second_speed)
    np.testing.assert_array_equal(cached.frame_lift, fresh.frame_lift)
    assert fresh.idle is not None and cached.idle is not None
    for k in ("joints", "root", "spans", "perf"):
        np.testing.assert_array_equal(getattr(cached.idle, k), getattr(fresh.idle, k))


def _as_format_3(src: Path, dst: Path) -> None:
    """A copy of library file ``src`` as format 3 wrote it: the same arrays, no stored idle stretches."""
    import json

    with np.load(str(src), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k not in ("header", "idle_spans")}
        header = json.loads(bytes(z["header"]).decode())
    header["version"] = 3
    np.savez(dst, header=np.frombuffer(json.dumps(header).encode(), np.uint8), **arrays)


def test_an_old_librarys_idle_spans_are_found_once(default_library, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("CHOREOGRAPH_CACHE", str(tmp_path / "cache"))
    old = tmp_path / "old.npz"
    _as_format_3(DEFAULT_LIBRARY, old)
    first = load_library(old)
    cached = list((tmp_path / "cache").glob("idlespans-*.npy"))
    assert len(cached) == 1
    np.testing.assert_array_equal(first.idle_spans, default_library.idle_spans)  # as the format-4 file stores them
    np.save(cached[0], first.idle_spans[:1])  # what the cache holds is what the next load uses
    assert load_library(old).idle_spans.shape == (1, 3)
    assert load_library(DEFAULT_LIBRARY).idle_spans.shape == default_library.idle_spans.shape  # format 4: stored


def test_a_truncated_feature_cache_is_ignored_and_a_folder_without_checkpoints_is_named(tmp_path: Path) -> None:
    import pytest

    from engine.errors import CheckpointError

    cut = tmp_path / "clipfeatures.npz"
    data = (DEFAULT_MODELS / SHIPPED_FEATURES).read_bytes()
    cut.write_bytes(data[: len(data) // 2])  # an interrupted copy: a zip without its end
    assert read_features(cut) is None  # ignored (rebuilt), not a BadZipFile traceback
    with pytest.raises(CheckpointError, match=r"style\.pt: missing"):
        features_key(load_library(), DEFAULT_LIBRARY, tmp_path)  # exports alone: no checkpoint to key the cache on
