"""Batched subsequence DTW with the slope constraint [0.5, 2] (the Dynamic Time-Warper W's kernel).

Step sizes (query step, source step) are (1, 1), (1, 2) and (2, 1), as librosa's
``step_sizes_sigma``; the cost of a step is the local cost of the cell it lands on (librosa's
default weights), ties go to the first step in that order, and the path may start and end at
any source frame. ``subsequence_dtw_batch`` runs all K candidates in one numba kernel and gives
the same cost and path end as ``librosa.sequence.dtw(C, subseq=True, step_sizes_sigma=STEPS)``.
"""

from __future__ import annotations

import numba
import numpy as np

# Serial on purpose: a parallel numba region left spinning worker threads that slowed the torch
# inference sharing the cores 5-10x; the serial kernel with reused scratch rows takes ~3 ms for K=512.
STEPS = np.array([[1, 1], [1, 2], [2, 1]], dtype=np.int64)


@numba.njit(cache=True, nogil=True)
def _one(q: np.ndarray, d: np.ndarray, pos: np.ndarray, acc: np.ndarray, step: np.ndarray) -> tuple[float, int, int]:
    """One alignment. acc: (3, M) scratch rows (n, n-1, n-2 cyclically); step: (N, M) int8 scratch."""
    n_q, n_d = q.shape[0], d.shape[0]
    inf = np.inf
    for m in range(n_d):
        acc[0, m] = abs(q[0] - d[m])
        acc[1, m] = inf
        acc[2, m] = inf
    for n in range(1, n_q):
        cur, p1, p2 = n % 3, (n - 1) % 3, (n - 2) % 3
        qn = q[n]
        acc[cur, 0] = inf
        for m in range(n_d):
            c = abs(qn - d[m])
            best = inf
            s = 0
            if m >= 1:
                best = acc[p1, m - 1]  # (1, 1)
                if m >= 2:
                    v = acc[p1, m - 2]  # (1, 2)
                    if v < best:
                        best, s = v, 1
                if n >= 2:
                    v = acc[p2, m - 1]  # (2, 1)
                    if v < best:
                        best, s = v, 2
            acc[cur, m] = best + c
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


@numba.njit(cache=True, nogil=True)
def _batch(q: np.ndarray, d: np.ndarray, cost: np.ndarray, start: np.ndarray, end: np.ndarray, pos: np.ndarray) -> None:
    acc = np.empty((3, d.shape[1]))
    step = np.zeros((q.shape[0], d.shape[1]), np.int8)
    for k in range(d.shape[0]):
        c, s, e = _one(q, d[k], pos[k], acc, step)
        cost[k] = c
        start[k] = s
        end[k] = e


def subsequence_dtw_batch(
    query: np.ndarray, sources: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Align one query against K sources with cost |query[n] - source[m]|.

    query: (N,) target tempo-density (e.g. 80 samples); sources: (K, M) with M >= N / 2 (e.g. 160).
    Returns (cost (K,), start (K,) int, end (K,) int, positions (K, N) float64): positions[k, n] is
    the source frame aligned to query frame n (fractional where a (2, 1) step skipped a row).
    """
    q = np.ascontiguousarray(query, dtype=np.float64)
    d = np.ascontiguousarray(sources, dtype=np.float64)
    if d.ndim != 2 or q.ndim != 1:
        raise ValueError("query must be (N,), sources (K, M)")
    k = d.shape[0]
    cost = np.empty(k)
    start = np.empty(k, np.int64)
    end = np.empty(k, np.int64)
    pos = np.empty((k, q.shape[0]))
    if k:
        _batch(q, d, cost, start, end, pos)
    return cost, start, end, pos
