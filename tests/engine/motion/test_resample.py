"""Motion resampling to the canonical 20 frames/s: interpolation (never frame dropping)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from engine.errors import InputError
from engine.motion.resample import lowpass_motion, resample_motion, resampled_length

DST = 20.0


def smooth(t: np.ndarray) -> np.ndarray:
    """(T, 2, 3) 'motion' in metres: slow sinusoids (0.4-1.5 Hz, like a dance's sway) plus a drift."""
    t = np.asarray(t, dtype=np.float64)[:, None]
    a = np.concatenate([0.30 * np.sin(2 * np.pi * 0.7 * t + 0.3), 0.10 * np.cos(2 * np.pi * 1.5 * t),
                        0.05 * t ** 2 - 0.8 * t], axis=1)
    b = np.concatenate([0.20 * np.sin(2 * np.pi * 0.4 * t - 1.0), 1.0 + 0.05 * np.sin(2 * np.pi * 1.2 * t),
                        np.full_like(t, 0.25)], axis=1)
    return np.stack([a, b], axis=1)


def on_grid(fps: float, seconds: float) -> np.ndarray:
    return np.arange(int(round(seconds * fps)) + 1) / fps


@pytest.mark.parametrize("src", [25.0, 60.0, 120.0])
def test_matches_the_analytic_motion(src: float):
    x = smooth(on_grid(src, 12.0))
    y = resample_motion(x, src, DST)
    t = np.arange(y.shape[0]) / DST
    assert y.shape == (resampled_length(x.shape[0], src, DST), 2, 3)
    err = np.abs(y - smooth(t))
    if src == 25.0:
        # interpolation only: cubic-spline error, everywhere
        assert err.max() < 1e-4
    else:
        # anti-alias low-pass first: within 50 micrometres away from the ends (the pass-band ripple),
        # and at the ends, where the filter sees the reflected extension, still within 1 mm
        inner = (t > 1.5) & (t < t[-1] - 1.5)
        assert err[inner].max() < 5e-5
        assert err.max() < 1e-3


@pytest.mark.parametrize("src", [60.0, 120.0])
def test_linear_motion_passes_exactly_up_to_the_ends(src: float):
    t = on_grid(src, 5.0)
    x = np.stack([1.5 * t - 0.2, np.full_like(t, 0.9), -0.7 * t], axis=1)  # walking at constant speed
    y = resample_motion(x, src, DST)
    td = np.arange(y.shape[0]) / DST
    np.testing.assert_allclose(y, np.stack([1.5 * td - 0.2, np.full_like(td, 0.9), -0.7 * td], axis=1), atol=1e-9)


@pytest.mark.parametrize("src", [25.0, 60.0, 120.0])
@pytest.mark.parametrize("freq", [0.8, 2.5, 5.0])
def test_no_frame_dropping_phase_and_amplitude_preserved(src: float, freq: float):
    """Frame k is the motion at k / 20 s: a sinusoid keeps its phase (no drift, no jitter of
    nearest-frame picking) and, inside the dance band, its amplitude."""
    phase = 0.4
    t = on_grid(src, 10.0)
    y = resample_motion(np.sin(2 * np.pi * freq * t + phase)[:, None], src, DST)[:, 0]
    td = np.arange(y.shape[0]) / DST
    keep = (td > 2.0) & (td < td[-1] - 2.0)
    basis = np.stack([np.sin(2 * np.pi * freq * td[keep]), np.cos(2 * np.pi * freq * td[keep])], axis=1)
    (a, b), *_ = np.linalg.lstsq(basis, y[keep], rcond=None)
    assert abs(np.arctan2(b, a) - phase) < 1e-3
    # cubic-spline error at 25 fps is (2 pi f / 25)^4 / 384: 0.7 % at 5 Hz (5 frames a cycle)
    tol = 1e-2 if src == 25.0 else 2e-3
    assert abs(np.hypot(a, b) - 1.0) < tol
    # and the residual is small: no frame was dropped or duplicated anywhere
    assert np.abs(basis @ [a, b] - y[keep]).max() < tol


@pytest.mark.parametrize("src", [60.0, 120.0])
def test_jitter_above_the_output_nyquist_does_not_alias(src: float):
    """14 Hz cannot be shown at 20 fps; frame dropping would fold it onto 6 Hz, the low-pass removes it."""
    t = on_grid(src, 10.0)
    jitter = 0.01 * np.sin(2 * np.pi * 14.0 * t)
    y = resample_motion(jitter[:, None], src, DST)[:, 0]
    inner = slice(int(2 * DST), -int(2 * DST))
    assert np.abs(y[inner]).max() < 0.01 * 1e-2  # at least 40 dB down
    dropped = jitter[:: int(src // DST)]
    assert np.abs(dropped[inner]).max() > 0.005  # what frame dropping would have shown


def test_lowpass_keeps_the_dance_band():
    fps = 120.0
    t = on_grid(fps, 20.0)
    inner = (t > 3.0) & (t < t[-1] - 3.0)
    for f in (0.5, 2.0, 4.0, 6.0):
        x = np.sin(2 * np.pi * f * t)
        y = lowpass_motion(x, fps, 8.0)
        assert np.abs(y - x)[inner].max() < 1e-3, f


@pytest.mark.parametrize("n, src, expected", [(1, 25.0, 1), (2, 25.0, 1), (6, 25.0, 5), (1439, 25.0, 1151),
                                              (121, 120.0, 21), (120, 120.0, 20), (61, 60.0, 21), (3, 60.0, 1),
                                              (0, 25.0, 0)])
def test_length_rule_examples(n: int, src: float, expected: int):
    assert resampled_length(n, src, DST) == expected


@settings(max_examples=200, deadline=None)
@given(n=st.integers(2, 20_000), src=st.sampled_from([24.0, 25.0, 29.97, 30.0, 50.0, 60.0, 100.0, 120.0]))
def test_length_rule_covers_the_same_span(n: int, src: float):
    """Output frames sit at k / dst and never run past the last input frame, and no frame that
    would fit is left off."""
    m = resampled_length(n, src, DST)
    last_in = (n - 1) / src
    assert (m - 1) / DST <= last_in + 1e-9
    assert m / DST > last_in - 1e-9


@pytest.mark.parametrize("n, src", [(2, 120.0), (7, 120.0), (250, 25.0), (181, 60.0), (1000, 29.97)])
def test_output_length_follows_the_rule(n: int, src: float):
    x = np.random.default_rng(0).normal(size=(n, 21, 3))
    y = resample_motion(x, src, DST)
    assert y.shape == (resampled_length(n, src, DST), 21, 3)
    assert y.dtype == np.float64
    assert np.isfinite(y).all()


def test_frames_on_common_instants_are_kept():
    """25 -> 20 fps: every 5th source frame (t = 0, 0.2, 0.4 s ...) is an output frame, unchanged."""
    x = np.random.default_rng(1).normal(size=(251, 4, 3))
    y = resample_motion(x, 25.0, DST)
    np.testing.assert_allclose(y[::4], x[::5], atol=1e-12)


def test_same_rate_is_a_copy():
    x = np.arange(12.0).reshape(4, 1, 3)
    y = resample_motion(x, 20.0, 20.0)
    np.testing.assert_array_equal(y, x)
    y[0] = -1
    assert x[0, 0, 0] == 0.0


@pytest.mark.parametrize("src, dst", [(0.0, 20.0), (25.0, 0.0), (-25.0, 20.0)])
def test_bad_rates_are_input_errors(src: float, dst: float):
    with pytest.raises(InputError, match="positive"):
        resample_motion(np.zeros((10, 3)), src, dst)


def test_too_few_frames_is_an_input_error():
    with pytest.raises(InputError, match="at least 2 frames"):
        resample_motion(np.zeros((1, 21, 3)), 25.0, DST)
