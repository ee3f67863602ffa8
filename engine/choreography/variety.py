"""Variety within a song: candidates drawn from many performances, and a cost for dancing one performance too long."""

from __future__ import annotations

import numpy as np


def select_top_k(cost: np.ndarray, k: int, perf: np.ndarray, cap_share: float = 1.0) -> np.ndarray:
    """The k clips of least ``cost`` (C,) (inf: not allowed), cheapest first, with at most ceil(cap_share * k)
    from one performance (``perf`` (C,), each clip's performance) while other performances have allowed clips;
    when the capped choice has fewer than k, the cheapest of the rest fill up. Fewer than k allowed: all of them."""
    n_allowed = int(np.isfinite(cost).sum())
    k = min(k, n_allowed)
    cap = max(1, int(np.ceil(cap_share * k)))
    if cap >= k:
        clips = np.argpartition(cost, k - 1)[:k] if k < n_allowed else np.flatnonzero(np.isfinite(cost))
        return clips[np.argsort(cost[clips], kind="stable")]
    order = np.argsort(cost, kind="stable")[:n_allowed]  # the allowed clips, cheapest first
    p = perf[order]
    by_perf = np.argsort(p, kind="stable")  # grouped by performance, cheapest first within each
    ps = p[by_perf]
    starts = np.flatnonzero(np.r_[True, ps[1:] != ps[:-1]])
    rank = np.empty(order.shape[0], np.int64)
    rank[by_perf] = np.arange(ps.shape[0]) - np.repeat(starts, np.diff(np.r_[starts, ps.shape[0]]))
    first = rank < cap
    return order[first][:k] if first.sum() >= k else np.concatenate([order[first], order[~first]])[:k]


class RecentUse:
    """How much of the recent dance each performance made: node counts decaying with time constant ``tau_nodes``.

    ``share(p)`` = count_p / (total + tau_nodes / 4): the pseudo-count keeps the first seconds of a song (one
    performance danced so far) from reading as overuse. Not thread-safe."""

    def __init__(self, n_performances: int, tau_nodes: float) -> None:
        self.counts = np.zeros(n_performances)
        self.decay = float(np.exp(-1.0 / tau_nodes))
        self.prior = 0.25 * tau_nodes

    def reset(self) -> None:
        self.counts[:] = 0.0

    def add(self, perf: int) -> None:
        """One more node danced from performance ``perf``."""
        self.tick()
        self.counts[perf] += 1.0

    def tick(self) -> None:
        """One more second gone without a dance node (an idle second): the memory fades as time passes, so the
        next song does not start with the last one's shares."""
        self.counts *= self.decay

    def share(self, perf: np.ndarray) -> np.ndarray:
        """(n,) the recent share of performances ``perf`` (n,)."""
        return self.counts[perf] / (self.counts.sum() + self.prior)
