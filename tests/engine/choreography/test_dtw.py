"""The Dynamic Time-Warper's batched subsequence DTW against librosa, and its slope constraint."""

from __future__ import annotations

import librosa
import numpy as np
import pytest

from engine.choreography.dtw import STEPS, subsequence_dtw_batch


def librosa_subseq(q: np.ndarray, d: np.ndarray) -> tuple[float, np.ndarray]:
    """librosa's subsequence DTW with C = |q - d| and our step sizes: (cost, path (L, 2) forward)."""
    c = np.abs(q[:, None] - d[None, :])
    acc, wp = librosa.sequence.dtw(C=c, subseq=True, step_sizes_sigma=STEPS)
    return float(acc[-1].min()), np.asarray(wp)[::-1]


@pytest.mark.parametrize("seed,k,n,m", [(0, 16, 80, 160), (1, 32, 80, 160), (2, 64, 80, 160), (3, 24, 40, 97)])
def test_matches_librosa(seed: int, k: int, n: int, m: int) -> None:
    rng = np.random.default_rng(seed)
    q = rng.random(n)
    d = rng.random((k, m))
    cost, start, end, pos = subsequence_dtw_batch(q, d)
    assert cost.shape == start.shape == end.shape == (k,) and pos.shape == (k, n)
    for i in range(k):
        ref_cost, wp = librosa_subseq(q, d[i])
        assert cost[i] == pytest.approx(ref_cost, rel=1e-9, abs=1e-9)
        assert wp[0, 0] == 0 and wp[-1, 0] == n - 1
        assert end[i] == wp[-1, 1], f"candidate {i}: path end"
        assert start[i] == wp[0, 1], f"candidate {i}: path start"
        # every query frame on librosa's path is aligned to the same source frame
        np.testing.assert_array_equal(pos[i, wp[:, 0]], wp[:, 1])


def test_smooth_inputs_match_librosa() -> None:
    """Tempo-density-like inputs (smooth curves in [0, 1]) rather than white noise."""
    rng = np.random.default_rng(7)
    t = np.arange(160) / 20.0
    d = np.stack([0.5 + 0.4 * np.sin(2 * np.pi * (0.5 + rng.random()) * t + rng.random() * 6) for _ in range(20)])
    q = 0.5 + 0.4 * np.sin(2 * np.pi * 1.3 * np.arange(80) / 20.0)
    cost, start, end, _ = subsequence_dtw_batch(q, d)
    for i in range(d.shape[0]):
        ref_cost, wp = librosa_subseq(q, d[i])
        assert cost[i] == pytest.approx(ref_cost, rel=1e-9, abs=1e-9)
        assert (start[i], end[i]) == (wp[0, 1], wp[-1, 1])


@pytest.mark.parametrize("seed", range(5))
def test_slope_constraint_on_every_path(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    n, m, k = 80, 160, 48
    q = rng.random(n) * rng.random()  # varied scales, so paths hit both slope limits
    d = rng.random((k, m)) ** (1 + 3 * rng.random((k, 1)))
    cost, start, end, pos = subsequence_dtw_batch(q, d)
    assert np.isfinite(cost).all() and np.isfinite(pos).all()
    assert (pos >= 0).all() and (pos <= m - 1).all()
    steps = np.diff(pos, axis=1)
    assert (steps >= 0.5 - 1e-12).all() and (steps <= 2.0 + 1e-12).all(), (steps.min(), steps.max())
    np.testing.assert_array_equal(pos[:, 0], start)
    np.testing.assert_array_equal(pos[:, -1], end)
    assert (end > start).all()
    # the kernel's cost is the sum of |q - d| along its own path (at integer positions)
    for i in range(k):
        on = pos[i] == np.floor(pos[i])
        assert cost[i] >= np.abs(q[on] - d[i, pos[i, on].astype(int)]).sum() - 1e-9


@pytest.mark.parametrize("offset", [0, 13, 40, 81])
def test_recovers_a_slowed_down_subsequence(offset: int) -> None:
    """A query playing source frames offset, offset+0.5, offset+1, ... (2x slowed, linearly
    interpolated) is found exactly there, with slope 0.5 throughout."""
    rng = np.random.default_rng(offset)
    m, n = 160, 79
    src = rng.random(m)
    src_t = offset + np.arange(n) / 2.0
    q = np.interp(src_t, np.arange(m), src)
    cost, start, end, pos = subsequence_dtw_batch(q, src[None])
    assert cost[0] == pytest.approx(0.0, abs=1e-12)
    assert start[0] == offset
    assert end[0] == offset + (n - 1) // 2
    np.testing.assert_allclose(pos[0], src_t)


def test_recovers_a_slowed_down_window_of_engine_size() -> None:
    """The engine's sizes (80 query frames, 160 source frames): an even query length cannot end exactly on
    the grid, so the last step is free; the start and all other frames are exact, the end within a frame."""
    rng = np.random.default_rng(3)
    src = rng.random(160)
    src_t = 50 + np.arange(80) / 2.0
    q = np.interp(src_t, np.arange(160), src)
    _, start, end, pos = subsequence_dtw_batch(q, src[None])
    assert start[0] == 50
    assert abs(int(end[0]) - 90) <= 1
    np.testing.assert_allclose(pos[0, :-1], src_t[:-1])  # only the last step may differ (no exact match)


def test_recovers_a_sped_up_subsequence() -> None:
    """A query playing every other source frame (2x faster) aligns with slope 2 throughout."""
    rng = np.random.default_rng(5)
    src = rng.random(160)
    q = src[10: 10 + 160][::2][:70]
    cost, start, end, pos = subsequence_dtw_batch(q, src[None])
    assert cost[0] == pytest.approx(0.0, abs=1e-12)
    assert (start[0], end[0]) == (10, 10 + 2 * 69)
    np.testing.assert_array_equal(np.diff(pos[0]), 2.0)


def test_empty_batch_and_bad_shapes() -> None:
    cost, start, end, pos = subsequence_dtw_batch(np.zeros(80), np.zeros((0, 160)))
    assert cost.shape == (0,) and pos.shape == (0, 80)
    with pytest.raises(ValueError):
        subsequence_dtw_batch(np.zeros((2, 80)), np.zeros((3, 160)))
    with pytest.raises(ValueError):
        subsequence_dtw_batch(np.zeros(80), np.zeros(160))
