"""The listener's features in plain numpy, as before the numba kernel: the oracle the kernel is checked against."""

from __future__ import annotations

import math

import numpy as np

from engine.music.listen_features import FEATURE_NAMES, N_FEATURES, ListenFeatures

_add = np.add.reduce


def reference_vector(self: ListenFeatures, n: int) -> np.ndarray:
    """The feature vector at buffered mel frame ``n`` of ``self``, computed with numpy as the kernel used to be."""
    fps = self.rates.mel_fps
    q = self._q[:n]
    e = q[:, 0]
    v = np.full(N_FEATURES, np.nan)
    pw = self._pow[:n]
    floor = self._floor
    if floor is not None:
        h = min(n, fps // 2)
        cur = 10.0 * np.log10(_add(pw[n - h:]) / h + 1e-12)
        v[0] = float(_add(np.maximum(cur - floor, 0.0))) / cur.shape[0]
        v[1] = float(np.count_nonzero(cur - floor > 10.0)) / cur.shape[0]
    age = self._n - self._seg
    ix, wins = {name: i for i, name in enumerate(FEATURE_NAMES)}, self._w

    def win(name: str) -> int:
        w, least = wins[name]
        w = min(w, age, n)
        return w if w >= least else 0

    tenth = fps // 10
    w = win("evar") // tenth
    if w:
        v[ix["evar"]] = _std(10.0 * np.log10(_add(q[n - w * tenth: n, 7].reshape(w, tenth), 1) / tenth))
    for name, thr in (("gap05", 6.0), ("gap1", 6.0), ("gap2", 10.0), ("gap4", 10.0), ("deep", 20.0)):
        w = win(name)
        if w:
            x = e[n - w:]
            v[ix[name]] = float(np.count_nonzero(x < 10.0 * math.log10(float(_add(q[n - w:, 7])) / w) - thr)) / w
    w = win("midgap")
    if w:
        v[ix["midgap"]] = _gap_share(q[n - w:, 5], 6.0)
    for name in ("flux05", "flux"):
        w = win(name)
        if w:
            v[ix[name]] = float(_add(q[n - w:, 1])) / w
    for name in ("pulse2", "pulse", "pulse4"):
        w = win(name)
        if w:
            pk, rep = _pulse(q[n - w:, 1], fps)
            v[ix[name]] = pk
            if name == "pulse" and win("prep"):
                v[ix["prep"]] = rep
    w = win("lowgap")
    if w:
        v[ix["lowgap"]] = _gap_share(q[n - w:, 6], 10.0)
    w = win("specstab")
    if w:
        h = w // 2
        a = 10.0 * np.log10(_add(pw[n - h:]) / h + 1e-12)
        b = 10.0 * np.log10(_add(pw[n - 2 * h: n - h]) / h + 1e-12)
        d = (a - _add(a) / a.shape[0]) - (b - _add(b) / b.shape[0])
        v[ix["specstab"]] = float(_add(np.abs(d))) / d.shape[0]
    w = win("low")
    if w:
        v[ix["low"]] = _mean_db(q[n - w:, 3])
        v[ix["high"]] = _mean_db(q[n - w:, 4])
        v[ix["censd"]] = _std(q[n - w:, 2])
        v[ix["hfsd"]] = _std(q[n - w:, 4])
    lag = self.cfg.peak_lag
    for name in ("hold05", "hold"):
        w = win(name)
        if w:
            base = float(q[n - w: n - lag, 8].sum())
            held = float(q[n - w + lag: n, 9].sum())
            v[ix[name]] = held / base if base > 0 else 0.0
            if name == "hold":
                v[ix["glide"]] = float(q[n - w + lag: n, 10].sum()) / base if base > 0 else 0.0
    w = win("hold3")
    if w:
        base = float(q[n - w: n - 3 * lag, 8].sum())
        v[ix["hold3"]] = float(q[n - w + 3 * lag: n, 11].sum()) / base if base > 0 else 0.0
    w = win("recur")
    if w:
        last = min(self._recur_last, w // 2)
        peaks = self._pk[:n]
        recent = peaks[n - last:]
        tot = int(np.count_nonzero(recent))
        occ = _add(peaks[n - w: n - last], 0) / (w - last)
        v[ix["recur"]] = float(_add(recent @ occ)) / tot if tot else 0.0
        if win("renew"):
            new = int(np.count_nonzero(self._hk[n - last: n][:, occ < 0.5]))
            v[ix["renew"]] = new / tot if tot else 0.0
    return v


def _std(x: np.ndarray) -> float:
    """np.std of a 1-d array, computed as it does."""
    d = x - _add(x) / x.shape[0]
    return math.sqrt(float(_add(d * d)) / x.shape[0])


def _gap_share(x: np.ndarray, db: float) -> float:
    """Share of levels ``x`` (dB) more than ``db`` below their mean power."""
    return float(np.count_nonzero(x < _mean_db(x) - db)) / x.shape[0]


def _mean_db(e: np.ndarray) -> float:
    """dB of the mean power of levels ``e`` (dB)."""
    top = float(np.maximum.reduce(e))
    return top + 10.0 * math.log10(float(_add(np.power(10.0, (e - top) / 10.0))) / e.shape[0])


def _pulse(o: np.ndarray, fps: int) -> tuple[float, float]:
    """The onsets' normalised autocorrelation: its peak over lags 0.3..1 s (each lag over at least half a
    second of overlap), and its value at twice that lag (0 where the window is too short for it)."""
    n = o.shape[0]
    lo, hi = int(0.3 * fps), min(fps, n - fps // 2)
    x = o - _add(o) / n
    e = float(x @ x)
    if e <= 1e-12 or hi <= lo:
        return 0.0, 0.0
    top = min(2 * hi, n - fps // 2)
    acf = np.correlate(x, x, "full")[n - 1: n + top] / (n - np.arange(top + 1)) * (n / e)
    k = lo + int(np.argmax(acf[lo: hi + 1]))
    return float(acf[k]), float(acf[2 * k]) if 2 * k <= top else 0.0
