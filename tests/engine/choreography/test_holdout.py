"""engine.choreography.holdout: an index without some performances' clips and music windows."""

from __future__ import annotations

import numpy as np
import pytest

from engine.choreography.clipindex import ClipIndex
from engine.choreography.holdout import performance_ids, without_performances


def three_performances() -> ClipIndex:
    """Six clips of performances a, b, c (two each) and four music windows of a and b."""
    rng = np.random.default_rng(0)
    n, f = 6, 8
    perf = np.array([0, 0, 1, 1, 2, 2])
    return ClipIndex.from_clips(rng.random((n, f, 3, 3)).astype(np.float32), rng.random((n, f, 3)).astype(np.float32),
                     style=rng.random((n, 4)).astype(np.float32), density=rng.random((n, f)).astype(np.float32),
                     mid_beats=np.arange(n, dtype=np.float32), beat_cum=np.zeros((n, f + 1), np.int32),
                     clip_perf=perf, clip_start=np.arange(n), names=["a", "b", "c"],
                     genre=["waltz", "waltz", "rumba", "rumba", "pop", "pop"],
                     family=["ballroom"] * 4 + ["street"] * 2, tempo=np.arange(n, dtype=np.float64),
                     energy=np.arange(n, dtype=np.float64) / 10, music_ref=rng.random((4, 32)).astype(np.float32),
                     music_ref_perf=np.array([0, 0, 1, 1]), music_ref_tempo=np.array([90.0, 90.0, 100.0, 100.0]),
                     music_ref_energy=np.array([1.0, 2.0, 3.0, 4.0]))


def test_drops_the_clips_and_music_of_the_named_performances() -> None:
    ix = three_performances()
    out = without_performances(ix, ["b", "not-there"])
    assert out.n_clips == 4
    assert out.clip_perf.tolist() == [0, 0, 2, 2]
    assert out.names == ["a", "b", "c"]  # numbering kept
    assert out.genre == ["waltz", "waltz", "pop", "pop"] and out.family == ["ballroom"] * 2 + ["street"] * 2
    np.testing.assert_array_equal(out.style, ix.style[[0, 1, 4, 5]])
    for c, o in enumerate([0, 1, 4, 5]):  # the same frames, still views of the index's own
        np.testing.assert_array_equal(out.clip_joints(c), ix.clip_joints(o))
    assert out.frames is ix.frames
    np.testing.assert_array_equal(out.energy, ix.energy[[0, 1, 4, 5]])
    np.testing.assert_array_equal(out.mid_beats, [0, 1, 4, 5])
    assert out.music_ref_perf.tolist() == [0, 0] and out.music_ref_tempo.tolist() == [90.0, 90.0]
    np.testing.assert_array_equal(out.music_ref, ix.music_ref[:2])
    assert ix.n_clips == 6 and ix.music_ref.shape[0] == 4  # the original is untouched


def test_nothing_to_drop_is_the_same_index_and_everything_is_an_error() -> None:
    ix = three_performances()
    assert without_performances(ix, []) is ix
    assert without_performances(ix, ["zzz"]) is ix
    assert performance_ids(ix, ["c", "a"]).tolist() == [0, 2]
    with pytest.raises(ValueError):
        without_performances(ix, ["a", "b", "c"])
