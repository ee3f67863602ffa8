"""Model shapes, the Random Time-Warper, checkpoint dictionaries and the style cost."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from engine.config import RATES
from engine.errors import CheckpointError
from engine.models.bundle import ModelBundle
from engine.models.config import StyleConfig, TempoConfig
from engine.models.style import BeatHead, MotionStyle, MusicStyle, style_cost
from engine.models.tempo import MotionTempo, MotionTempoDecoder, MusicTempo
from engine.models.warper import beat_curve, random_time_map, random_time_warp, sample_frames
from engine.motion.skeleton import DWM_SKELETON

J = DWM_SKELETON.n_joints
SMALL_STYLE = StyleConfig(music_channels=(4, 4, 8, 8), motion_channels=(4, 8, 8, 8), gru_hidden=8, beat_hidden=8)
SMALL_TEMPO = TempoConfig(d_model=16, n_heads=2, conv_channels=16, hidden=32, content_dim=8)


def test_shapes_match_the_paper():
    torch.manual_seed(0)
    adj = torch.from_numpy(DWM_SKELETON.adjacency())
    s_m = MusicStyle(SMALL_STYLE)(torch.randn(2, 1, RATES.n_mels, RATES.window_mel))
    s_d = MotionStyle(SMALL_STYLE, adj)(torch.randn(2, 3, J, RATES.window_frames))
    assert s_m.shape == s_d.shape == (2, 32)
    assert BeatHead(SMALL_STYLE)(s_m).shape == (2,)
    dens, content = MotionTempo(SMALL_TEMPO, J)(torch.randn(2, 3, J, RATES.clip_frames), torch.rand(2, 160))
    assert dens.shape == (2, 160) and content.shape == (2, SMALL_TEMPO.content_dim)
    assert (dens >= 0).all()
    assert MotionTempoDecoder(SMALL_TEMPO, J)(dens, content).shape == (2, 3, J, 160)
    assert MusicTempo(SMALL_TEMPO)(torch.randn(2, RATES.n_mels, RATES.window_mel)).shape == (2, 80)


def test_style_cost_is_eq1():
    s_m = torch.tensor([[0.0, 0.0], [1.0, 0.0]])
    s_d = torch.tensor([[3.0, 4.0]])
    c = style_cost(s_m, s_d, torch.tensor([2.0, 5.0]), torch.tensor([4.0]), lambda_cs=1.0, lambda_b=0.5)
    assert torch.allclose(c, torch.tensor([[5.0 + 1.0], [np.hypot(2, 4) + 0.5]], dtype=torch.float32))


def _motion(n: int = 160, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(n)[:, None, None]
    x = np.sin(2 * np.pi * t / 17.0 + rng.uniform(0, 6, (1, J, 3))) + 0.01 * t
    return x, np.array([15, 33, 52, 70, 88, 105, 121, 140])


def test_random_time_warper_moves_beats_and_keeps_content():
    x, beats = _motion()
    rng = np.random.default_rng(3)
    warped, src, dst = random_time_warp(x, beats, rng)
    assert warped.shape == x.shape
    assert src.size > 0 and np.abs(dst - src).max() > 0.5  # some beats really moved
    # content: the warped motion at a moved beat's new time is the original pose at the old beat
    np.testing.assert_allclose(sample_frames(warped, dst), x[src.astype(int)], atol=0.15)
    # monotonic time map that keeps both ends
    t, _, _ = random_time_map(160, beats, np.random.default_rng(3))
    assert t[0] == 0 and t[-1] == 159 and np.all(np.diff(t) > 0)
    # the same seed gives the same warp; another seed another
    w2, _, _ = random_time_warp(x, beats, np.random.default_rng(3))
    np.testing.assert_array_equal(w2, warped)
    w3, _, _ = random_time_warp(x, beats, np.random.default_rng(4))
    assert not np.allclose(w3, warped)


def test_beat_curve_peaks_at_beats():
    c = beat_curve(np.array([10.0, 50.0]), 80)
    assert c.shape == (80,)
    assert set(np.argsort(c)[-2:]) == {10, 50}
    assert c[10] == pytest.approx(1.0, abs=1e-6)


def _bundle(seed: int = 0) -> ModelBundle:
    torch.manual_seed(seed)
    norm = {"mel_mean": torch.zeros(96), "mel_std": torch.ones(96), "motion_mean": torch.zeros(J, 3),
            "motion_std": torch.ones(J, 3)}
    return ModelBundle.build(SMALL_STYLE, SMALL_TEMPO, DWM_SKELETON, RATES, norm)


def test_checkpoint_round_trip_is_exact():
    b = _bundle()
    cks = b.to_checkpoints({"command": "test"})
    b2 = ModelBundle.from_checkpoints(cks["style"], cks["tempo"])
    mel = np.random.default_rng(0).normal(-30, 10, (3, 240, 96)).astype(np.float32)
    np.testing.assert_array_equal(b.music_density(mel), b2.music_density(mel))
    np.testing.assert_array_equal(b.music_style_and_beats(mel)[0], b2.music_style_and_beats(mel)[0])
    assert b2.meta == {"command": "test"}


def test_bad_checkpoints_are_refused():
    cks = _bundle().to_checkpoints({})
    with pytest.raises(CheckpointError, match="not a tempo checkpoint"):
        ModelBundle.from_checkpoints(cks["style"], cks["style"])
    old = dict(cks["style"], format_version=0)
    with pytest.raises(CheckpointError, match="format version"):
        ModelBundle.from_checkpoints(old, cks["tempo"])
    wrong_cfg = dict(cks["tempo"], config={**cks["tempo"]["config"], "hidden": 64})
    with pytest.raises(CheckpointError, match="does not match"):
        ModelBundle.from_checkpoints(cks["style"], wrong_cfg)
    other_skel = dict(cks["tempo"], skeleton={**cks["tempo"]["skeleton"], "name": "other"})
    with pytest.raises(CheckpointError, match="different skeletons"):
        ModelBundle.from_checkpoints(cks["style"], other_skel)


def test_models_refuse_a_library_of_another_skeleton():
    from engine.motion.skeleton import Skeleton

    b = _bundle()
    other = Skeleton("other", ("a", "b"), (-1, 0))
    with pytest.raises(CheckpointError, match="skeleton"):
        b.check_library(other, RATES, "lib.npz")
