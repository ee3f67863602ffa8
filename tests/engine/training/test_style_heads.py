"""The style heads: fit on songs of both families, their checkpoint (strict), and the decisions they drive."""

import numpy as np
import pytest

from engine.choreography.styles import GenreChoice
from engine.errors import CheckpointError
from engine.models.style_heads import HEADS_VERSION, StyleHeads
from engine.music.style_features import N_FEATURES
from engine.training.style_heads import STREET_LABEL, SongInputs, fit_style_heads, leave_one_out, replay

S = 4  # s_m dims of the synthetic songs


def song(label: str, centre: np.ndarray, rng: np.random.Generator, n: int = 30) -> SongInputs:
    return SongInputs(label, centre[:S] + 0.3 * rng.standard_normal((n, S)),
                      centre[S:] + 0.3 * rng.standard_normal((n, N_FEATURES)))


def synthetic_songs(seed: int = 0) -> dict[str, SongInputs]:
    """Street songs around one centre, waltzes and rumbas around two others (separable)."""
    rng = np.random.default_rng(seed)
    d = S + N_FEATURES
    centres = {lab: 2.0 * rng.standard_normal(d) for lab in (STREET_LABEL, "waltz", "rumba")}
    return {f"{lab}_{i}": song(lab, centres[lab], rng) for lab in centres for i in range(4)}


def test_fit_separates_the_families_and_the_genres() -> None:
    songs = synthetic_songs()
    heads = fit_style_heads(songs)
    assert heads.genres == ("waltz", "rumba")
    for name, s in songs.items():
        logit = heads.family_logit(s.s_m, s.feats)
        if s.label == STREET_LABEL:
            assert (logit > 0).mean() > 0.9, name
        else:
            assert (logit < 0).mean() > 0.9, name
            lp = heads.genre_log_proba(s.s_m, s.feats)
            assert np.allclose(np.exp(lp).sum(axis=1), 1.0)
            assert (np.array(heads.genres)[lp.argmax(axis=1)] == s.label).mean() > 0.9, name


def test_fit_is_deterministic_and_needs_both_families() -> None:
    songs = synthetic_songs()
    a, b = fit_style_heads(songs), fit_style_heads(songs)
    assert np.array_equal(a.family_w, b.family_w) and np.array_equal(a.genre_w, b.genre_w)
    with pytest.raises(ValueError, match="both families"):
        fit_style_heads({k: v for k, v in songs.items() if v.label != STREET_LABEL})


def test_leave_one_out_and_replay_decide_the_held_out_song() -> None:
    songs = synthetic_songs(1)
    loo = leave_one_out(songs, ["street_0", "waltz_0", "rumba_0"])
    assert "street_0" not in loo["street_0"].meta["songs"]  # type: ignore[index]
    fams, genres = replay(loo["street_0"], songs["street_0"])
    assert np.mean([f == "street" for f in fams]) > 0.9 and all(g is None for g in genres)
    fams, genres = replay(loo["rumba_0"], songs["rumba_0"])
    assert np.mean([g == "rumba" for g in genres]) > 0.9
    # a genre the index has no clips of is never chosen
    _, genres = replay(loo["rumba_0"], songs["rumba_0"], available=("waltz",))
    assert set(genres) <= {"waltz"}


def test_checkpoint_round_trip_and_strictness() -> None:
    heads = fit_style_heads(synthetic_songs())
    ck = heads.to_checkpoint()
    back = StyleHeads.from_checkpoint(ck)
    s = synthetic_songs()["waltz_0"]
    assert np.allclose(back.family_logit(s.s_m, s.feats), heads.family_logit(s.s_m, s.feats), atol=1e-4)
    assert back.genres == heads.genres
    with pytest.raises(CheckpointError, match="version"):
        StyleHeads.from_checkpoint({**ck, "version": HEADS_VERSION + 1})
    with pytest.raises(CheckpointError, match="features"):
        StyleHeads.from_checkpoint({**ck, "config": {**ck["config"], "features": ["band0"]}})
    with pytest.raises(CheckpointError, match="tensors"):
        StyleHeads.from_checkpoint({**ck, "tensors": {k: v for k, v in ck["tensors"].items() if k != "std"}})
    with pytest.raises(CheckpointError, match="not a style-heads"):
        StyleHeads.from_checkpoint({"format": "other"})


def test_genre_choice_holds_within_its_margin() -> None:
    heads = fit_style_heads(synthetic_songs())
    songs = synthetic_songs()
    choice = GenreChoice(heads, {"waltz", "rumba"}, tau_hops=4.0, margin=0.1)
    w, r = songs["waltz_0"], songs["rumba_0"]
    assert choice.decide(w.s_m[:1], w.feats[:1]) == "waltz"
    # one rumba window does not flip a smoothed waltz; a run of them does
    got = [choice.decide(r.s_m[i: i + 1], r.feats[i: i + 1]) for i in range(12)]
    assert got[0] == "waltz" and got[-1] == "rumba"
    st = choice.state()
    choice.reset()
    assert choice.genre is None
    choice.set_state(st)
    assert choice.genre == "rumba"


def test_heads_fit_on_the_numpy_models_name_the_same_s_m_as_on_the_torch_bundle() -> None:
    """What serving loads (numpy MusicModels) and what training loads (the torch bundle) give the heads one digest."""
    from engine.training.style_heads import _s_m_digest
    from stream.storage.model_io import load_models, load_music_models

    assert _s_m_digest(load_music_models()) == _s_m_digest(load_models()) != ""
    assert _s_m_digest(None) == ""
