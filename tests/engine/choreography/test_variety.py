"""Variety within a song: the K candidates come from many performances, and a performance danced long costs more."""

import numpy as np

from engine.choreography.variety import RecentUse, select_top_k


def test_select_without_a_cap_is_the_k_cheapest() -> None:
    rng = np.random.default_rng(0)
    cost = rng.random(50)
    cost[[3, 7]] = np.inf
    perf = rng.integers(0, 5, 50)
    got = select_top_k(cost, 10, perf, 1.0)
    want = np.argsort(cost, kind="stable")[:10]
    assert got.tolist() == want.tolist()


def test_cap_takes_the_cheapest_of_each_performance_then_fills() -> None:
    # performance 0 holds the 8 cheapest clips; with a cap of a quarter of K = 8 it may give 2, the rest come
    # from the other performances, cheapest first
    cost = np.array([0.1 * i for i in range(8)] + [1.0 + 0.1 * i for i in range(8)])
    perf = np.array([0] * 8 + [1, 2, 3, 4, 5, 6, 7, 8])
    got = select_top_k(cost, 8, perf, 0.25)
    assert got.tolist() == [0, 1, 8, 9, 10, 11, 12, 13]
    assert np.all(np.diff(cost[got]) >= 0)
    # too few other performances: the cap's choice is filled up with the cheapest of the rest
    got = select_top_k(cost[:10], 8, perf[:10], 0.25)
    assert sorted(got.tolist()) == [0, 1, 2, 3, 4, 5, 8, 9]
    assert len(set(got.tolist())) == 8


def test_fewer_allowed_than_k_gives_all_allowed() -> None:
    cost = np.array([np.inf, 0.3, np.inf, 0.1])
    assert select_top_k(cost, 8, np.array([0, 0, 1, 1]), 0.125).tolist() == [3, 1]
    assert select_top_k(cost, 8, np.array([0, 0, 1, 1]), 1.0).tolist() == [3, 1]


def test_recent_share_grows_with_use_and_fades() -> None:
    use = RecentUse(3, tau_nodes=20.0)
    use.add(0)
    first = float(use.share(np.array([0]))[0])
    assert first < 0.25  # one second in: not overuse yet
    for _ in range(40):
        use.add(0)
    long = float(use.share(np.array([0]))[0])
    assert long > 0.6 and use.share(np.array([1]))[0] == 0.0
    for _ in range(40):
        use.add(1)
    assert float(use.share(np.array([0]))[0]) < 0.2 * long
    before = use.counts.copy()
    for _ in range(20):  # idle seconds: no node danced, the memory fades by one time constant
        use.tick()
    assert np.allclose(use.counts, before * np.exp(-1.0))
    use.reset()
    assert use.share(np.array([0, 1, 2])).tolist() == [0.0, 0.0, 0.0]
