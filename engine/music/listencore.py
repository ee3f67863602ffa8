"""The listener's numba kernels: its feature vector (every formula of ``listen_features``' table) and its smoother.

``ListenFeatures`` keeps the buffers (per-frame quantities, mel power, spectral peaks) and the state (noise floor,
restarts); ``vector`` reads them at one listener-frame boundary. It was numpy (about 60 small array calls per
frame, 4-5 ms of every 1-s hop); here it is one call. Its sums run in order, where numpy's pairwise sums group
them differently, so a feature may differ from the numpy formula in its last bits (tests/engine/music compare them).
``smooth`` is the HMM's backward pass (``listener.Listener``), the same arithmetic in the same order as the plain
Python loop it replaced.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# the content features' rows of the windows array, in this order (listen_features._W's keys)
CONTENT = ("evar", "gap05", "gap1", "gap2", "gap4", "deep", "midgap", "flux05", "flux", "pulse2", "pulse", "pulse4",
           "prep", "lowgap", "specstab", "low", "high", "censd", "hfsd", "hold05", "hold", "glide", "hold3", "recur",
           "renew")
_EVAR, _GAP05, _GAP1, _GAP2, _GAP4, _DEEP, _MIDGAP, _FLUX05, _FLUX, _PULSE2, _PULSE, _PULSE4, _PREP, _LOWGAP, \
    _SPECSTAB, _LOW, _HIGH, _CENSD, _HFSD, _HOLD05, _HOLD, _GLIDE, _HOLD3, _RECUR, _RENEW = range(len(CONTENT))


@njit(cache=True)
def _win(wins: np.ndarray, f: int, age: int, n: int) -> int:
    w = min(wins[f, 0], age, n)
    return w if w >= wins[f, 1] else 0


@njit(cache=True)
def mean_db(x: np.ndarray) -> float:
    """dB of the mean power of levels ``x`` (dB)."""
    top = x.max()
    s = 0.0
    for v in x:
        s += 10.0 ** ((v - top) / 10.0)
    return top + 10.0 * math.log10(s / x.shape[0])


@njit(cache=True)
def _std(x: np.ndarray) -> float:
    m = x.sum() / x.shape[0]
    s = 0.0
    for v in x:
        s += (v - m) * (v - m)
    return math.sqrt(s / x.shape[0])


@njit(cache=True)
def _below(x: np.ndarray, thr: float) -> float:
    c = 0
    for v in x:
        if v < thr:
            c += 1
    return c / x.shape[0]


@njit(cache=True)
def _pulse(o: np.ndarray, fps: int) -> tuple[float, float]:
    """The onsets' normalised autocorrelation: its peak over lags 0.3..1 s (each lag over at least half a second
    of overlap), and its value at twice that lag (0 where the window is too short for it)."""
    n = o.shape[0]
    lo, hi = int(0.3 * fps), min(fps, n - fps // 2)
    x = o - o.sum() / n
    e = 0.0
    for v in x:
        e += v * v
    if e <= 1e-12 or hi <= lo:
        return 0.0, 0.0
    top = min(2 * hi, n - fps // 2)
    best, k = -np.inf, lo
    for lag in range(lo, hi + 1):  # only the lags looked at: the peak's range, then twice the peak's lag
        a = _acf(x, lag, e)
        if a > best:
            best, k = a, lag
    return best, _acf(x, 2 * k, e) if 2 * k <= top else 0.0


@njit(cache=True)
def _acf(x: np.ndarray, lag: int, e: float) -> float:
    """The normalised autocorrelation of ``x`` (mean removed, energy ``e``) at ``lag``."""
    n = x.shape[0]
    s = 0.0
    for i in range(n - lag):
        s += x[i] * x[i + lag]
    return s / (n - lag) * (n / e)


@njit(cache=True)
def _band_db(pw: np.ndarray, a: int, b: int) -> np.ndarray:
    """(n_mels,) dB of the mean power of mel frames [a, b)."""
    s = np.zeros(pw.shape[1])
    for i in range(a, b):
        s += pw[i]
    return 10.0 * np.log10(s / (b - a) + 1e-12)


@njit(cache=True)
def vector(q: np.ndarray, pw: np.ndarray, pk: np.ndarray, hk: np.ndarray, floor: np.ndarray, has_floor: bool,
           n: int, age: int, wins: np.ndarray, fps: int, lag: int, recur_last: int, out: np.ndarray) -> None:
    """The feature vector at buffered mel frame ``n`` into ``out`` (N_FEATURES,), NaN where undefined.

    q (f, 12) per-frame quantities (listen_features._push's columns), pw (f, n_mels) mel power, pk / hk (f, P)
    spectral peaks and those held 0.3 s, floor (n_mels,) dB (used when ``has_floor``), age the mel frames since the
    current sound started, wins (len(CONTENT), 2) each content feature's window and shortest window in mel
    frames; ``out``'s first two entries are the level features, then CONTENT's order."""
    out[:] = np.nan
    if has_floor:
        h = min(n, fps // 2)
        cur = _band_db(pw, n - h, n)
        s, c = 0.0, 0
        for b in range(cur.shape[0]):
            d = cur[b] - floor[b]
            if d > 0:
                s += d
            if d > 10.0:
                c += 1
        out[0] = s / cur.shape[0]
        out[1] = c / cur.shape[0]
    o = 2  # the content features' offset in out
    tenth = fps // 10
    w = _win(wins, _EVAR, age, n) // tenth
    if w:
        x = np.empty(w)
        for j in range(w):
            i = n - w * tenth + j * tenth
            x[j] = 10.0 * math.log10(q[i: i + tenth, 7].sum() / tenth)
        out[o + _EVAR] = _std(x)
    for f, thr in ((_GAP05, 6.0), (_GAP1, 6.0), (_GAP2, 10.0), (_GAP4, 10.0), (_DEEP, 20.0)):
        w = _win(wins, f, age, n)
        if w:
            out[o + f] = _below(q[n - w: n, 0], 10.0 * math.log10(q[n - w: n, 7].sum() / w) - thr)
    w = _win(wins, _MIDGAP, age, n)
    if w:
        x = q[n - w: n, 5].copy()
        out[o + _MIDGAP] = _below(x, mean_db(x) - 6.0)
    for f in (_FLUX05, _FLUX):
        w = _win(wins, f, age, n)
        if w:
            out[o + f] = q[n - w: n, 1].sum() / w
    for f in (_PULSE2, _PULSE, _PULSE4):
        w = _win(wins, f, age, n)
        if w:
            peak, rep = _pulse(q[n - w: n, 1].copy(), fps)
            out[o + f] = peak
            if f == _PULSE and _win(wins, _PREP, age, n):
                out[o + _PREP] = rep
    w = _win(wins, _LOWGAP, age, n)
    if w:
        x = q[n - w: n, 6].copy()
        out[o + _LOWGAP] = _below(x, mean_db(x) - 10.0)
    w = _win(wins, _SPECSTAB, age, n)
    if w:
        h = w // 2
        now = _band_db(pw, n - h, n)
        before = _band_db(pw, n - 2 * h, n - h)
        d = (now - now.sum() / now.shape[0]) - (before - before.sum() / before.shape[0])
        out[o + _SPECSTAB] = np.abs(d).sum() / d.shape[0]
    w = _win(wins, _LOW, age, n)
    if w:
        out[o + _LOW] = mean_db(q[n - w: n, 3].copy())
        out[o + _HIGH] = mean_db(q[n - w: n, 4].copy())
        out[o + _CENSD] = _std(q[n - w: n, 2].copy())
        out[o + _HFSD] = _std(q[n - w: n, 4].copy())
    for f in (_HOLD05, _HOLD):
        w = _win(wins, f, age, n)
        if w:
            base = q[n - w: n - lag, 8].sum()
            out[o + f] = q[n - w + lag: n, 9].sum() / base if base > 0 else 0.0
            if f == _HOLD:
                out[o + _GLIDE] = q[n - w + lag: n, 10].sum() / base if base > 0 else 0.0
    w = _win(wins, _HOLD3, age, n)
    if w:
        base = q[n - w: n - 3 * lag, 8].sum()
        out[o + _HOLD3] = q[n - w + 3 * lag: n, 11].sum() / base if base > 0 else 0.0
    w = _win(wins, _RECUR, age, n)
    if w:
        last = min(recur_last, w // 2)
        p = pk.shape[1]
        occ = np.zeros(p)
        for i in range(n - w, n - last):
            for b in range(p):
                if pk[i, b]:
                    occ[b] += 1.0
        occ /= w - last
        tot, s, new = 0, 0.0, 0
        for i in range(n - last, n):
            for b in range(p):
                if pk[i, b]:
                    tot += 1
                    s += occ[b]
                if hk[i, b] and occ[b] < 0.5:
                    new += 1
        out[o + _RECUR] = s / tot if tot else 0.0
        if _win(wins, _RENEW, age, n):
            out[o + _RENEW] = new / tot if tot else 0.0


@njit(cache=True)
def smooth(at: np.ndarray, emits: np.ndarray, fwd: np.ndarray, out: np.ndarray) -> None:
    """The listener HMM's smoothed posteriors into ``out`` (k, S): a backward pass from the last frame over the
    forward messages ``fwd`` (k, S) and the scaled likelihoods ``emits`` (k, S), transitions ``at`` (S, S)."""
    k, ns = fwd.shape
    b = np.ones(ns)
    g = np.empty(ns)
    c = np.empty(ns)
    for i in range(k - 1, -1, -1):
        z = 0.0
        for j in range(ns):
            g[j] = fwd[i, j] * b[j]
            z += g[j]
        for j in range(ns):
            out[i, j] = g[j] / z
            c[j] = emits[i, j] * b[j]
        z = 0.0
        for r in range(ns):
            s = 0.0
            for j in range(ns):
                s += at[r, j] * c[j]
            b[r] = s
            z += s
        for r in range(ns):
            b[r] /= z
