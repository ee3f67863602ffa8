"""Style families, the style setting, candidate masks, the transfer terms and the `auto` family decision."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from engine.choreography.choreographer import Choreographer
from engine.choreography.styles import (
    AUTO,
    AutoConfig,
    AutoFamily,
    calibrate_threshold,
    family_of,
    library_styles,
    octave_deviation,
    parse_style,
    percentile_of,
    style_mask,
)
from engine.config import RATES, EngineConfig
from engine.errors import ConfigError
from engine.models.style_heads import BALLROOM_GENRES, StyleHeads
from engine.music.style_features import N_FEATURES

GENRES = ["waltz", "waltz", "rumba", "house", "krump", None]
FAMS = [family_of(g) for g in GENRES]


def test_families_and_parsing() -> None:
    assert FAMS == ["ballroom", "ballroom", "ballroom", "street", "street", None]
    assert family_of(None, "aist++") == "street" and family_of("salsa", "dance-with-melody") == "ballroom"
    assert library_styles(GENRES, FAMS) == ["auto", "ballroom", "street", "house", "krump", "rumba", "waltz"]
    assert parse_style("AUTO", GENRES, FAMS).kind == AUTO
    assert parse_style("Street", GENRES, FAMS) == parse_style("street", GENRES, FAMS)
    assert parse_style("street", GENRES, FAMS).kind == "family"
    assert parse_style("waltz", GENRES, FAMS).label == "waltz"
    with pytest.raises(ConfigError, match="unknown style 'tango'.*auto, ballroom, street, house, krump, rumba, waltz"):
        parse_style("tango", GENRES, FAMS)


def test_masks() -> None:
    assert style_mask(parse_style("waltz", GENRES, FAMS), GENRES, FAMS).tolist() == [1, 1, 0, 0, 0, 0]
    assert style_mask(parse_style("street", GENRES, FAMS), GENRES, FAMS).tolist() == [0, 0, 0, 1, 1, 0]
    auto = parse_style("auto", GENRES, FAMS)
    assert style_mask(auto, GENRES, FAMS, "ballroom").tolist() == [1, 1, 1, 0, 0, 0]
    assert style_mask(auto, GENRES, FAMS).all()
    # a family the library lacks leaves every clip allowed rather than none
    assert style_mask(auto, ["waltz"], ["ballroom"], "street").all()


def test_octave_deviation_and_percentiles() -> None:
    dev = octave_deviation(120.0, np.array([120.0, 60.0, 240.0, 0.0, 90.0, 170.0]))
    assert np.allclose(dev[:4], 0.0)
    assert dev[4] == pytest.approx(np.log2(120 / 90))
    assert dev[5] == pytest.approx(np.log2(120 / 170) + 1)  # nearer 0.5x than 1x
    assert np.all(octave_deviation(0.0, np.array([100.0])) == 0)
    ref = np.sort(np.arange(100.0))
    assert percentile_of(-1.0, ref) == 0 and percentile_of(1000.0, ref) == 1
    assert percentile_of(49.5, ref) == pytest.approx(0.5)
    assert percentile_of(3.0, np.zeros(0)) == 0.5


def _ref(rng: np.random.Generator, n_perf: int = 6, per: int = 20) -> tuple[np.ndarray, np.ndarray]:
    centres = rng.normal(size=(n_perf, 8)) * 0.1
    ref = np.concatenate([c + 0.05 * rng.normal(size=(per, 8)) for c in centres])
    return ref, np.repeat(np.arange(n_perf), per)


def test_calibration_is_leave_one_performance_out() -> None:
    rng = np.random.default_rng(0)
    ref, perf = _ref(rng)
    thr = calibrate_threshold(ref, perf, 4, 0.8)
    # with itself in the reference every window would be at distance ~0 from its own performance
    own = calibrate_threshold(ref, np.zeros_like(perf), 4, 0.8)
    assert np.isinf(own) and thr > 0.05


def test_auto_decides_with_hysteresis() -> None:
    rng = np.random.default_rng(1)
    ref, perf = _ref(rng)
    auto = AutoFamily(ref, perf, np.full(ref.shape[0], 88.0), AutoConfig(k=4, quantile=0.8, tau_hops=3))
    near = ref[:30] + 0.01 * rng.normal(size=(30, 8))
    far = 3.0 + rng.normal(size=(30, 8))
    fams = [auto.decide(x) for x in near] + [auto.decide(x) for x in far] + [auto.decide(x) for x in near]
    assert set(fams[:30]) == {"ballroom"}
    assert fams[35:60] == ["street"] * 25
    assert fams[-1] == "ballroom"
    flips = sum(a != b for a, b in zip(fams, fams[1:], strict=False))
    assert flips == 2
    # one far window among near ones does not flip it (smoothing + hysteresis)
    auto = AutoFamily(ref, perf, np.full(ref.shape[0], 88.0), AutoConfig(k=4, quantile=0.8, tau_hops=3, hysteresis=0.4))
    seq = [auto.decide(x) for x in near[:10]] + [auto.decide(far[0])] + [auto.decide(x) for x in near[10:20]]
    assert set(seq) == {"ballroom"}
    # the tempo disagreement with the nearest songs pushes towards street
    auto.reset()
    assert auto.score(near[0], 88.0) < auto.score(near[0], 88.0 * 2 ** 0.5)
    # a triple meter (a waltz's bar of three) pulls towards ballroom by meter_weight per unit; 0 turns it off
    metered = AutoFamily(ref, perf, np.full(ref.shape[0], 88.0), AutoConfig(k=4, quantile=0.8, meter_weight=16.0))
    plain = AutoFamily(ref, perf, np.full(ref.shape[0], 88.0), AutoConfig(k=4, quantile=0.8, meter_weight=0.0))
    assert metered.score(far[0], 88.0, 0.1) == pytest.approx(plain.score(far[0], 88.0, 0.1) - 1.6)
    assert plain.score(far[0], 88.0, 0.1) == plain.score(far[0], 88.0, -0.1)


def _styled_index(tiny_index):
    """The tiny index with half its performances relabelled as a street genre (same motion)."""
    perf = tiny_index.clip_perf
    genre = ["house" if p % 2 else tiny_index.genre[c] for c, p in enumerate(perf)]
    return dataclasses.replace(tiny_index, genre=genre, family=[family_of(g) for g in genre])


def test_choreographer_style_mask_and_change(tiny_index, random_models) -> None:
    ix = _styled_index(tiny_index)
    street = np.array([f == "street" for f in ix.family])
    assert street.any() and (~street).any()
    rng = np.random.default_rng(0)
    mel = rng.normal(-40, 10, size=(RATES.window_mel, RATES.n_mels)).astype(np.float32)
    chor = Choreographer(ix, random_models, EngineConfig(k=8, style="street"))
    nodes = [chor.step(mel) for _ in range(4)]
    assert all(street[n.clip] for n in nodes)
    chor.set_style("ballroom")
    nxt = chor.step(mel)  # the very next node: the graph's older (street) segments are no longer candidates
    assert not street[nxt.clip] and chor.family == "ballroom"
    with pytest.raises(ConfigError, match="unknown style"):
        chor.set_style("tango-nuevo")
    assert chor.style_label == "ballroom"
    with pytest.raises(ConfigError, match="this library has: auto, ballroom, street"):
        Choreographer(ix, random_models, EngineConfig(k=8, style="bolero"))


def test_transfer_terms_change_selection_and_zero_turns_them_off(tiny_index, random_models) -> None:
    rng = np.random.default_rng(2)
    tempo = rng.choice([0.0, 100.0, 128.0], size=tiny_index.n_clips)
    ix = dataclasses.replace(tiny_index, tempo=tempo)
    mel = rng.normal(-40, 10, size=(RATES.window_mel, RATES.n_mels)).astype(np.float32)
    s_m, beat = random_models.music_style_and_beats(mel[None])
    base = Choreographer(ix, random_models, EngineConfig(k=8, lambda_tempo=0.0, lambda_energy=0.0))
    both = Choreographer(ix, random_models, EngineConfig(k=8, lambda_tempo=1.0, lambda_energy=0.5))
    c0 = base.selection_cost(mel, s_m[0], float(beat[0]), 128.0)
    c1 = both.selection_cost(mel, s_m[0], float(beat[0]), 128.0)
    extra = c1 - c0
    assert np.all(extra >= -1e-9) and extra.max() > 0
    tempo_only = Choreographer(ix, random_models, EngineConfig(k=8, lambda_tempo=1.0, lambda_energy=0.0))
    d = tempo_only.selection_cost(mel, s_m[0], float(beat[0]), 128.0) - c0
    assert np.allclose(d[tempo == 0], 0) and np.allclose(d[tempo == 128.0], 0)
    assert np.allclose(d[tempo == 100.0], np.log2(128 / 100))
    # tempo unknown (no tracked beats): no tempo term
    assert np.allclose(tempo_only.selection_cost(mel, s_m[0], float(beat[0]), 0.0), c0)


def _heads(s_m_dims: int, family_b: float, genre: str) -> StyleHeads:
    """Style heads that say ``family_b`` (> 0 street) and ``genre`` whatever the music (zero weights)."""
    d = s_m_dims + N_FEATURES
    gb = np.array([4.0 if g == genre else 0.0 for g in BALLROOM_GENRES])
    return StyleHeads(BALLROOM_GENRES, np.zeros(d), np.ones(d), np.zeros(d), family_b,
                      np.zeros((len(BALLROOM_GENRES), d)), gb)


def _latin_index(tiny_index):
    """The tiny index with its performances relabelled waltz, rumba and house by turn (same motion)."""
    perf = tiny_index.clip_perf
    genre = [("waltz", "rumba", "house")[p % 3] for p in perf]
    return dataclasses.replace(tiny_index, genre=genre, family=[family_of(g) for g in genre])


def test_style_heads_decide_the_family_and_the_ballroom_genre(tiny_index, random_models) -> None:
    ix = _latin_index(tiny_index)
    genre = np.array(ix.genre)
    rng = np.random.default_rng(3)
    mel = rng.normal(-40, 10, size=(RATES.window_mel, RATES.n_mels)).astype(np.float32)
    dims = ix.style.shape[1]
    for family_b, want in ((-5.0, "rumba"), (5.0, "house")):
        for style in ("auto", "ballroom") if want == "rumba" else ("auto",):
            chor = Choreographer(ix, random_models, EngineConfig(k=8, style=style), heads=_heads(dims, family_b,
                                                                                                "rumba"))
            nodes = [chor.step(mel) for _ in range(5)]
            assert {str(genre[n.clip]) for n in nodes} == {want}, (style, family_b)
            assert chor.genre_now == (want if want == "rumba" else None)
    # a genre the index lacks (tango) is never asked for: the head's best genre among those it has
    chor = Choreographer(ix, random_models, EngineConfig(k=8), heads=_heads(dims, -5.0, "tango"))
    assert chor.step(mel) is not None and chor.genre_now in ("waltz", "rumba")
    # style_heads=False: the S_m-distance decision, no genre
    off = Choreographer(ix, random_models, EngineConfig(k=8, style_heads=False), heads=_heads(dims, -5.0, "rumba"))
    off.step(mel)
    assert off.genre is None and off.genre_now is None and off.auto.heads is None
    # a failed step's restore puts the genre decision back
    chor = Choreographer(ix, random_models, EngineConfig(k=8), heads=_heads(dims, -5.0, "rumba"))
    snap = chor.snapshot()
    chor.step(mel)
    chor.restore(snap)
    assert chor.genre is not None and chor.genre.genre is None and chor.genre_now is None
