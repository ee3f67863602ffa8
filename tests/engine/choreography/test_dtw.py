"""The Dynamic Time-Warper: the batched kernel against librosa and a slow reference, its slope bounds,
and the time maps it gives on hand-made densities (constant tempi, a tempo change, flat densities)."""

from __future__ import annotations

import librosa
import numpy as np
import pytest

from engine.choreography.dtw import STEPS, density_peaks, step_weights, subsequence_dtw_batch, warp_batch
from engine.config import EngineConfig
from engine.errors import ConfigError

DEFAULT = EngineConfig()


def warp(q: np.ndarray, d: np.ndarray, cfg: EngineConfig = DEFAULT) -> tuple[np.ndarray, ...]:
    """The kernel with the engine's warp settings (what Choreographer._insert runs)."""
    return warp_batch(q, d, cfg)


def bumps(period: float, n: int, phase: float = 0.0, sigma: float = 2.5) -> np.ndarray:
    """(n,) unit Gaussian bumps every ``period`` frames from ``phase`` (T_m's convention, sigma in frames)."""
    f = np.arange(n, dtype=np.float64)[:, None]
    at = np.arange(phase - 3 * period, n + 3 * period, period)[None, :]
    return np.exp(-0.5 * ((f - at) / sigma) ** 2).sum(axis=1)


def librosa_subseq(q: np.ndarray, d: np.ndarray, mul: np.ndarray | None = None,
                   add: np.ndarray | None = None) -> tuple[float, np.ndarray]:
    """librosa's subsequence DTW with C = |q - d| and our step sizes: (cost, path (L, 2) forward)."""
    c = np.abs(q[:, None] - d[None, :])
    if mul is None:
        acc, wp = librosa.sequence.dtw(C=c, subseq=True, step_sizes_sigma=STEPS)
    else:
        acc, wp = librosa.sequence.dtw(C=c, subseq=True, step_sizes_sigma=STEPS, weights_mul=mul, weights_add=add)
    return float(acc[-1].min()), np.asarray(wp)[::-1]


# ---------------------------------------------------------------- an independent slow implementation
def reference(q: np.ndarray, d: np.ndarray, step_penalty: float = 0.0, equal_frames: bool = False,
              smooth: float = 0.0, peak_weight: float = 1.0, steady: float = 0.0,
              taper: float = 0.0) -> tuple[float, int, int, np.ndarray]:
    """The warper written out plainly: the full accumulated-cost matrix, backtracking, then the fit.

    Steps (1, 1), (1, 2), (2, 1); step cost = weight * |q[n] - d[m]| + penalty (weight 2 for (2, 1)
    with equal_frames, penalty on the two non-diagonal steps); first step wins ties; free start and end.
    The fit minimises sum w (p - path)^2 + smooth sum (p[i+1] - 2 p[i] + p[i-1])^2
    + steady sum (p[i+1] - p[i] - mean rate)^2 (w = peak_weight at the query's local maxima above its
    mean, 1 elsewhere, times (frames from the nearer end + 1) / taper where that is below 1), then
    clips each rate to [0.5, 2], keeps the mean position and moves the map inside the clip."""
    n_q, n_d = q.shape[0], d.shape[0]
    steps = [(1, 1, 1.0, 0.0), (1, 2, 1.0, step_penalty), (2, 1, 2.0 if equal_frames else 1.0, step_penalty)]
    acc = np.full((n_q, n_d), np.inf)
    back = np.zeros((n_q, n_d), np.int64)
    acc[0] = np.abs(q[0] - d)
    for n in range(1, n_q):
        for m in range(n_d):
            c = abs(q[n] - d[m])
            for i, (dn, dm, w, a) in enumerate(steps):
                if n - dn >= 0 and m - dm >= 0:
                    v = acc[n - dn, m - dm] + (w * c + a)
                    if v < acc[n, m]:
                        acc[n, m], back[n, m] = v, i
    end = int(np.argmin(acc[-1]))
    path = np.full(n_q, np.nan)
    n, m = n_q - 1, end
    path[n] = m
    while n > 0:
        dn, dm, _, _ = steps[back[n, m]]
        n, m = n - dn, m - dm
        path[n] = m
    for i in range(1, n_q - 1):
        if np.isnan(path[i]):
            path[i] = 0.5 * (path[i - 1] + path[i + 1])
    cost, start = float(acc[-1, end]), int(path[0])
    if smooth == 0 and steady == 0:
        return cost, start, end, path
    fw = np.ones(n_q)
    for i in range(1, n_q - 1):
        if q[i] > q[i - 1] and q[i] >= q[i + 1] and q[i] > q.mean() and peak_weight != 1.0:
            fw[i] = peak_weight
    for i in range(n_q):
        if taper > 1:
            fw[i] *= min(1.0, (min(i, n_q - 1 - i) + 1) / taper)
    # normal equations of the quadratic objective, assembled term by term
    mat = np.diag(fw)
    for i in range(1, n_q - 1):
        row = np.zeros(n_q)
        row[i - 1], row[i], row[i + 1] = 1.0, -2.0, 1.0
        mat += smooth * np.outer(row, row)
    rows = []
    for i in range(n_q - 1):
        row = np.zeros(n_q)
        row[i], row[i + 1] = -1.0, 1.0
        rows.append(row)
    r1 = np.array(rows)
    r1 -= r1.mean(axis=0)  # rate minus the mean rate
    mat += steady * r1.T @ r1
    fit = np.linalg.solve(mat, fw * path)
    rate = np.clip(np.diff(fit), 0.5, 2.0)
    p = np.concatenate([[0.0], np.cumsum(rate)])
    p += max(fit.mean() - p.mean(), 0.0)
    p -= max(p[-1] - (n_d - 1), 0.0)
    if p[0] < 0:  # longer than the clip: the path stays
        return cost, start, end, path
    return cost, start, end, p


# ---------------------------------------------------------------- the paper's kernel equals librosa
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


@pytest.mark.parametrize("penalty,equal", [(0.0, True), (0.2, True), (0.5, False), (0.05, True)])
def test_weighted_steps_match_librosa(penalty: float, equal: bool) -> None:
    """Without the fit, the weighted kernel is librosa's DTW given the same weights_mul / weights_add."""
    rng = np.random.default_rng(int(100 * penalty) + equal)
    t = np.arange(160) / 20.0
    d = np.stack([0.5 + 0.4 * np.sin(2 * np.pi * (0.5 + rng.random()) * t + rng.random() * 6) for _ in range(12)])
    d = np.concatenate([d, rng.random((12, 160))])
    q = 0.5 + 0.4 * np.sin(2 * np.pi * 1.3 * np.arange(80) / 20.0)
    mul, add = step_weights(penalty, equal)
    cost, start, end, pos = subsequence_dtw_batch(q, d, penalty, equal)
    for i in range(d.shape[0]):
        ref_cost, wp = librosa_subseq(q, d[i], mul, add)
        assert cost[i] == pytest.approx(ref_cost, rel=1e-9, abs=1e-9)
        assert (start[i], end[i]) == (wp[0, 1], wp[-1, 1]), f"candidate {i}"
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


# ---------------------------------------------------------------- the whole warper against the reference
@pytest.mark.parametrize("settings", [
    {},
    {"step_penalty": 0.2, "equal_frames": True},
    {"step_penalty": 0.2, "equal_frames": True, "smooth": 300.0, "steady": 10.0},
    {"step_penalty": 0.1, "equal_frames": True, "smooth": 30.0, "peak_weight": 10.0},
    {"step_penalty": 0.0, "equal_frames": False, "smooth": 0.0, "steady": 50.0},
    {"step_penalty": 0.2, "equal_frames": True, "smooth": 1000.0, "steady": 10.0, "taper": 10.0},
])
def test_matches_the_slow_reference(settings: dict[str, float]) -> None:
    rng = np.random.default_rng(11)
    n, m, k = 40, 90, 10
    q = bumps(7.0, n, 2.0) + 0.2 * rng.random(n)
    d = np.stack([bumps(5.0 + 6.0 * rng.random(), m, 5 * rng.random()) + 0.3 * rng.random(m) for _ in range(k)])
    d[-2:] = rng.random((2, m))  # and white noise, where the path zig-zags
    cost, start, end, pos = subsequence_dtw_batch(q, d, **settings)  # type: ignore[arg-type]
    for i in range(k):
        ref_cost, ref_start, ref_end, ref_pos = reference(q, d[i], **settings)  # type: ignore[arg-type]
        assert cost[i] == pytest.approx(ref_cost, rel=1e-9, abs=1e-9)
        assert (start[i], end[i]) == (ref_start, ref_end), f"candidate {i}"
        np.testing.assert_allclose(pos[i], ref_pos, rtol=0, atol=1e-8, err_msg=f"candidate {i}")


def test_the_engine_default_matches_the_reference_at_engine_size() -> None:
    rng = np.random.default_rng(12)
    q = bumps(11.0, 80, 4.0)
    d = np.stack([bumps(9.0 + 8.0 * rng.random(), 160, 10 * rng.random()) for _ in range(4)])
    _, _, _, pos = warp(q, d)
    for i in range(d.shape[0]):
        _, _, _, ref = reference(q, d[i], DEFAULT.warp_step_penalty, DEFAULT.warp_equal_frames, DEFAULT.warp_smooth,
                                 DEFAULT.warp_peak_weight, DEFAULT.warp_steady, DEFAULT.warp_taper)
        np.testing.assert_allclose(pos[i], ref, rtol=0, atol=1e-8)


def test_density_peaks() -> None:
    x = np.array([0.0, 1.0, 0.0, 0.2, 0.1, 0.9, 0.9, 0.0, 1.0])
    np.testing.assert_array_equal(density_peaks(x), [1, 5])  # 0.2 is below the mean; plateaus count once


# ---------------------------------------------------------------- slope bounds and the time map's shape
@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("cfg", [None, DEFAULT], ids=["paper", "engine"])
def test_slope_constraint_on_every_path(seed: int, cfg: EngineConfig | None) -> None:
    rng = np.random.default_rng(100 + seed)
    n, m, k = 80, 160, 48
    q = rng.random(n) * rng.random()  # varied scales, so paths hit both slope limits
    d = rng.random((k, m)) ** (1 + 3 * rng.random((k, 1)))
    cost, start, end, pos = subsequence_dtw_batch(q, d) if cfg is None else warp(q, d, cfg)
    assert np.isfinite(cost).all() and np.isfinite(pos).all()
    assert (pos >= 0).all() and (pos <= m - 1).all()
    steps = np.diff(pos, axis=1)
    assert (steps >= 0.5 - 1e-12).all() and (steps <= 2.0 + 1e-12).all(), (steps.min(), steps.max())
    assert (end > start).all()
    if cfg is None:  # the path itself
        np.testing.assert_array_equal(pos[:, 0], start)
        np.testing.assert_array_equal(pos[:, -1], end)
        # the kernel's cost is the sum of |q - d| along its own path (at integer positions)
        for i in range(k):
            on = pos[i] == np.floor(pos[i])
            assert cost[i] >= np.abs(q[on] - d[i, pos[i, on].astype(int)]).sum() - 1e-9


@pytest.mark.parametrize("q_phase", [0.0, 3.0, 6.5])
@pytest.mark.parametrize("q_period,d_period", [(10.0, 12.0), (12.0, 10.0), (9.0, 12.0), (12.0, 9.0)])
def test_constant_tempi_give_a_constant_rate(q_period: float, d_period: float, q_phase: float) -> None:
    """Query bumps every q_period frames, source bumps every d_period: the clip plays at
    d_period / q_period source frames per output frame, the same on every frame but the free ends,
    whatever the phases, and its bumps are played on the query's bumps."""
    k = 6
    phases = np.linspace(0, d_period, k, endpoint=False)
    q = bumps(q_period, 80, q_phase)
    d = np.stack([bumps(d_period, 160, ph) for ph in phases])
    _, _, _, pos = warp(q, d)
    rate = np.diff(pos, axis=1)
    want = d_period / q_period
    mid = rate[:, 12:-12]
    assert np.abs(mid - want).max() < 0.065 * want, (mid.min(), mid.max(), want)
    assert np.abs(rate - want).max() < 0.08 * want, (rate.min(), rate.max(), want)  # the ends too
    assert np.abs(np.diff(rate, axis=1)).max() < 0.01 * want  # no zig-zag: gradual everywhere
    for i in range(k):  # source bump centres are played at query bump centres (bumps: sigma 2.5 frames)
        src = np.arange(phases[i], 160, d_period)
        inside = src[(src > pos[i, 12]) & (src < pos[i, -12])]
        at = np.interp(inside, pos[i], np.arange(80.0))
        off = (at - q_phase) / q_period
        assert inside.size >= 3 and np.abs(off - np.round(off)).max() * q_period < 2.0, at


@pytest.mark.parametrize("first", [0.0, 2.0, 5.0, 8.0])
def test_a_tempo_change_gives_one_smooth_change_of_rate(first: float) -> None:
    """The music speeds up half way (four beats 10 frames apart, then 8 apart); the clip's bumps are every
    12 frames: the rate goes from about 1.2 to about 1.5 once, monotonically, without oscillating."""
    beats = first + np.concatenate([[0.0], np.cumsum([10.0] * 4 + [8.0] * 10)])
    f = np.arange(80.0)[:, None]
    q = np.exp(-0.5 * ((f - beats[None]) / 2.5) ** 2).sum(axis=1)
    d = np.stack([bumps(12.0, 160, ph) for ph in (0.0, 5.0)])
    _, _, _, pos = warp(q, d)
    for rate in np.diff(pos, axis=1):
        assert 1.1 < rate[5:20].mean() < 1.3, rate[5:20]
        assert 1.4 < rate[-20:-5].mean() < 1.6, rate[-20:-5]
        inner = rate[3:-3]
        change = np.diff(inner)
        assert change.min() > -0.005, change.min()  # monotone, but for ripples of a few thousandths
        assert np.abs(change).sum() < 1.25 * (inner.max() - inner.min())  # one change, no oscillation
        assert np.abs(change).max() < 0.03  # gradual, never frame to frame


@pytest.mark.parametrize("level_q,level_d", [(0.5, 0.5), (0.0, 0.0), (0.3, 0.8)])
def test_flat_densities_give_rate_one(level_q: float, level_d: float) -> None:
    _, _, _, pos = warp(np.full(80, level_q), np.full((3, 160), level_d))
    np.testing.assert_allclose(np.diff(pos, axis=1), 1.0, atol=1e-9)
    assert (pos >= 0).all() and (pos <= 159).all()


def test_the_fit_keeps_the_map_inside_a_clip_at_the_limits() -> None:
    """Paths pinned at the clip's ends and at both rate limits stay inside and within [0.5, 2]."""
    q = np.concatenate([np.zeros(40), np.ones(40)])
    d = np.stack([np.concatenate([np.zeros(20), np.ones(140)]), np.concatenate([np.ones(140), np.zeros(20)]),
                  np.linspace(0, 1, 160), np.linspace(1, 0, 160)])
    for smooth in (1.0, 300.0, 1e5):
        _, _, _, pos = subsequence_dtw_batch(q, d, 0.2, True, smooth, 1.0, 10.0)
        assert (pos >= 0).all() and (pos <= 159 + 1e-9).all()
        r = np.diff(pos, axis=1)
        assert (r >= 0.5 - 1e-12).all() and (r <= 2.0 + 1e-12).all()


# ---------------------------------------------------------------- the paper's kernel on exact copies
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


def test_empty_batch_and_bad_arguments() -> None:
    cost, start, end, pos = subsequence_dtw_batch(np.zeros(80), np.zeros((0, 160)))
    assert cost.shape == (0,) and pos.shape == (0, 80)
    with pytest.raises(ValueError):
        subsequence_dtw_batch(np.zeros((2, 80)), np.zeros((3, 160)))
    with pytest.raises(ValueError):
        subsequence_dtw_batch(np.zeros(80), np.zeros(160))
    with pytest.raises(ValueError):
        subsequence_dtw_batch(np.zeros(80), np.zeros((2, 160)), step_penalty=-1.0)
    with pytest.raises(ValueError):
        subsequence_dtw_batch(np.zeros(80), np.zeros((2, 160)), smooth=10.0, peak_weight=0.0)
    with pytest.raises(ValueError):  # too short for the slowest rate once the map is fitted
        subsequence_dtw_batch(np.zeros(80), np.zeros((2, 30)), smooth=10.0)


@pytest.mark.parametrize("field", ["warp_step_penalty", "warp_smooth", "warp_steady", "warp_taper"])
def test_config_rejects_negative_strengths(field: str) -> None:
    with pytest.raises(ConfigError):
        EngineConfig(**{field: -1.0})  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        EngineConfig(warp_peak_weight=0.0)


def test_each_source_keeps_its_own_highest_rate() -> None:
    """``max_rate``: a source whose passage is fast is never played faster than its bound; the others keep 2x."""
    from engine.choreography.dtw import MAX_RATE, subsequence_dtw_batch

    n = 80
    q = np.sin(np.linspace(0, 16 * np.pi, n)) ** 2  # beats every 5 frames
    src = np.sin(np.linspace(0, 16 * np.pi, 160)) ** 2  # the same beats every 10 frames: best played at 2x
    sources = np.stack([src, src, src])
    _, _, _, free = subsequence_dtw_batch(q, sources, 0.2, True, 3000.0, 1.0, 3.0, 10.0)
    assert np.diff(free, axis=1).max() > 1.5  # unbounded, the fit speeds them up
    bound = np.array([1.0, 1.3, MAX_RATE])
    _, _, _, pos = subsequence_dtw_batch(q, sources, 0.2, True, 3000.0, 1.0, 3.0, 10.0, max_rate=bound)
    rates = np.diff(pos, axis=1)
    assert (rates.max(axis=1) <= bound + 1e-9).all()
    np.testing.assert_array_equal(pos[2], free[2])
    with pytest.raises(ValueError, match="max_rate"):
        subsequence_dtw_batch(q, sources, max_rate=np.ones(2))
