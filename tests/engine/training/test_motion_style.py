"""Training S_d on its own: only S_d moves, the genre term falls, runs repeat under a seed, bad settings refused."""

from __future__ import annotations

import copy

import pytest
import torch
from conftest import random_bundle

from engine.training.data import Split
from engine.training.motion_style import MotionStyleTuneConfig, tune_motion_style

SHORT = MotionStyleTuneConfig(steps=30, lr=2e-3, genre_batch=12, pair_batch=6, log_every=10, threads=1)


def _state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _split(lib) -> Split:
    return Split(tuple(lib.names), ())


def test_only_s_d_changes_and_the_genre_term_falls(tiny_library):
    b = random_bundle(tiny_library)
    before = {k: _state(m) for k, m in b.modules().items()}
    history = tune_motion_style(b, tiny_library, _split(tiny_library), SHORT)
    after = {k: _state(m) for k, m in b.modules().items()}
    for k in before:
        same = all(torch.equal(before[k][p], after[k][p]) for p in before[k])
        assert same == (k != "motion_style"), k
    assert [h["step"] for h in history] == [10, 20, 30]
    assert history[-1]["genre"] < history[0]["genre"], history
    assert all(p.requires_grad for p in b.music_style.parameters())  # frozen for the run only
    assert not b.motion_style.training  # left in eval mode, ready for inference


def test_the_same_seed_gives_the_same_s_d(tiny_library):
    a = random_bundle(tiny_library)
    b = copy.deepcopy(a)
    tune_motion_style(a, tiny_library, _split(tiny_library), SHORT)
    tune_motion_style(b, tiny_library, _split(tiny_library), SHORT)
    sa, sb = _state(a.motion_style), _state(b.motion_style)
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_a_split_with_no_performance_of_the_library_is_refused(tiny_library):
    with pytest.raises(ValueError, match="none of the split"):
        tune_motion_style(random_bundle(tiny_library), tiny_library, Split(("nobody",), ()), SHORT)


@pytest.mark.parametrize("bad", [{"steps": 0}, {"lr": 0.0}, {"genre_weight": -1.0}, {"genre_batch": 1}])
def test_bad_settings_are_refused(bad):
    with pytest.raises(ValueError, match="motion style tuning"):
        MotionStyleTuneConfig(**bad)
