"""The node cost's stillness term: a node that barely moves while the music plays costs (choreography.stillness)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_graph import FPS, F, engine, hand_index, window

from engine.choreography.clipindex import frame_speeds
from engine.choreography.stillness import node_speed, slow_speeds, stillness
from engine.evaluation.character import root_relative_speed


def test_stillness_is_one_for_a_frozen_node_and_zero_from_the_slow_speed_on() -> None:
    slow = np.array([0.4, 0.4, 0.4, 0.4, 0.0])
    got = stillness(np.array([0.0, 0.1, 0.4, 2.0, 0.0]), slow)
    np.testing.assert_allclose(got, [1.0, 0.75, 0.0, 0.0, 0.0])  # no reference speed: no term


def test_frame_and_second_speeds_are_the_recorded_root_relative_speeds() -> None:
    ix = hand_index(n_clips=3, seed=2)
    v = frame_speeds(ix.frames, FPS)
    assert v.dtype == np.float32 and v[0] == 0.0
    clip = ix.clip_joints(1).astype(np.float64)  # root-relative: the root joint stands at 0 and counts as still
    ref = np.linalg.norm(np.diff(clip, axis=0), axis=-1).mean(axis=-1) * FPS  # (F - 1,) the steps inside the clip
    n_j = clip.shape[1]
    np.testing.assert_allclose(ref * n_j / (n_j - 1), root_relative_speed(clip, 0, FPS), rtol=1e-9)
    np.testing.assert_allclose(v[int(ix.clip_first[1]) + 1: int(ix.clip_first[1]) + F], ref, rtol=1e-5, atol=1e-6)
    per = np.concatenate([ref[:1], ref]).reshape(-1, FPS).mean(axis=1)
    np.testing.assert_allclose(ix.second_speed[1], per, rtol=1e-5)


def test_slow_speeds_take_each_familys_quantile() -> None:
    ix = dataclasses.replace(hand_index(n_clips=4, seed=3), family=["street", "street", "ballroom", "ballroom"])
    slow = slow_speeds(ix, 0.25)
    assert slow[0] == slow[1] == pytest.approx(np.quantile(ix.second_speed[:2], 0.25))
    assert slow[2] == slow[3] == pytest.approx(np.quantile(ix.second_speed[2:], 0.25))


def test_node_speed_follows_the_warp() -> None:
    """Played as recorded a node moves at the recorded speed of its frames; at half the rate at half of theirs;
    a held frame does not move."""
    ix = hand_index(n_clips=1, seed=4)
    t = np.arange(4 * FPS, dtype=np.float64)
    pos = np.stack([40.0 + t, 40.0 + 0.5 * t, np.full_like(t, 40.0)])
    v = node_speed(ix, np.zeros(3, np.int64), pos, 1, FPS)
    rec = ix.frame_speed[int(ix.clip_first[0]) + np.rint(pos[:, FPS: 2 * FPS]).astype(int)]  # (3, 20) recorded
    assert v[0] == pytest.approx(rec[0].mean(), rel=1e-6) and v[0] > 0.1
    assert v[1] == pytest.approx(0.5 * rec[1].mean(), rel=1e-6)
    assert v[2] == 0.0


def frozen_index(n_moving: int = 19) -> tuple:
    """Clip 0 holds one pose all through (style exactly the music's); n_moving clips move (style 0.3 away)."""
    n = n_moving + 1
    style = np.zeros((n, 32), np.float32)
    style[1:, 1] = 0.3
    ix = hand_index(n_clips=n, seed=6, style=style)
    frames = ix.frames.copy()
    f0 = int(ix.clip_first[0])
    frames[f0: f0 + F] = frames[f0]
    roots = np.stack([ix.clip_root(i) for i in range(n)])
    from engine.choreography.clipindex import ClipIndex

    frozen = ClipIndex.from_clips(frames.reshape(n, F, 3, 3), roots, style=ix.style, density=ix.density,
                                  mid_beats=ix.mid_beats, beat_cum=ix.beat_cum, clip_perf=ix.clip_perf,
                                  clip_start=ix.clip_start, names=ix.names)
    return frozen, style[0]


def test_the_engine_takes_a_moving_node_over_a_frozen_one() -> None:
    """The frozen clip is the music's style exactly (L_S 0 against 0.3): without the term it is chosen, with
    the default weight a moving clip is (its stillness costs 1)."""
    ix, s_m = frozen_index()
    assert ix.second_speed[0].max() == 0.0
    off = engine(ix, k=20, variant="no-retempo")  # the paper's costs: lambda_still 0
    on = engine(ix, k=20, variant="no-retempo", lambda_still=1.0)
    assert off.step(window(s_m)).clip == 0
    assert on.step(window(s_m)).clip != 0
