"""The causal beat tracker's numba kernels: onsets, cumulative score, tempo HMM and the beat/off-beat check.

All the njit functions the tracker runs live in this one file, so numba's on-disk cache (which is keyed to
the file of each function, not to the files of the functions it calls) is rebuilt whenever any of them changes.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["chain_end", "chain_last", "evidence", "feed", "offset_now", "phase_step", "tempo_update"]

# Slots of the tracker's state used here (BeatTracker._ints / _flt, see engine.music.beattrack).
I_ANCHOR_OK = 2  # ints: 1 once the chain's position at a phase check (the anchor) is known
I_CONFIRM = 3  # ints: consecutive checks whose evidence favoured the other phase
I_OFFSET = 4  # ints: 1 while the output beats are the chain's half-beats
F_ANCHOR = 3  # flt: absolute mel frame of the chain's last beat at the last check
F_EVIDENCE = 4  # flt: the last evidence, in [-1, 1]: > 0 when the chain's half-beats carry more low-band onsets
I_CHANGES = 5  # ints: consecutive checks at which the recent music did not fit the tracked tempo
I_SINCE = 6  # ints: absolute frame of the last song change (the tempo's autocorrelation starts there)
F_FIT = 6  # flt: how well the tracked period fits the recent music (1: best of all tempi)
F_RECENT_CLARITY = 7  # flt: the recent music's pulse clarity
I_LOCK = 7  # ints: 1 + absolute frame of the chain's last beat as followed (chain_end; 0: none yet)


@njit(cache=True)
def chain_last(cs: np.ndarray, n: int, period: float, span: float = 1.0) -> int:
    """The cumulative score's best frame in the last ``span`` periods before absolute frame n (-1: none above 0)."""
    ring = cs.shape[0]
    lo = max(0, n - int(round(span * period)))
    best, arg = 0.0, -1
    for k in range(lo, n):
        v = cs[k % ring]
        if v > best:
            best, arg = v, k
    return arg


@njit(cache=True)
def chain_end(cs: np.ndarray, n: int, period: float, span: float, lock: int, margin: float) -> int:
    """The chain's last beat before absolute frame n, followed with hysteresis (-1: none).

    The best cumulative score of the last ``span`` periods (``chain_last``) replaces the chain followed so far
    (whose last beat was ``lock``, -1: none) only when it scores more than ``margin`` (a share) above that chain's
    newest beat heard: the best score within an eighth of a period of lock + m periods, the newest m whose eighth is
    all heard. Two chains a sixteenth apart (a pickup before every beat) score within a few per cent of each
    other, and the newest candidate of either can lead for a moment; without the margin the chain, and every beat
    back-traced from it, would jump to the other and back."""
    best = chain_last(cs, n, period, span)
    if lock < 0 or best < 0 or margin <= 0.0 or lock >= n:
        return best
    ring = cs.shape[0]
    lo = max(0, n - int(round(span * period)), n - ring + 1)
    half = max(1, int(round(period / 8.0)))
    m = int(math.floor((n - 1 - lock) / period + 0.5))
    keep, kv = -1, 0.0
    for mm in (m, m - 1):
        if mm < 0:
            continue
        c = int(round(lock + mm * period))
        if c + half > n - 1 or c - half < lo:
            continue
        for j in range(c - half, c + half + 1):
            v = cs[j % ring]
            if v > kv:
                kv, keep = v, j
        break
    if keep < 0 or cs[best % ring] > kv * (1.0 + margin):
        return best
    return keep


@njit(cache=True)
def _around(x: np.ndarray, pos: float, n: int, half: int) -> float:
    """Sum of ring ``x`` over the 2 half + 1 frames nearest absolute position ``pos`` (only frames heard, < n)."""
    ring = x.shape[0]
    c = int(round(pos))
    s = 0.0
    for k in range(c - half, c + half + 1):
        if 0 <= k < n and k > n - ring:
            s += x[k % ring]
    return s


@njit(cache=True)
def _moved(last: int, period: float, anchor: float, anchor_ok: int) -> bool:
    """Whether the chain's last beat is nearer half a period from the anchor than a whole number of periods
    (the cumulative score moved its chain to the other phase since the anchor was taken)."""
    if anchor_ok == 0 or last < 0:
        return False
    ph = (last - anchor) / period
    ph -= math.floor(ph)
    return 0.25 <= ph < 0.75


@njit(cache=True)
def evidence(low: np.ndarray, loud: np.ndarray, tot: np.ndarray, cs: np.ndarray, back: np.ndarray, n: int, last: int,
             period: float, phase: np.ndarray, since: int) -> float:
    """How much more the chain's half-beats than its beats carry low-band onsets ``low`` (kick and bass), over
    ``phase[1]`` beats back from the chain's last beat ``last``: along the back links while each steps about one
    period (within a quarter), on at the period from where one does not (the chain moved phase there, and
    the evidence is about where it is now); at each, the onsets within ``phase[6]`` periods either side.
    d = (E_half - E_chain) / (E_half + E_chain + phase[5] * 2 E_even + floor * beats) in [-1, 1], E_even what each
    would get if the window's low-band onsets were spread evenly over the beat (so a bass line that fills the
    beat is no evidence, a pulse on one phase is). Only frames before n - phase[7] count (their decay is known,
    ``feed``). d is scaled by how much of the music the low band is over the window (its power's share, from
    ``tot``: per frame the low band's power and all bands'; 0 at phase[9] dB, 1 from phase[10] dB): music whose
    low band is a small part of it (a quiet intro of pads and melody) gives no evidence. 0 without beats."""
    ring = cs.shape[0]
    n_beats, floor, spread = phase[1], phase[3], phase[5]
    half = max(1, int(round(phase[6] * period)))
    n_ok = n - int(phase[7])
    e_chain, e_half, count = 0.0, 0.0, 0
    j = float(last)
    first = -1.0
    follow = True  # along the back links while they step about one period; then on at the period
    while count < n_beats and j >= since and j > n - ring + 1:
        prev = back[int(j) % ring] if follow else -1
        if follow and prev >= 0 and abs(j - prev - period) <= 0.25 * period:
            nxt = float(prev)
        else:
            follow = False
            nxt = j - period
        if j + half < n_ok:  # the beat's window is complete
            e_chain += _around(low, j, n_ok, half)
            e_half += _around(low, 0.5 * (j + nxt), n_ok, half)
            count += 1
            if first < 0.0:
                first = j
        j = nxt
    if count == 0:
        return 0.0
    lo, hi = max(int(round(j)) + half + 1, since, n - ring + 1, 0), min(int(round(first)) + half + 1, n_ok)
    s_on, p_low, p_all = 0.0, 0.0, 0.0
    for k in range(lo, hi):
        s_on += low[k % ring]
        p_low += tot[k % ring, 0]
        p_all += tot[k % ring, 1]
    even = (2 * half + 1) * count * s_on / max(hi - lo, 1)
    d = (e_half - e_chain) / (e_half + e_chain + 2.0 * spread * even + floor * count)
    if phase[10] > phase[9]:
        share = 10.0 * math.log10(max(p_low, 1e-300) / max(p_all, 1e-300))
        d *= min(1.0, max(0.0, (share - phase[9]) / (phase[10] - phase[9])))
    return d


@njit(cache=True)
def offset_now(low: np.ndarray, loud: np.ndarray, tot: np.ndarray, cs: np.ndarray, back: np.ndarray, n: int, last: int,
               period: float, ints: np.ndarray, flt: np.ndarray, phase: np.ndarray) -> bool:
    """Whether the output beats are the chain's half-beats now: as the last check decided while the chain
    stays on its phase; once the chain has moved to the other phase, whether the evidence for the new
    chain's half-beats is above ``margin`` (the output stays where it was only on that evidence)."""
    if not _moved(last, period, flt[F_ANCHOR], ints[I_ANCHOR_OK]):
        return ints[I_OFFSET] == 1
    return evidence(low, loud, tot, cs, back, n, last, period, phase, max(ints[I_SINCE], 0)) > phase[2]


@njit(cache=True)
def phase_step(low: np.ndarray, loud: np.ndarray, tot: np.ndarray, cs: np.ndarray, back: np.ndarray, n: int,
               period: float, ints: np.ndarray, flt: np.ndarray, phase: np.ndarray, confirm: int) -> None:
    """One phase check after a tempo update at absolute frame n.

    The output is the chain, or its half-beats once the ``evidence`` for them was above ``margin`` for
    ``confirm`` checks in a row, and back the same way (the count restarts at each switch, so it cannot flap
    back before as much contrary evidence). When the chain itself has moved to the other phase, see
    ``offset_now``."""
    last = ints[I_LOCK] - 1 if phase[11] > 0.0 else chain_last(cs, n, period, phase[4])
    if last < 0:
        return
    margin = phase[2]
    off = offset_now(low, loud, tot, cs, back, n, last, period, ints, flt, phase)
    if off != (ints[I_OFFSET] == 1):
        ints[I_CONFIRM] = 0
    d = evidence(low, loud, tot, cs, back, n, last, period, phase, max(ints[I_SINCE], 0))
    flt[F_EVIDENCE] = d
    flt[F_ANCHOR] = float(last)
    ints[I_ANCHOR_OK] = 1
    other = -d if off else d
    if other > margin:
        ints[I_CONFIRM] += 1
    else:
        ints[I_CONFIRM] = 0
    if ints[I_CONFIRM] >= confirm:
        off = not off
        ints[I_CONFIRM] = 0
    ints[I_OFFSET] = 1 if off else 0


@njit(cache=True)
def comb_bank(odf: np.ndarray, n: int, m: int, thr: int, periods: np.ndarray, levels: np.ndarray) -> tuple:
    """(comb (states,), r0): the comb-filter bank over the autocorrelation of the adaptively thresholded onsets of
    the m frames before absolute frame n; r0 the lag-0 autocorrelation (<= 0: nothing rose above the mean)."""
    ring = odf.shape[0]
    x = np.empty(m)
    for i in range(m):
        x[i] = odf[(n - m + i) % ring]
    xt = np.empty(m)  # adaptive threshold: what rises above a moving mean
    for i in range(m):
        a, b = max(0, i - thr), min(m, i + thr + 1)
        s = 0.0
        for j in range(a, b):
            s += x[j]
        v = x[i] - s / (b - a)
        xt[i] = v if v > 0.0 else 0.0
    n_lev = levels.shape[0]
    lmax = min(int(levels[-1] * periods[-1]) + 5, m - 1)
    r = np.zeros(lmax + 1)
    for lag in range(lmax + 1):
        s = 0.0
        for i in range(m - lag):
            s += xt[i] * xt[i + lag]
        r[lag] = s / (m - lag)
    ns = periods.shape[0]
    comb = np.zeros(ns)
    if r[0] <= 0.0:
        return comb, r[0]
    for s_i in range(ns):
        p = periods[s_i]
        tot = 0.0
        for li in range(n_lev):
            a = levels[li]
            w = min(4, max(1, int(round(a))))
            part = 0.0
            for b in range(1 - w, w):
                q = min(a * p + b, lmax - 1e-9)
                i0 = int(math.floor(q))
                f = q - i0
                part += r[i0] * (1.0 - f) + r[i0 + 1] * f
            tot += part / (2 * w - 1)
        comb[s_i] = tot / n_lev
    return comb, r[0]


@njit(cache=True)
def grid_coherence(odf: np.ndarray, n: int, m: int, thr: int, anchor: int, step: float) -> float:
    """How much of the last m frames' onsets (above a moving mean, as ``comb_bank`` takes them) sit on the grid of
    ``step`` frames through absolute frame ``anchor``: the share within a quarter step of a grid point, rescaled so
    that 0 is what onsets at random give and 1 all on it (< 0: between the points)."""
    ring = odf.shape[0]
    on, tot = 0.0, 0.0
    for i in range(n - m, n):
        a, b = max(n - m, i - thr), min(n, i + thr + 1)
        s = 0.0
        for j in range(a, b):
            s += odf[j % ring]
        v = odf[i % ring] - s / (b - a)
        if v <= 0.0:
            continue
        ph = (i - anchor) / step
        ph -= math.floor(ph + 0.5)
        tot += v
        if abs(ph) <= 0.25:
            on += v
    return 2.0 * on / tot - 1.0 if tot > 0.0 else 0.0


@njit(cache=True)
def change_check(odf: np.ndarray, loud: np.ndarray, n: int, m: int, thr: int, periods: np.ndarray,
                 levels: np.ndarray, post: np.ndarray, logprior: np.ndarray, flt: np.ndarray, ints: np.ndarray,
                 fit_min: float, clarity_min: float, confirm: int, steady: float, cs: np.ndarray, span: float,
                 coherence_max: float) -> bool:
    """Whether the music changed song (a cut or a crossfade to another tempo): the comb of the last m frames
    has a clear pulse (clarity above ``clarity_min``) that the tracked period does not fit (its comb above the
    mean is under ``fit_min`` of the best's) at ``confirm`` checks in a row. Then the tempo starts afresh: the
    autocorrelation from m frames back only, the tempo states' message back to the prior (returns True).
    Silence and noise have no clear pulse, and a window with a break in it (a second whose low-band loudness is
    under ``steady`` of its loudest second's) is no evidence either: a break keeps the tempo."""
    if n - max(ints[I_SINCE], 0) < 2 * m:
        return False
    ring = odf.shape[0]
    lo_s, hi_s = 1e300, 0.0
    for blk in range(m // 60):
        s = 0.0
        for k in range(n - m + 60 * blk, n - m + 60 * (blk + 1)):
            s += loud[k % ring]
        lo_s, hi_s = min(lo_s, s), max(hi_s, s)
    if lo_s < steady * hi_s:
        ints[I_CHANGES] = 0
        return False
    comb, r0 = comb_bank(odf, n, m, thr, periods, levels)
    ns = periods.shape[0]
    cmean, cmax = 0.0, -1e300
    for j in range(ns):
        cmean += comb[j]
        cmax = max(cmax, comb[j])
    cmean /= ns
    if r0 <= 0.0 or cmax <= cmean:
        ints[I_CHANGES] = 0
        return False
    j = min(max(int(np.searchsorted(periods, flt[0])), 1), ns - 1)
    if periods[j] - flt[0] > flt[0] - periods[j - 1]:
        j -= 1
    fit = (comb[j] - cmean) / (cmax - cmean)
    clarity = (cmax - cmean) / r0
    flt[F_FIT] = fit
    flt[F_RECENT_CLARITY] = clarity
    if fit < fit_min and clarity > clarity_min and coherence_max < 1.0:  # still on the tracked sixteenths?
        last = chain_last(cs, n, flt[0], span)
        if last >= 0 and grid_coherence(odf, n, m, thr, last, 0.25 * flt[0]) >= coherence_max:
            fit = 1.0  # a syncopated passage of the same song (its onsets on the tracked grid), no change
    if fit < fit_min and clarity > clarity_min:
        ints[I_CHANGES] += 1
    else:
        ints[I_CHANGES] = 0
    if ints[I_CHANGES] < confirm:
        return False
    ints[I_CHANGES] = 0
    ints[I_SINCE] = n - m
    top = -1e300
    for j in range(ns):
        top = max(top, logprior[j])
    for j in range(ns):
        post[j] = logprior[j] - top
    return True


@njit(cache=True)
def tempo_update(odf: np.ndarray, n: int, n_acf: int, thr: int, periods: np.ndarray, levels: np.ndarray,
                 logprior: np.ndarray, post: np.ndarray, trans_sigma: float, jump: float, gain: float,
                 silence: float, flt: np.ndarray, since: int) -> bool:
    """One tempo step from the last n_acf onset frames before absolute frame n (ring ``odf``), none before
    absolute frame ``since`` (a song change).

    Updates ``post`` (the max-product message over the tempo states, log, best = 0), flt[0] (the period)
    and flt[2] (this update's pulse clarity); a silent last second changes nothing (returns False)."""
    ring = odf.shape[0]
    m = min(n_acf, n - max(since, 0))
    recent = 0.0  # no new evidence (the last second silent): no update
    w_recent = min(m, 60)
    for i in range(n - w_recent, n):
        recent += odf[i % ring]
    if recent / max(w_recent, 1) < silence:
        return False
    comb, r0 = comb_bank(odf, n, m, thr, periods, levels)
    if r0 <= 0.0:
        return False
    ns = periods.shape[0]
    cmean, cmax = 0.0, -1e300
    for s_i in range(ns):
        cmean += comb[s_i]
        cmax = max(cmax, comb[s_i])
    cmean /= ns
    band = int(3 * trans_sigma) + 1
    new = np.empty(ns)
    best, arg = -1e300, 0
    for j in range(ns):
        mx = -jump  # a jump from the best state (post's maximum is 0) at a fixed cost
        for d in range(-band, band + 1):
            i = j + d
            if 0 <= i < ns:
                v = post[i] - 0.5 * (d / trans_sigma) ** 2
                if v > mx:
                    mx = v
        new[j] = mx + gain * (comb[j] - cmean) / (cmax - cmean + 1e-12) + logprior[j]
        if new[j] > best:
            best, arg = new[j], j
    for j in range(ns):
        post[j] = new[j] - best
    # the period between the states: a parabola through the comb at the chosen state and its neighbours
    frac = 0.0
    if 0 < arg < ns - 1:
        c0, c1, c2 = comb[arg - 1], comb[arg], comb[arg + 1]
        den = c0 - 2.0 * c1 + c2
        if den < 0.0:
            frac = min(0.5, max(-0.5, 0.5 * (c0 - c2) / den))
    if frac >= 0.0 and arg < ns - 1:
        flt[0] = periods[arg] * (periods[arg + 1] / periods[arg]) ** frac
    elif frac < 0.0 and arg > 0:
        flt[0] = periods[arg] * (periods[arg - 1] / periods[arg]) ** (-frac)
    else:
        flt[0] = periods[arg]
    # pulse clarity: the comb at the chosen period above the comb's mean, relative to the lag-0 energy
    flt[2] = min(1.0, max(0.0, (comb[arg] - cmean) / r0))
    return True


@njit(cache=True)
def cs_step(k: int, o: float, tau: float, cs: np.ndarray, back: np.ndarray, first: int, alpha: float,
            tight: float) -> None:
    """The cumulative score at absolute frame k from onset o: CS[k] = (1 - alpha) o + alpha max_v W(k - v) CS[v]
    over v in [k - 2 tau, k - tau / 2], none before ``first``; W a log-Gaussian of (k - v) / tau."""
    ring = cs.shape[0]
    lo = max(k - int(round(2.0 * tau)), first, 0, k - ring + 1)
    hi = k - int(round(0.5 * tau))
    best, arg = 0.0, -1
    for v in range(lo, hi + 1):
        z = tight * math.log((k - v) / tau)
        sc = math.exp(-0.5 * z * z) * cs[v % ring]
        if sc > best:
            best, arg = sc, v
    cs[k % ring] = (1.0 - alpha) * o + alpha * best
    back[k % ring] = arg


@njit(cache=True)
def feed(mel: np.ndarray, mask: np.ndarray, low: np.ndarray, prev: np.ndarray, ints: np.ndarray, flt: np.ndarray,
          odf: np.ndarray, lodf: np.ndarray, loud: np.ndarray, tot: np.ndarray, cs: np.ndarray, back: np.ndarray,
          post: np.ndarray,
          periods: np.ndarray,
          levels: np.ndarray, logprior: np.ndarray, every: int, n_acf: int, thr: int, min_tempo: int, alpha: float,
          tight: float, trans_sigma: float, jump: float, gain: float, silence: float, conf_mem: float,
          phase: np.ndarray, confirm: int, change: np.ndarray, short_levels: np.ndarray,
          young_levels: np.ndarray) -> None:
    """Frame-by-frame update (so any split of the frames gives the same state bit for bit).

    ints: [frames fed, have previous frame, anchor taken, phase confirmations, output on half-beats];
    flt: [period, confidence, last raw confidence, anchor, phase evidence, last low-band loudness];
    phase: [low_exponent, phase_beats, phase_margin, loudness floor, last_span, phase_spread, phase_width,
    decay frames, decay_db, low-band share (dB) of no evidence, of full evidence, chain margin (0: the chain's
    last beat is the best score of the last span, no hysteresis)];
    change: [recent frames (0: no song-change check), fit_min, clarity_min, confirm, steady, coherence_max,
    young frames]; short_levels: the metrical levels combed on the recent music; young_levels: those of the tempo
    while fewer than the young frames are heard since the start or the last change.
    lodf holds each frame's low-band loudness onset, weighted by its decay once ``phase[7]`` frames later are in;
    tot each frame's low-band and all-band power."""
    ring = odf.shape[0]
    nb = mel.shape[1]
    n_mask = 0
    for b in range(nb):
        if mask[b]:
            n_mask += 1
    db_to_pow = math.log(10.0) / 10.0
    for i in range(mel.shape[0]):
        k = ints[0]
        o = 0.0
        p_low, p_all = 0.0, 0.0
        for b in range(nb):
            pw = math.exp(db_to_pow * mel[i, b])
            p_all += pw
            if low[b]:
                p_low += pw
        level = p_low ** phase[0]  # loudness (Stevens: power^0.3)
        lo_on = 0.0
        if ints[1] == 1:
            s = 0.0
            for b in range(nb):
                if mask[b]:
                    d = mel[i, b] - prev[b]
                    if d > 0.0:
                        s += d
            o = s / n_mask
            lo_on = max(0.0, level - flt[5])
        for b in range(nb):
            prev[b] = mel[i, b]
        flt[5] = level
        loud[k % ring] = level
        tot[k % ring, 0] = p_low
        tot[k % ring, 1] = p_all
        ints[1] = 1
        odf[k % ring] = o
        lodf[k % ring] = lo_on
        dly = int(phase[7])
        if dly > 0 and phase[8] > 0.0 and k >= dly:  # frame k - dly's onset, weighted by how fast it decays
            j = k - dly
            pk = 0.0  # its level's peak: the frame and the two after (the kick's sweep)
            for q in range(j, min(j + 2, k) + 1):
                pk = max(pk, loud[q % ring])
            drop = 10.0 / phase[0] * math.log10(max(pk, 1e-30) / max(loud[k % ring], 1e-30))
            lodf[j % ring] *= min(1.0, max(0.0, drop / phase[8]))
        cs_step(k, o, flt[0], cs, back, 0, alpha, tight)
        ints[0] = k + 1
        if phase[11] > 0.0:
            ints[I_LOCK] = 1 + chain_end(cs, k + 1, flt[0], phase[4], ints[I_LOCK] - 1, phase[11])
        if (k + 1) % every == 0 and k + 1 >= min_tempo:
            flt[2] = 0.0
            changed = change[0] > 0 and change_check(odf, loud, k + 1, int(change[0]), thr, periods, short_levels,
                                                     post, logprior, flt, ints, change[1], change[2], int(change[3]),
                                                     change[4], cs, phase[4], change[5])
            young = k + 1 - max(ints[I_SINCE], 0) < change[6]  # little heard since the start or a change
            heard = tempo_update(odf, k + 1, n_acf, thr, periods, young_levels if young else levels, logprior, post,
                                 trans_sigma, jump, gain, silence, flt, ints[I_SINCE])
            if changed:  # the new song's chain from its own onsets at its own tempo, the phase check afresh
                for v in range(ints[I_SINCE], k + 1):
                    cs_step(v, odf[v % ring], flt[0], cs, back, ints[I_SINCE], alpha, tight)
                ints[I_ANCHOR_OK] = 0
                ints[I_OFFSET] = 0
                ints[I_CONFIRM] = 0
                if phase[11] > 0.0:  # the new song's chain is followed from its own best score
                    ints[I_LOCK] = 1 + chain_last(cs, k + 1, flt[0], phase[4])
            flt[1] = conf_mem * flt[1] + (1.0 - conf_mem) * flt[2]
            if heard:
                phase_step(lodf, loud, tot, cs, back, k + 1, flt[0], ints, flt, phase, confirm)
