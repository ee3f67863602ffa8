"""Offline choreography: a dance exactly as long as its music, for every variant, deterministic."""

from __future__ import annotations

import os

import numpy as np
import pytest
from conftest import dance_array

from engine.choreography.choreographer import VARIANTS, Choreographer, EngineConfig
from engine.choreography.dance import DanceResult, n_output_frames
from engine.config import RATES
from engine.errors import ConfigError
from engine.music.features import LogMel
from stream.storage.model_io import DEFAULT_MODELS, STYLE_FILE

FPS = RATES.motion_fps


def click_audio(seconds: float, bpm: float = 120.0, seed: int = 0) -> np.ndarray:
    sr = RATES.sample_rate
    rng = np.random.default_rng(seed)
    y = rng.normal(0, 0.01, int(round(sr * seconds))).astype(np.float32)
    for b in np.arange(0, seconds, 60.0 / bpm):
        i = int(b * sr)
        y[i: i + 800] += rng.normal(0, 0.5, len(y[i: i + 800])).astype(np.float32)
    return y


def dance(index, models, seconds: float, audio: np.ndarray | None = None, **cfg: object) -> DanceResult:
    y = click_audio(seconds) if audio is None else audio
    chor = Choreographer(index, models, EngineConfig(**{"k": 16, **cfg}))  # type: ignore[arg-type]
    return dance_array(chor, y)


def check(res: DanceResult, seconds: float, n_joints: int) -> None:
    n = n_output_frames(seconds, FPS)
    assert res.world.shape == (n, n_joints, 3)
    assert res.root.shape == (n, 3)
    assert res.fps == FPS
    assert len(res.nodes) == -(-n // FPS)
    assert np.isfinite(res.world).all() and np.isfinite(res.root).all()
    assert res.world.dtype == np.float32


def test_n_output_frames() -> None:
    assert n_output_frames(10.0, 20) == 200
    assert n_output_frames(12.37, 20) == 247
    assert n_output_frames(3.3, 20) == 66
    assert n_output_frames(0.001, 20) == 1


@pytest.mark.parametrize("seconds", [3.3, 10.0, 12.37, 0.05])
def test_output_lasts_as_long_as_the_music(tiny_index, random_models, seconds: float) -> None:
    """Shorter than a window (padded), whole seconds, and a fraction of a second at the end."""
    res = dance(tiny_index, random_models, seconds)
    check(res, seconds, tiny_index.n_joints)
    assert res.duration_s == pytest.approx(seconds, abs=1e-6)
    assert [n.t for n in res.nodes] == list(range(len(res.nodes)))


@pytest.mark.parametrize("seconds,padded", [(3.3, True), (0.05, True), (10.0, False), (12.37, False)])
def test_padded_means_shorter_than_a_window(tiny_index, random_models, seconds: float, padded: bool) -> None:
    """``padded`` says the music was shorter than one 4-s window and was padded (the 'pad and say so'
    fallback). The last windows of every song run past its end, so that alone must not count."""
    res = dance(tiny_index, random_models, seconds, variant="no-retempo", k=2)
    assert res.padded is padded


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_runs(tiny_index, random_models, variant: str) -> None:
    res = dance(tiny_index, random_models, 6.5, variant=variant)
    check(res, 6.5, tiny_index.n_joints)
    for n in res.nodes:
        assert 0 <= n.clip < tiny_index.n_clips
        assert n.segment_t + n.node_index == n.t
        if variant == "motion-graph":
            assert n.node_index == 0
        assert ((n.beats >= 0) & (n.beats < FPS)).all()
    # the motion is real motion, not a frozen pose
    assert np.linalg.norm(np.diff(res.world, axis=0), axis=2).mean() > 1e-3


def test_unknown_variant_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="unknown variant"):
        EngineConfig(variant="dynamic")
    with pytest.raises(ConfigError):
        EngineConfig(k=0)


@pytest.mark.parametrize("variant", ["choreograph", "random"])
def test_deterministic_under_seed(tiny_index, random_models, variant: str) -> None:
    a = dance(tiny_index, random_models, 5.0, variant=variant, seed=3)
    b = dance(tiny_index, random_models, 5.0, variant=variant, seed=3)
    np.testing.assert_array_equal(a.world, b.world)
    assert [n.clip for n in a.nodes] == [n.clip for n in b.nodes]
    if variant == "random":
        c = dance(tiny_index, random_models, 5.0, variant=variant, seed=4)
        assert [n.clip for n in a.nodes] != [n.clip for n in c.nodes]


def test_engine_reset_gives_the_same_dance(tiny_index, random_models) -> None:
    """A dance resets the engine: a second song on the same engine starts afresh."""
    chor = Choreographer(tiny_index, random_models, EngineConfig(k=8, variant="random", seed=5))
    y = click_audio(4.0)
    a = dance_array(chor, y)
    b = dance_array(chor, y)
    np.testing.assert_array_equal(a.world, b.world)


def test_k_larger_than_the_library_is_clamped(tiny_index, random_models) -> None:
    chor = Choreographer(tiny_index, random_models, EngineConfig(k=10 * tiny_index.n_clips))
    assert chor.k == tiny_index.n_clips
    res = dance_array(chor, click_audio(5.0))
    check(res, 5.0, tiny_index.n_joints)
    assert res.nodes[-1].candidates == 4 * tiny_index.n_clips


@pytest.mark.parametrize("variant", VARIANTS)
def test_silence_gives_a_finite_moving_dance(tiny_index, random_models, variant: str) -> None:
    silent = np.zeros(int(6.0 * RATES.sample_rate), np.float32)
    res = dance(tiny_index, random_models, 6.0, audio=silent, variant=variant)
    check(res, 6.0, tiny_index.n_joints)
    assert np.linalg.norm(np.diff(res.world, axis=0), axis=2).mean() > 1e-3  # keeps dancing


def test_nan_audio_gives_finite_output(tiny_index, random_models) -> None:
    y = click_audio(4.5)
    y[1000:5000] = np.nan
    res = dance(tiny_index, random_models, 4.5, audio=y)
    check(res, 4.5, tiny_index.n_joints)


def test_result_views(tiny_index, random_models) -> None:
    res = dance(tiny_index, random_models, 4.6)
    np.testing.assert_array_equal(res.boundaries, [20, 40, 60, 80])
    beats = res.motion_beats_s()
    assert beats.ndim == 1 and (beats >= 0).all() and (beats < 4.6).all() and (np.diff(beats) > 0).all()
    rows = res.node_table([f"clip{c}" for c in range(tiny_index.n_clips)], tiny_index.clip_start)
    assert [r["t"] for r in rows] == list(range(5))
    assert all(r["performance"] == f"clip{r['clip']}" for r in rows)


TRAINED = pytest.mark.skipif(
    not (os.environ.get("CHOREO_TEST_QUICK_TRAIN") == "1" or (DEFAULT_MODELS / STYLE_FILE).is_file()),
    reason="no embedded models in stream/assets/models (set CHOREO_TEST_QUICK_TRAIN=1 to train quick ones, ~1 min)")


@TRAINED
@pytest.mark.slow
def test_variants_with_trained_models(tiny_library, trained_models) -> None:
    """The trained models (embedded, or quick-trained): index the tiny library and run every variant."""
    from engine.choreography.clipindex import ClipIndex

    index = ClipIndex.build(tiny_library, trained_models)
    assert np.isfinite(index.style).all() and np.isfinite(index.density).all()
    for variant in VARIANTS:
        res = dance(index, trained_models, 8.25, variant=variant)
        check(res, 8.25, index.n_joints)


# ----------------------------------------------------------------------------- the tracked beats and the tempo target
def test_the_full_latency_stream_marks_the_offline_dance_s_beats_and_dances_it(tiny_index, random_models) -> None:
    """`choreograph dance` runs the same beat tracker the same way as the stream at full latency: the same
    beats (bit for bit) and, with the tracker's cue in every step, the same dance."""
    from engine.choreography.live import LiveDancer
    from engine.choreography.session import dance_live
    from engine.config import FULL_LATENCY_S

    y = click_audio(9.3, bpm=134.0)
    res = dance(tiny_index, random_models, 9.3, audio=y)
    world, nodes = dance_live(LiveDancer(Choreographer(tiny_index, random_models, EngineConfig(k=16)),
                                         FULL_LATENCY_S), y)
    streamed = np.concatenate([n.t + n.music_beats for n in nodes])
    assert np.array_equal(streamed, res.music_beats) and np.array_equal(world, res.world)
    assert res.music_beats.size == pytest.approx(9.3 * 134 / 60, abs=3)


def test_the_streamed_beats_at_latency_0_fall_on_the_clicks(tiny_index, random_models) -> None:
    """At latency 0 every second's beats are predicted before it is heard: after a few seconds they land on
    the clicks (within 50 ms), one per click."""
    from engine.choreography.live import LiveDancer
    from engine.choreography.session import dance_live

    bpm = 120.0
    y = click_audio(14.0, bpm=bpm)
    _, nodes = dance_live(LiveDancer(Choreographer(tiny_index, random_models, EngineConfig(k=8)), 0.0), y)
    beats = np.concatenate([n.t + n.music_beats for n in nodes])
    late = beats[(beats >= 5.75) & (beats < 13.75)]  # clicks 6.0, 6.5, ..., 13.5 s
    clicks = np.arange(0.0, 14.0, 60.0 / bpm)
    assert late.size == 16
    assert np.abs(late[:, None] - clicks[None, :]).min(axis=1).max() < 0.05


def test_tm_alone_is_the_paper_s_target(tiny_index, random_models) -> None:
    """tempo_target="tm" ignores the tracker: the same dance as steps that get no cue at all, and the
    fused target (the default) differs on music the tracker is sure of."""
    from engine.music.streaming import MelWindows

    y = click_audio(8.0, bpm=100.0)
    mel = LogMel(RATES).offline(y)
    tm = dance(tiny_index, random_models, 8.0, audio=y, tempo_target="tm")
    chor = Choreographer(tiny_index, random_models, EngineConfig(k=16))
    wins = MelWindows(RATES)
    wins.extend(mel)
    wins.close()
    plain = np.concatenate([chor.step(wins.window(t)).world for t in range(len(tm.nodes))])[: tm.world.shape[0]]
    assert np.array_equal(tm.world, plain.astype(np.float32))
    fused = dance(tiny_index, random_models, 8.0, audio=y)
    assert not np.array_equal(fused.world, tm.world)
    assert np.array_equal(fused.music_beats, tm.music_beats)  # the beats do not depend on the target


def test_a_stream_has_a_node_for_its_last_frame_at_every_pose_rate():
    """Each pose rate rounds the duration on its own (6.01 s: 120 frames at 20 fps, 361 at 60, the last in
    second 6): the stream makes a node for every frame at every rate, and not one more than the longest needs."""
    from engine.choreography.dance import frame_node
    from engine.choreography.live import nodes_in
    from engine.wire import POSE_FPS

    for ms in range(1, 20_000, 3):
        d = ms / 1000.0
        last = [frame_node(n_output_frames(d, fps) - 1, fps) for fps in (FPS, *POSE_FPS)]
        assert nodes_in(d) == max(last) + 1, d
    assert nodes_in(6.01) == 7 and nodes_in(6.0) == 6 and nodes_in(0.001) == 1
