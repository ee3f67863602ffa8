"""Batched subsequence DTW with the slope constraint [0.5, 2] and a smooth time map (the Dynamic Time-Warper W).

Step sizes (query step, source step) are (1, 1), (1, 2) and (2, 1), as librosa's
``step_sizes_sigma``. The cost of a step is ``weight * C[landing cell] + penalty`` as librosa's
``weights_mul`` / ``weights_add``: with ``equal_frames`` the (2, 1) step, which plays two output
(query) frames, counts its cell twice (so slow paths are not cheaper per output frame), and
``step_penalty`` is added to each (1, 2) and (2, 1) step (the rate leaves the clip's own speed
only where the densities pay for it). Ties go to the first step in that order, and the path may
start and end at any source frame. With the defaults the kernel gives the same cost and path as
``librosa.sequence.dtw(C, subseq=True, step_sizes_sigma=STEPS)`` (the paper's warper); with
weights it equals librosa given the same ``weights_mul`` / ``weights_add`` (``step_weights``).

``smooth`` or ``steady`` > 0 then fits a smooth time map through the path (a Whittaker smoother:
least squares to the path, weighted ``peak_weight`` at the query's density peaks, the beats, and 1
elsewhere, less over the first and last ``taper`` frames, where the free ends of the path carry no
correspondence past the last beat; plus ``smooth`` times the squared frame-to-frame change of rate
and ``steady`` times the squared deviation of the rate from the map's mean rate, the tempo ratio the
alignment found), and bounds the map's rate to [0.5, 2] and its positions to the clip. All K
candidates run in one numba kernel; ``warp_batch`` takes the strengths from an ``EngineConfig``.
"""

from __future__ import annotations

import functools

import numba
import numpy as np

from ..config import EngineConfig

# Serial on purpose: a parallel numba region left spinning worker threads that slowed the torch
# inference sharing the cores 5-10x; the serial kernel with reused scratch rows takes ~4 ms for K=512
# (the DP ~3.5 ms, the time-map fit ~0.5 ms).
STEPS = np.array([[1, 1], [1, 2], [2, 1]], dtype=np.int64)
MIN_RATE = 0.5
MAX_RATE = 2.0


def step_weights(step_penalty: float = 0.0, equal_frames: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(weights_mul (3,), weights_add (3,)) of the steps in STEPS order, as librosa takes them."""
    if step_penalty < 0:
        raise ValueError("step_penalty must be >= 0")
    mul = np.array([1.0, 1.0, 2.0 if equal_frames else 1.0])
    add = np.array([0.0, step_penalty, step_penalty])
    return mul, add


@numba.njit(cache=True, nogil=True)
def _one(q: np.ndarray, d: np.ndarray, mul: np.ndarray, add: np.ndarray, pos: np.ndarray, acc: np.ndarray,
         step: np.ndarray) -> tuple[float, int, int]:
    """One alignment. acc: (3, M) scratch rows (n, n-1, n-2 cyclically); step: (N, M) int8 scratch."""
    n_q, n_d = q.shape[0], d.shape[0]
    inf = np.inf
    w1, w2 = mul[1], mul[2]
    a1, a2 = add[1], add[2]
    for m in range(n_d):
        acc[0, m] = abs(q[0] - d[m])
        acc[1, m] = inf
        acc[2, m] = inf
    for n in range(1, n_q):
        cur, p1, p2 = n % 3, (n - 1) % 3, (n - 2) % 3
        qn = q[n]
        acc[cur, 0] = inf
        for m in range(1, n_d):
            c = abs(qn - d[m])
            best = acc[p1, m - 1] + c  # (1, 1)
            s = 0
            if m >= 2:
                v = acc[p1, m - 2] + (w1 * c + a1)  # (1, 2)
                if v < best:
                    best, s = v, 1
            if n >= 2:
                v = acc[p2, m - 1] + (w2 * c + a2)  # (2, 1)
                if v < best:
                    best, s = v, 2
            acc[cur, m] = best
            step[n, m] = s
    last = (n_q - 1) % 3
    end = 0
    cost = acc[last, 0]
    for m in range(1, n_d):
        if acc[last, m] < cost:
            cost, end = acc[last, m], m
    # backtrack; rows skipped by a (2, 1) step get the midpoint of their neighbours
    for i in range(n_q):
        pos[i] = -1.0
    n, m = n_q - 1, end
    pos[n] = m
    while n > 0:
        s = step[n, m]
        if s == 0:
            n, m = n - 1, m - 1
        elif s == 1:
            n, m = n - 1, m - 2
        else:
            n, m = n - 2, m - 1
        if n < 0 or m < 0:
            break
        pos[n] = m
    for i in range(1, n_q - 1):
        if pos[i] < 0:
            pos[i] = 0.5 * (pos[i - 1] + pos[i + 1])
    return cost, int(pos[0]), end


@numba.njit(cache=True, nogil=True, fastmath=True)
def _matvec(a: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    """out = a @ x (vectorised: the sum order may differ from numpy's, the same on every run)."""
    for i in range(a.shape[0]):
        acc = 0.0
        for j in range(a.shape[1]):
            acc += a[i, j] * x[j]
        out[i] = acc


@numba.njit(cache=True, nogil=True)
def _fit(pos: np.ndarray, smoother: np.ndarray, n_d: int, raw: np.ndarray, rate: np.ndarray, top_rate: float) -> None:
    """Replace the path ``pos`` (N,) by its smoothed map (``smoother`` @ pos), rate bounded to
    [MIN_RATE, top_rate], shifted to keep its mean and then into [0, n_d - 1]. raw, rate: (N,) scratch."""
    n_q = pos.shape[0]
    for i in range(n_q):
        raw[i] = pos[i]
    _matvec(smoother, raw, pos)
    mean_fit = 0.0
    for i in range(n_q):
        mean_fit += pos[i]
    for i in range(n_q - 1):
        r = pos[i + 1] - pos[i]
        rate[i] = min(max(r, MIN_RATE), top_rate)
    pos[0] = 0.0
    for i in range(n_q - 1):
        pos[i + 1] = pos[i] + rate[i]
    mean_new = 0.0
    for i in range(n_q):
        mean_new += pos[i]
    shift = (mean_fit - mean_new) / n_q
    if shift < 0.0:  # pos[0] == 0 here
        shift = 0.0
    top = n_d - 1.0
    if pos[n_q - 1] + shift > top:
        shift = top - pos[n_q - 1]
    if shift < 0.0:  # the fitted map is longer than the clip (short sources only): keep the path
        for i in range(n_q):
            pos[i] = raw[i]
        return
    for i in range(n_q):
        pos[i] = pos[i] + shift


@numba.njit(cache=True, nogil=True)
def _batch(q: np.ndarray, d: np.ndarray, mul: np.ndarray, add: np.ndarray, smoother: np.ndarray,
           cost: np.ndarray, start: np.ndarray, end: np.ndarray, pos: np.ndarray, max_rate: np.ndarray) -> None:
    n_q, n_d = q.shape[0], d.shape[1]
    acc = np.empty((3, n_d))
    step = np.zeros((n_q, n_d), np.int8)
    raw = np.empty(n_q)
    rate = np.empty(n_q)
    fit = smoother.shape[0] == n_q
    for k in range(d.shape[0]):
        c, s, e = _one(q, d[k], mul, add, pos[k], acc, step)
        cost[k] = c
        start[k] = s
        end[k] = e
        if fit:
            _fit(pos[k], smoother, n_d, raw, rate, min(MAX_RATE, max(MIN_RATE, max_rate[k])))


def density_peaks(x: np.ndarray) -> np.ndarray:
    """(N,) -> indices of the strict local maxima of x that rise above the mean (the density's beats)."""
    x = np.asarray(x, np.float64)
    if x.shape[0] < 3:
        return np.zeros(0, np.int64)
    inner = (x[1:-1] > x[:-2]) & (x[1:-1] >= x[2:]) & (x[1:-1] > x.mean())
    return np.flatnonzero(inner) + 1


@functools.lru_cache(maxsize=64)
def _smoother(n: int, smooth: float, steady: float, taper: float, peaks: tuple[int, ...],
              peak_weight: float) -> np.ndarray:
    """(N, N) matrix S = (W + smooth D2' D2 + steady D1' P D1)^-1 W: the map p minimising
    sum W (p - path)^2 + smooth sum (change of rate)^2 + steady sum (rate - mean rate)^2
    (D1, D2: first and second differences, P: removes the mean of the rates; W: peak_weight at the
    peaks, 1 elsewhere, ramping up from 1 / taper over the first and last ``taper`` frames)."""
    w = np.ones(n)
    w[list(peaks)] = peak_weight
    if taper > 1:
        i = np.arange(n, dtype=np.float64)
        w *= np.minimum(1.0, (np.minimum(i, n - 1 - i) + 1) / taper)
    eye = np.eye(n)
    d1 = np.diff(eye, 1, axis=0)
    d2 = np.diff(eye, 2, axis=0)
    centre = np.eye(n - 1) - 1.0 / (n - 1)
    a = np.diag(w) + smooth * (d2.T @ d2) + steady * (d1.T @ centre @ d1)
    return np.linalg.solve(a, np.diag(w))


def smoother_matrix(query: np.ndarray, smooth: float, peak_weight: float = 1.0, steady: float = 0.0,
                    taper: float = 0.0) -> np.ndarray:
    """The (N, N) smoothing matrix the kernel applies to every path for this query (N = len(query))."""
    if smooth < 0 or steady < 0 or taper < 0 or peak_weight <= 0:
        raise ValueError("smooth, steady and taper must be >= 0 and peak_weight > 0")
    q = np.asarray(query, np.float64)
    peaks = tuple(int(i) for i in density_peaks(q)) if peak_weight != 1.0 else ()
    return _smoother(q.shape[0], float(smooth), float(steady), float(taper), peaks, float(peak_weight))


def subsequence_dtw_batch(
    query: np.ndarray, sources: np.ndarray, step_penalty: float = 0.0, equal_frames: bool = False,
    smooth: float = 0.0, peak_weight: float = 1.0, steady: float = 0.0, taper: float = 0.0,
    max_rate: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Align one query against K sources with cost |query[n] - source[m]|.

    query: (N,) target tempo-density (e.g. 80 samples); sources: (K, M) with M >= N / 2 (e.g. 160).
    step_penalty, equal_frames: the step weights (module docstring); smooth, steady, peak_weight, taper:
    the time-map fit (smooth = steady = 0: positions are the DTW path itself); max_rate: (K,) each source's
    highest rate for the fitted map (within [MIN_RATE, MAX_RATE]; None: MAX_RATE for all), so a fast passage is
    not played faster than a dancer moves.
    Returns (cost (K,), start (K,) int, end (K,) int, positions (K, N) float64): cost, start and end are
    the DTW path's (its accumulated cost and first and last source frame); positions[k, n] is the
    source frame played at query frame n: the path (fractional where a (2, 1) step skipped a row)
    or, with ``smooth``, the fitted map (rate in [0.5, 2] throughout, within [0, M - 1]).
    """
    q = np.ascontiguousarray(query, dtype=np.float64)
    d = np.ascontiguousarray(sources, dtype=np.float64)
    if d.ndim != 2 or q.ndim != 1:
        raise ValueError("query must be (N,), sources (K, M)")
    mul, add = step_weights(step_penalty, equal_frames)
    fit = smoother_matrix(q, smooth, peak_weight, steady, taper) if smooth > 0 or steady > 0 else np.zeros((0, 0))
    if fit.shape[0] and (d.shape[1] - 1) < MIN_RATE * (q.shape[0] - 1):
        raise ValueError("sources are too short for the query at the slowest rate")
    k = d.shape[0]
    cost = np.empty(k)
    start = np.empty(k, np.int64)
    end = np.empty(k, np.int64)
    pos = np.empty((k, q.shape[0]))
    top = np.full(k, MAX_RATE) if max_rate is None else np.ascontiguousarray(max_rate, dtype=np.float64)
    if top.shape != (k,):
        raise ValueError(f"max_rate must be (K,) = ({k},), got {top.shape}")
    if k:
        _batch(q, d, mul, add, np.ascontiguousarray(fit), cost, start, end, pos, top)
    return cost, start, end, pos


def warp_batch(query: np.ndarray, sources: np.ndarray, cfg: EngineConfig, max_rate: np.ndarray | None = None
               ) -> tuple[np.ndarray, ...]:
    """``subsequence_dtw_batch`` with the engine's warp settings (``cfg.warp_*``) and each source's highest rate."""
    return subsequence_dtw_batch(query, sources, cfg.warp_step_penalty, cfg.warp_equal_frames, cfg.warp_smooth,
                                 cfg.warp_peak_weight, cfg.warp_steady, cfg.warp_taper, max_rate)
