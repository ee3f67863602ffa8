"""What a start would recompute comes from caches: the clip index's derived arrays and an old library's idle spans."""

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
                             max_rate=f.max_rate, idle=f.idle)
    np.testing.assert_array_equal(cached.beat_cum, fresh.beat_cum)
    np.testing.assert_array_equal(cached.max_rate, fresh.max_rate)
    assert fresh.idle is not None and cached.idle is not None
    for k in ("joints", "root", "spans", "perf"):
        np.testing.assert_array_equal(getattr(cached.idle, k), getattr(fresh.idle, k))


def test_an_old_librarys_idle_spans_are_found_once(default_library, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("CHOREOGRAPH_CACHE", str(tmp_path))
    first = load_library(DEFAULT_LIBRARY)
    cached = list(tmp_path.glob("idlespans-*.npy"))
    assert len(cached) == 1
    np.testing.assert_array_equal(first.idle_spans, default_library.idle_spans)
    np.save(cached[0], first.idle_spans[:1])  # what the cache holds is what the next load uses
    assert load_library(DEFAULT_LIBRARY).idle_spans.shape == (1, 3)
