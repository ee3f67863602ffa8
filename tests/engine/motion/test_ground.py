"""The ground lift: every moment's lowest point on y = 0, a motion's own jumps and bounces kept."""

import numpy as np
import pytest

from engine.errors import InputError
from engine.motion.ground import GroundConfig, frame_lifts, ground_lift, lowest_heights, runs_of_clips

FPS = 20


def _figure(low: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A 2-joint figure whose foot is at height ``low`` (T,): joints (T, 2, 3) root-relative, root (T, 3)."""
    t = low.shape[0]
    joints = np.zeros((t, 2, 3))
    joints[:, 1, 1] = -0.9
    root = np.zeros((t, 3))
    root[:, 1] = low + 0.9
    return joints, root


def test_a_floor_off_by_a_constant_is_lifted_onto_y_0() -> None:
    low = np.full(200, -0.03)
    lift = ground_lift(low, FPS)
    assert lift.dtype == np.float32 and lift.shape == (200,)
    np.testing.assert_allclose(lift, 0.03, atol=1e-6)


def test_a_jump_inside_the_window_is_kept() -> None:
    """0.6 s in the air, 30 cm up: the rolling minimum still sees the floor either side, so the jump stays a jump."""
    low = np.zeros(200)
    low[90:102] = 0.3 * np.sin(np.linspace(0, np.pi, 12))
    lifted = low + ground_lift(low, FPS)
    assert np.abs(lifted[:80]).max() < 1e-9 and np.abs(lifted[110:]).max() < 1e-9
    assert lifted[96] == pytest.approx(low[96], abs=1e-6)


def test_a_drifting_floor_is_followed_and_a_bounce_kept() -> None:
    """A floor drifting 10 cm over 10 s (as recorded takes drift) under a 2-Hz bounce of 4 cm: the lifted motion's
    lowest point of every second is within 1 cm of y = 0 and its bounce is the same."""
    t = np.arange(200) / FPS
    bounce = 0.02 * (1 - np.cos(2 * np.pi * 2 * t))
    low = -0.1 * t / 10 + bounce
    lifted = low + ground_lift(low, FPS)
    per_second = lifted[:200].reshape(10, FPS).min(axis=1)
    assert np.abs(per_second[1:-1]).max() < 0.01
    assert np.ptp(per_second) < np.ptp(low.reshape(10, FPS).min(axis=1)) / 5
    inner = slice(30, 170)
    assert np.ptp(np.diff(lifted[inner]) - np.diff(bounce[inner])) < 0.005  # the bounce's steps stay


def test_the_lift_is_clamped_and_checked() -> None:
    lift = ground_lift(np.full(50, -0.5), FPS, GroundConfig(max_lift_m=0.15))
    np.testing.assert_allclose(lift, 0.15, atol=1e-6)
    assert ground_lift(np.zeros(0), FPS).shape == (0,)
    with pytest.raises(InputError):
        ground_lift(np.zeros((3, 2)), FPS)
    with pytest.raises(InputError):
        GroundConfig(window_s=0.0)


def test_lowest_heights_are_the_lowest_joint_above_the_floor() -> None:
    joints, root = _figure(np.array([0.1, -0.2, 0.0]))
    np.testing.assert_allclose(lowest_heights(joints, root[:, 1]), [0.1, -0.2, 0.0], atol=1e-12)
    with pytest.raises(InputError):
        lowest_heights(joints, root[:2, 1])


def test_runs_merge_overlapping_clips_and_not_touching_ones() -> None:
    assert runs_of_clips(np.array([0, 20, 40]), 160) == [(0, 200)]
    assert runs_of_clips(np.array([160, 0]), 160) == [(0, 160), (160, 320)]  # two takes meeting
    assert runs_of_clips(np.zeros(0, np.int64), 160) == []


def test_frame_lifts_are_computed_per_run() -> None:
    """Two takes back to back on floors 5 cm apart: each is lifted onto y = 0 on its own, the join not smeared."""
    low = np.concatenate([np.full(100, -0.05), np.full(100, 0.0), np.full(40, 0.7)])
    joints, root = _figure(low)
    lift = frame_lifts(joints, root, np.array([0, 25, 50, 100]), 50, FPS)  # runs [0, 100), [100, 150)
    np.testing.assert_allclose(lift[:100], 0.05, atol=1e-6)
    np.testing.assert_allclose(lift[100:150], 0.0, atol=1e-6)
    np.testing.assert_array_equal(lift[200:], 0.0)  # no clip covers these
