"""The listener: music, speech and a quiet room told apart causally, at any gain and on any feeding; bad input gives a
decision and no crash; a short break stays the song; its checkpoint loads strictly."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from engine.config import RATES
from engine.errors import CheckpointError
from engine.evaluation.soundscape import QUIET_KINDS, Part, at_db, build_mix, quiet_sound, staccato
from engine.models.listen import CLASSES, MUSIC, QUIET, SPEECH, ListenerModel
from engine.music.features import LogMel
from engine.music.listen_features import FEATURE_NAMES, ListenFeatures
from engine.music.listener import ONSET, ListenConfig, Listener, transitions
from engine.training.listen import ListenTrainConfig, build_bank, fit_listener

SR = RATES.sample_rate
SONG = "Kevin_MacLeod_-_Vibe_Ace.hq.ogg"
SUNG = "Joshua_Morin_-_On_the_run.ogg"


@pytest.fixture(scope="module")
def model() -> ListenerModel:
    from stream.storage.model_io import load_listener

    return load_listener()


def _audio(path: Path, start_s: float, seconds: float) -> np.ndarray:
    from stream.storage.audio_io import load_audio

    y = load_audio(path, SR)
    return y[int(start_s * SR): int((start_s + seconds) * SR)]


@pytest.fixture(scope="module")
def song(music_dir: Path) -> np.ndarray:
    return _audio(music_dir / SONG, 30.0, 24.0)


@pytest.fixture(scope="module")
def speech(shared_data: Path) -> np.ndarray:
    files = sorted((shared_data / "speech").glob("*.ogg"))
    if not files:
        pytest.skip("no speech in ../shared/data/speech")
    return _audio(files[0], 0.0, 14.0)


def seconds_heard(model: ListenerModel, audio: np.ndarray, ahead_s: float = 3.0, chunks: int = 0,
                  seed: int = 0) -> list[str]:
    """The listener's decision for every whole second t of ``audio``, asked as a stream asks it: once the audio up
    to t + 1 + ``ahead_s`` is heard (3 s: about what the full-latency stream has heard). The mel frames are fed in
    one piece per second (``chunks`` 0) or at that many random cuts."""
    mel = LogMel(RATES).offline(np.asarray(audio, np.float32))
    fps = RATES.mel_fps
    cuts = set(np.random.default_rng(seed).choice(np.arange(1, mel.shape[0]), chunks - 1, replace=False).tolist()) \
        if chunks else set()
    lis = Listener(model)
    out = []
    for t in range(int(audio.shape[0] // SR)):
        upto = min(mel.shape[0], int((t + 1 + ahead_s) * fps))
        stops = sorted(c for c in cuts if lis.n_mel < c < upto) + [upto]
        for c in stops:
            if c > lis.n_mel:
                lis.feed(mel[lis.n_mel: c])
        out.append(lis.span(float(t), float(t + 1)).state)
    return out


def test_feeding_does_not_change_the_features(song: np.ndarray) -> None:
    mel = LogMel(RATES).offline(song[: 12 * SR])
    whole = ListenFeatures(RATES).feed(mel)
    f = ListenFeatures(RATES)
    cuts = np.sort(np.random.default_rng(3).choice(np.arange(1, mel.shape[0]), 40, replace=False))
    parts = np.concatenate([f.feed(p) for p in np.split(mel, cuts)])
    assert parts.shape == whole.shape == (mel.shape[0] // 6, len(FEATURE_NAMES))
    np.testing.assert_array_equal(np.isnan(parts), np.isnan(whole))
    np.testing.assert_allclose(np.nan_to_num(parts), np.nan_to_num(whole), rtol=0, atol=1e-9)


def test_replayed_log_probabilities_give_the_same_hearing(model: ListenerModel, song: np.ndarray,
                                                          speech: np.ndarray) -> None:
    """bench/calibrate_listener.py replays stored classifier frames through ``filter``: the same spans as ``feed``."""
    mel = LogMel(RATES).offline(np.concatenate([song[: 6 * SR], speech[: 6 * SR]]))
    fed, replayed = Listener(model), Listener(model)
    lp = model.log_proba(ListenFeatures(RATES).feed(mel))
    per_s = int(round(fed.fps))
    for t in range(12):
        fed.feed(mel[t * RATES.mel_fps: (t + 1) * RATES.mel_fps])
        replayed.filter(lp[t * per_s: (t + 1) * per_s])
        assert fed.n == replayed.n and fed.span(max(t - 3.0, 0.0), t + 1.0) == replayed.span(max(t - 3.0, 0.0), t + 1.0)
    assert {fed.span(float(t), t + 1.0).state for t in range(12)} >= {CLASSES[MUSIC], CLASSES[SPEECH]}


def test_a_mix_of_song_room_and_speech(model: ListenerModel, song: np.ndarray, speech: np.ndarray) -> None:
    rng = np.random.default_rng(0)
    mix = build_mix([Part(at_db(song[: 14 * SR], -16.0), "music"), Part(quiet_sound("room", 8.0, rng, -60.0), "quiet"),
                     Part(at_db(speech, -22.0), "speech"), Part(at_db(song[14 * SR:], -12.0), "music")],
                    floor=quiet_sound("room", 5.0, rng, -62.0))
    heard = np.array(seconds_heard(model, mix.audio))
    truth = mix.label_at(np.arange(heard.size) + 0.5)
    # each part after its first 2 s (a change of sound takes time to show in features that look back)
    settled = np.zeros(heard.size, bool)
    for a, b in mix.bounds:
        settled[int(np.ceil(a)) + 2: int(b)] = True
    music = heard == CLASSES[MUSIC]
    for cls, least in ((MUSIC, 0.9), (QUIET, 0.9), (SPEECH, 0.8)):
        sel = settled & (truth == cls)
        assert sel.sum() >= 4
        if cls == MUSIC:
            assert music[sel].mean() >= least, (cls, heard.tolist())
        else:
            assert (~music[sel]).mean() >= 0.95, (cls, heard.tolist())  # never a dance to it
            assert (heard[sel] == CLASSES[cls]).mean() >= least, (cls, heard.tolist())


def test_singing_is_music(model: ListenerModel, music_dir: Path) -> None:
    y = _audio(music_dir / SUNG, 40.0, 30.0)
    heard = seconds_heard(model, at_db(y, -18.0))[4:]
    assert np.mean([h == CLASSES[MUSIC] for h in heard]) >= 0.9, heard


def test_gain_and_feeding_change_no_decision(model: ListenerModel, song: np.ndarray, speech: np.ndarray) -> None:
    rng = np.random.default_rng(1)
    y = np.concatenate([quiet_sound("hvac", 6.0, rng, -55.0), at_db(song[: 10 * SR], -20.0),
                        at_db(speech[: 8 * SR], -26.0)])
    ref = seconds_heard(model, y)
    for gain_db in (-24.0, 12.0):
        loud = np.clip(y * 10 ** (gain_db / 20), -1.0, 1.0)
        assert np.mean([a == b for a, b in zip(ref, seconds_heard(model, loud), strict=True)]) >= 0.9
    assert seconds_heard(model, y, chunks=17, seed=2) == ref


@pytest.mark.parametrize("kind", QUIET_KINDS)
def test_room_sounds_at_any_level_do_not_dance(model: ListenerModel, kind: str, speech: np.ndarray) -> None:
    rng = np.random.default_rng(QUIET_KINDS.index(kind))
    for db in (-70.0, -45.0, -20.0):
        heard = seconds_heard(model, quiet_sound(kind, 16.0, rng, db, speech if kind == "babble" else None))[2:]
        assert np.mean([h != CLASSES[MUSIC] for h in heard]) >= 0.9, (kind, db, heard)


def test_a_short_break_is_still_the_song(model: ListenerModel, song: np.ndarray) -> None:
    rng = np.random.default_rng(4)
    y = np.concatenate([at_db(song[: 12 * SR], -16.0), quiet_sound("room", 1.5, rng, -65.0),
                        at_db(song[12 * SR: 22 * SR], -16.0)])
    heard = seconds_heard(model, y)
    assert heard[12] == heard[13] == CLASSES[MUSIC], heard


def test_the_onset_state_enters_music_as_before_and_leaves_it_cheaply() -> None:
    a3 = transitions(ListenConfig(music_settle_s=0.0))
    a4 = transitions(ListenConfig(music_settle_s=1.0), fps=10.0)
    assert a3.shape == (3, 3) and a4.shape == (4, 4)
    np.testing.assert_allclose(a4.sum(axis=1), 1.0)
    cfg = ListenConfig()
    # from quiet, music is entered through the onset state only, at the music_on_cost; from speech as before
    assert a4[QUIET, MUSIC] == 0 and a4[SPEECH, ONSET] == 0 and a4[MUSIC, ONSET] == 0
    np.testing.assert_allclose(np.log(a4[QUIET, QUIET] / a4[QUIET, ONSET]), cfg.music_on_cost)
    np.testing.assert_allclose(np.log(a4[SPEECH, SPEECH] / a4[SPEECH, MUSIC]), cfg.music_on_cost)
    # the onset state leaves for speech or quiet at that cost too, settled music only at the music_off_cost
    np.testing.assert_allclose(np.log(a4[ONSET, ONSET] / a4[ONSET, SPEECH]), cfg.music_on_cost)
    np.testing.assert_allclose(np.log(a4[MUSIC, MUSIC] / a4[MUSIC, SPEECH]), cfg.music_off_cost)
    # and settles with probability 1 - exp(-1 / (fps * music_settle_s)) per frame, before the normalisation
    np.testing.assert_allclose(a4[ONSET, MUSIC] / a4[ONSET, ONSET], -np.expm1(-0.1))
    np.testing.assert_allclose(a3, transitions(dataclasses.replace(cfg, music_settle_s=0.0)))


@pytest.mark.parametrize("settle", [0.0, 1.0])
def test_the_onset_state_is_heard_as_music(model: ListenerModel, song: np.ndarray, settle: float) -> None:
    cfg = ListenConfig(music_settle_s=settle)
    mel = LogMel(RATES).offline(np.concatenate([np.zeros(2 * SR, np.float32), at_db(song[: 6 * SR], -16.0)]))
    lis = Listener(model, RATES, cfg)
    lis.feed(mel)
    h = lis.hearing
    assert h.state == CLASSES[MUSIC] and 0.5 < h.confidence <= 1.0 and h.music == pytest.approx(h.confidence)
    assert lis.span(4.0, 6.0).is_music


def test_speech_after_a_quiet_room_rarely_dances_at_latency_0(model: ListenerModel, shared_data: Path) -> None:
    """A streamer starts talking after a quiet moment: the first half second of a new sound reads as music about as
    often as speech, and a music state as sticky as a song needs held on to it for a second. Asked as the stream
    at latency 0 asks (a second is decided before its audio is heard), 9 of these 24 starts danced a second
    without the onset state (``music_settle_s`` 0) and 2 with it, both over a mains hum, where the voice rose over
    two frames and the content windows did not restart (letting such a rise restart them, with a listener trained
    on it, gave none, but cost a song's idle windows: README "Music, speech and quiet")."""
    from stream.storage.audio_io import load_audio

    files = sorted((shared_data / "speech").glob("*.ogg"))
    if not files:
        pytest.skip("no speech in ../shared/data/speech")
    speech = load_audio(files[0], SR)
    danced = []
    for seed in range(24):
        rng = np.random.default_rng(seed)
        start = int(rng.integers(0, speech.shape[0] - 12 * SR))
        db = float(rng.uniform(-34, -14))
        kind = str(rng.choice(["room", "hum", "hvac", "pink", "silence"]))
        talk = at_db(speech[start: start + 10 * SR], db) + quiet_sound("room", 10.0, rng, -60.0)
        heard = seconds_heard(model, np.concatenate([quiet_sound(kind, 8.0, rng, -60.0), talk]), ahead_s=-1.0)
        if CLASSES[MUSIC] in heard:
            danced.append(seed)
    assert len(danced) <= 2, danced


def test_bad_input_gives_a_decision(model: ListenerModel) -> None:
    rng = np.random.default_rng(5)
    t = np.arange(8 * SR) / SR
    cases = {
        "clipped": np.clip(3.0 * np.sign(np.sin(2 * np.pi * 110 * t)), -1, 1),
        "dc": 0.6 + 0.01 * rng.standard_normal(t.size),
        "tone": 0.3 * np.sin(2 * np.pi * 440 * t),
        "clicks": np.where(rng.uniform(size=t.size) < 2e-4, 1.0, 0.0),
        "zeros": np.zeros(t.size),
        "full scale noise": np.clip(rng.standard_normal(t.size), -1, 1),
    }
    for name, y in cases.items():
        heard = seconds_heard(model, y.astype(np.float32))
        assert len(heard) == 8 and all(h in CLASSES for h in heard), name
    lis = Listener(model)
    lis.feed(np.full((120, RATES.n_mels), np.nan))  # NaN mel frames are treated as silence, never a crash
    lis.feed(np.full((120, RATES.n_mels), np.inf))
    h = lis.span(0.0, 4.0)
    assert h.state in CLASSES and np.isfinite(h.confidence)


def test_checkpoint_round_trip_and_strict_load(model: ListenerModel) -> None:
    x = np.random.default_rng(6).normal(size=(50, len(FEATURE_NAMES)))
    ck = model.to_checkpoint()
    again = ListenerModel.from_checkpoint(ck, "round trip")
    np.testing.assert_allclose(again.log_proba(x), model.log_proba(x), atol=1e-5)
    with pytest.raises(CheckpointError, match="version.*retrain"):
        ListenerModel.from_checkpoint({**ck, "version": ck["version"] - 1}, "old")
    with pytest.raises(CheckpointError):
        ListenerModel.from_checkpoint({**ck, "tensors": {**ck["tensors"], "extra": ck["tensors"]["0.bias"]}}, "x")
    with pytest.raises(CheckpointError):
        ListenerModel.from_checkpoint({**ck, "config": {**ck["config"], "features": ["excess"]}}, "features")
    other = {**ck["config"]["feature_config"], "steady_run": 12}  # features computed with other settings
    with pytest.raises(CheckpointError, match="steady_run"):
        ListenerModel.from_checkpoint({**ck, "config": {**ck["config"], "feature_config": other}}, "settings")


@pytest.mark.parametrize("hidden", [0, 4])
def test_training_separates_the_classes(song: np.ndarray, speech: np.ndarray, hidden: int) -> None:
    cfg = ListenTrainConfig(music_segments=1, music_segment_s=10.0, speech_variants=3, speech_seconds=8.0,
                            quiet_seconds=5.0, quiet_levels=(-55.0,), steps=50, hidden=hidden,
                            heads=(("excess", "full"), ("excess", "full", "gap1", "flux", "pulse2", "hold")))
    bank = build_bank({"song": song}, {"voice": speech}, cfg)
    x, y = bank.arrays()
    assert set(y.tolist()) == {MUSIC, SPEECH, QUIET}
    m = fit_listener(x, y, cfg)
    assert len(m.heads) == 2 and m.meta["frames"] == x.shape[0]
    assert all(h.hidden == hidden for h in m.heads)
    xo, yo = bank.arrays(leave_out=["song"])
    assert MUSIC not in set(yo.tolist())  # leaving a group out leaves every stream built from it out
    acc = np.mean(np.argmax(m.log_proba(x), axis=1) == y)
    assert acc > 0.6


def _click_track(seconds: float, bpm: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(audio: a held tone with a noise burst on every beat, the beats' sample indices)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * SR)) / SR
    y = 0.1 * np.sin(2 * np.pi * 220.0 * t)
    beats = (np.arange(0.5, seconds - 0.5, 60.0 / bpm) * SR).astype(np.int64)
    for b in beats:
        y[b: b + 600] += rng.normal(0.0, 0.5, 600)
    return y.astype(np.float32), beats


def test_staccato_gates_music_between_its_beats() -> None:
    """soundscape.staccato: the music falls 20-40 dB while the gate is closed, and the gate opens on the music's
    beat grid (on a beat, or on a half beat for eighths: librosa's tracker may take every other beat), so the
    gaps are on the beat; music without beats (here silence) comes back as it was; seeded."""
    y, beats = _click_track(12.0, 120.0)
    z = staccato(y, np.random.default_rng(1))
    assert z.shape == y.shape and z.dtype == np.float32
    np.testing.assert_array_equal(z, staccato(y, np.random.default_rng(1)))
    hop = SR // 100  # 10-ms frames
    n = y.shape[0] // hop
    gain = np.abs(z[: n * hop].astype(np.float64)).reshape(n, hop).max(axis=1) \
        / np.abs(y[: n * hop].astype(np.float64)).reshape(n, hop).max(axis=1)
    inner = slice(int(beats[2]) // hop, int(beats[-2]) // hop)
    assert 20 * np.log10(gain[inner].max() / np.sort(gain[inner])[: (inner.stop - inner.start) // 4].mean()) > 18
    opens = np.flatnonzero((gain[1:] >= 0.5) & (gain[:-1] < 0.5)) + 1  # frames where the gate opens
    opens = opens[(opens > inner.start) & (opens < inner.stop)]
    assert opens.size >= 6
    half = np.median(np.diff(beats)) / 2 / hop  # the half-beat grid, in frames
    phase = (opens - beats[0] / hop) % half
    assert np.all(np.minimum(phase, half - phase) <= 4), phase  # within 40 ms of the grid
    np.testing.assert_array_equal(staccato(np.zeros(SR * 5, np.float32), np.random.default_rng(1)),
                                  np.zeros(SR * 5, np.float32))


def test_staccato_streams_are_the_songs_group(song: np.ndarray, speech: np.ndarray) -> None:
    """build_bank's music_staccato streams are music and belong to their song's group (left out with it)."""
    cfg = ListenTrainConfig(music_segments=1, music_segment_s=8.0, music_staccato=1, speech_variants=1,
                            speech_seconds=6.0, quiet_seconds=3.0, quiet_levels=(-55.0,))
    bank = build_bank({"song": song}, {"voice": speech}, cfg)
    assert "song@staccato0" in bank.frames and bank.groups["song@staccato0"][-1] == "song"
    assert MUSIC in set(bank.labels["song@staccato0"].tolist())
    _, y_out = bank.arrays(leave_out=["song"])
    assert MUSIC not in set(y_out.tolist())  # leaving the song out leaves its staccato stream out too
