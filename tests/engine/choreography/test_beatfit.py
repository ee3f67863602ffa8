"""The beat-fit node cost: a candidate's warped motion beats against the tracked beats (choreography.beatfit)."""

from __future__ import annotations

from typing import cast

import numpy as np
import pytest
from test_graph import FPS, PAPER, STYLE_DIM, StubModels, hand_index, node_beats, reference_costs, window

from engine.choreography.beatfit import frame_fit
from engine.choreography.choreographer import Choreographer, EngineConfig, Node
from engine.config import RATES
from engine.models.bundle import ModelBundle
from engine.music.beattrack import BeatCue

MEL_FPS = RATES.mel_fps


def cue(first_s: float, period_s: float, confidence: float = 1.0, start: float = 0.0) -> BeatCue:
    """A window's cue with beats every period_s from first_s (seconds into the window, window starting at mel
    frame ``start``)."""
    beats = start + (first_s + np.arange(0.0, RATES.window_seconds, period_s)) * MEL_FPS
    bumps = np.zeros(RATES.window_frames)
    idx = np.rint((beats - start) / MEL_FPS * FPS).astype(int)
    bumps[idx[idx < bumps.size]] = 1.0
    return BeatCue(beats=beats, bumps=bumps, confidence=confidence, period=period_s * MEL_FPS, start=start)


def test_a_beat_on_the_beat_costs_minus_one_on_the_off_beat_one_and_at_random_nothing() -> None:
    fit = frame_fit(cue(0.0, 0.5, start=3 * MEL_FPS), RATES)  # beats at 0, 0.5 s of the node's second
    assert fit is not None and fit.shape == (FPS,)
    assert fit[0] == pytest.approx(-1.0) and fit[10] == pytest.approx(-1.0)  # frames at 0 and 0.5 s
    assert fit[5] == pytest.approx(1.0) and fit[15] == pytest.approx(1.0)  # 0.25 and 0.75 s: the off-beat
    assert fit[2] == pytest.approx(-np.cos(2 * np.pi * 0.2))  # 0.1 s: a fifth of the period past the beat
    assert fit.mean() == pytest.approx(0.0, abs=1e-12)  # the 20 frames cover every phase evenly: a random beat, 0
    # double time (a motion beat on every half-beat: frames 0, 5, 10, 15) costs nothing, a beat on every beat -2
    assert fit[[0, 5, 10, 15]].sum() == pytest.approx(0.0, abs=1e-12) and fit[[0, 10]].sum() == pytest.approx(-2.0)
    half = frame_fit(cue(0.0, 0.5, confidence=0.5), RATES)
    assert half is not None
    np.testing.assert_allclose(half, 0.5 * fit)  # the tracker's confidence scales it


def test_the_first_beats_nearest_neighbour_may_lie_before_the_window() -> None:
    """A window whose first beat is at 0.45 s (period 0.5): the frame at 0 s is 0.05 s from the beat before it."""
    fit = frame_fit(cue(0.45, 0.5), RATES)
    assert fit is not None
    assert fit[0] == pytest.approx(-np.cos(2 * np.pi * 0.05 / 0.5))


def test_no_beats_or_no_confidence_is_no_term() -> None:
    empty = BeatCue(beats=np.zeros(0), bumps=np.zeros(RATES.window_frames), confidence=1.0, period=43.0)
    assert frame_fit(empty, RATES) is None
    assert frame_fit(cue(0.0, 0.5, confidence=0.0), RATES) is None


def beat_term(fit: np.ndarray, ix, seg, k: int, a: int) -> float:  # type: ignore[no-untyped-def]
    return float(fit[node_beats(ix, seg, k, a)].sum())


def test_the_chosen_node_is_the_argmin_of_the_documented_cost_with_the_beat_fit() -> None:
    """eq. (4)-(7) plus lambda_beat times the sum of frame_fit over the frames of the node that carry a warped
    source beat (the same frames action completeness reads), for every active candidate."""
    rng = np.random.default_rng(5)
    ix = hand_index(n_clips=6, seed=7)
    cfg = EngineConfig(k=5, lambda_s=0.3, lambda_beat=0.5, **PAPER)  # type: ignore[arg-type]
    chor = Choreographer(ix, cast(ModelBundle, StubModels()), cfg)
    prev: Node | None = None
    moved = 0
    for t in range(10):
        s_m = ix.style[rng.integers(0, 6)] + 0.5 * rng.normal(size=STYLE_DIM)
        c = cue(float(rng.random() * 0.5), 0.5, confidence=0.8, start=t * MEL_FPS)
        fit = frame_fit(c, RATES)
        assert fit is not None
        node = chor.step(window(s_m, rng.random(RATES.window_frames)), c)
        segs = list(chor.segments)
        base = reference_costs(ix, cfg, segs, t, s_m, prev)
        by = {s.t: s for s in segs}
        full = []
        for cost, st, a, clip in base:
            seg = by[st]
            k = int(np.flatnonzero(seg.clips == clip)[0])
            full.append((cost + 0.5 * beat_term(fit, ix, seg, k, a), st, a, clip))
        best = min(full)
        assert node.cost == pytest.approx(best[0], rel=1e-5, abs=1e-6)
        assert (node.segment_t, node.node_index, node.clip) == best[1:]
        moved += min(base)[1:] != best[1:]
        prev = node
    assert moved > 0  # the term changed some choice: the run tested it


@pytest.mark.parametrize("over", [{"variant": "no-retempo"}, {"variant": "random"}, {"variant": "motion-graph"},
                                  {"tempo_target": "tm"}, {}])
def test_the_term_is_off_where_it_does_not_apply(over: dict) -> None:
    """The unwarped, random and motion-graph variants, the paper's T_m-only target, and a step without the tracker's
    cue dance exactly as with the term at weight 0 (the same nodes at the same costs), though the weight is 4."""
    ix = hand_index(n_clips=6, seed=7)
    rng = np.random.default_rng(3)
    steps = [(ix.style[rng.integers(0, 6)] + 0.5 * rng.normal(size=STYLE_DIM), rng.random(RATES.window_frames),
              float(rng.random() * 0.5)) for _ in range(8)]

    def dance(weight: float) -> list[tuple[int, int, int, float]]:
        cfg = EngineConfig(k=5, lambda_beat=weight, **{**PAPER, **over})  # type: ignore[arg-type]
        chor = Choreographer(ix, cast(ModelBundle, StubModels()), cfg)
        out = []
        for t, (s_m, dens, first) in enumerate(steps):
            target = cue(first, 0.5, start=t * MEL_FPS) if over else None  # {}: no cue at all
            nd = chor.step(window(s_m, dens), target)
            out.append((nd.segment_t, nd.node_index, nd.clip, round(nd.cost, 9)))
        return out

    assert dance(4.0) == dance(0.0)


def test_the_weight_must_be_a_finite_number_at_least_zero() -> None:
    from engine.errors import ConfigError

    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="lambda_beat"):
            EngineConfig(lambda_beat=bad)
