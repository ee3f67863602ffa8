"""The character metrics on real engine output: time maps of dances, and the `choreograph eval` columns."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from conftest import dance_array

from engine.choreography.choreographer import Choreographer, EngineConfig
from engine.evaluation.dance_eval import CHARACTER_KEYS, RELATIVE_KEYS, result_steps

SONG = "Kevin_MacLeod_-_Vibe_Ace.hq.ogg"
CUT_S = 9.0


@pytest.fixture(scope="module")
def music9(music_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """9 s of a real song (from 20 s in) as a wav file."""
    info = sf.info(str(music_dir / SONG))
    data, rate = sf.read(str(music_dir / SONG), start=int(20 * info.samplerate), frames=int(CUT_S * info.samplerate),
                         dtype="float32", always_2d=True)
    out = tmp_path_factory.mktemp("music") / "song9.wav"
    sf.write(str(out), data, rate)
    return out


@pytest.fixture(scope="module")
def audio9(music9: Path, tiny_library) -> np.ndarray:
    """The song's audio cut inside its last node (mono at the engine rate)."""
    from stream.storage.audio_io import load_audio

    rates = tiny_library.rates
    return load_audio(music9, rates.sample_rate)[: int(round((CUT_S - 0.3) * rates.sample_rate))]


def dance(tiny_index, random_models, audio: np.ndarray, variant: str):
    chor = Choreographer(tiny_index, random_models, EngineConfig(k=16, seed=1, variant=variant))
    return dance_array(chor, audio)


def expected_steps(res) -> tuple[np.ndarray, int]:
    """The steps read off the nodes directly: diffs of the concatenated time map at frames that do not
    start a node, or that start a node continuing the same candidate."""
    pos = np.concatenate([nd.source_pos for nd in res.nodes])[: res.world.shape[0]]
    keep = []
    for f in range(1, pos.shape[0]):
        i = f // 20
        a, b = res.nodes[i - 1], res.nodes[i]
        if f % 20 or (a.segment_t == b.segment_t and a.clip == b.clip and b.node_index == a.node_index + 1):
            keep.append(f)
    return np.diff(pos)[np.array(keep) - 1], len(keep)


def test_unwarped_dance_plays_at_the_source_speed(tiny_index, random_models, audio9: np.ndarray) -> None:
    res = dance(tiny_index, random_models, audio9, "no-retempo")
    steps = result_steps(res)
    want, n = expected_steps(res)
    assert steps.shape == (n,) and res.world.shape[0] - 1 >= n >= res.world.shape[0] - len(res.nodes)
    np.testing.assert_array_equal(steps, 1.0)


def test_warped_dance_steps_follow_its_time_map(tiny_index, random_models, audio9: np.ndarray) -> None:
    res = dance(tiny_index, random_models, audio9, "choreograph")
    steps = result_steps(res)
    want, n = expected_steps(res)
    assert steps.shape == (n,)
    np.testing.assert_allclose(steps, want)


@pytest.mark.slow
def test_eval_prints_and_writes_the_character_columns(music9: Path, tiny_library_path: Path, random_models_dir: Path,
                                                      tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from stream.cli.main import main

    out = tmp_path / "eval.json"
    rc = main(["eval", "--music", str(music9), "--variants", "choreograph", "no-retempo", "--library",
               str(tiny_library_path), "--models", str(random_models_dir), "--k", "16", "--json", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "slow_share" in printed and "beat_rms_ratio" in printed and "motion2audio" in printed
    doc = json.loads(out.read_text())
    for variant in ("choreograph", "no-retempo"):
        row = doc["rows"][variant]
        assert set(CHARACTER_KEYS) | set(RELATIVE_KEYS) | {"fpd", "motion2audio"} <= set(row)
    flat = doc["rows"]["no-retempo"]
    assert (flat["slow_share"], flat["fast_share"], flat["mean_rate"]) == (0.0, 0.0, 1.0)
    assert flat["speed_ratio"] == 1.0 and flat["cv_ratio"] == 1.0 and flat["beat_rms_vs_unwarped"] == 1.0
    ch = doc["rows"]["choreograph"]
    assert 0.0 <= ch["slow_share"] + ch["fast_share"] <= 1.0 and ch["speed_ms"] > 0
    (piece,) = doc["pieces"]["choreograph"]
    assert piece["music"] == "song9.wav" and piece["frames"] == int(CUT_S * 20)
    assert piece["speed_ratio"] == pytest.approx(ch["speed_ratio"])
