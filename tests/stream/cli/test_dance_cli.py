"""`choreograph dance MUSIC -o OUT`: the three output kinds, read back independently, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from conftest import cut_song

from engine.choreography.dance import n_output_frames
from stream.cli.main import main

VIBE_ACE = "Kevin_MacLeod_-_Vibe_Ace.hq.ogg"
CUT_S = 6.0


# --------------------------------------------------------------- an independent minimal BVH reader
def read_bvh(text: str) -> tuple[list[str], np.ndarray, float]:
    """Joint names and world positions (T, J, 3) of a BVH file, End Sites left out.

    Written from the BVH description alone: OFFSET is the joint's translation from its parent,
    a position channel replaces the OFFSET component it names (Blender's reading), the rotation
    channels compose in the order listed (R = R_first @ R_second @ R_third, degrees, column vectors).
    """
    lines = [ln.strip() for ln in text.splitlines()]
    names: list[str] = []
    parents: list[int] = []
    offsets: list[np.ndarray] = []
    channels: list[list[str]] = []
    stack: list[int | None] = []  # open blocks: joint index, or None for an End Site
    pending: int | None = None
    i = 0
    while lines[i] != "MOTION":
        words = lines[i].split()
        i += 1
        if not words:
            continue
        key = words[0]
        if key in ("ROOT", "JOINT"):
            parent = next((s for s in reversed(stack) if s is not None), -1) if stack else -1
            names.append(words[1])
            parents.append(parent)
            offsets.append(np.zeros(3))
            channels.append([])
            pending = len(names) - 1
        elif key == "End":
            pending = None
        elif key == "{":
            stack.append(pending)
        elif key == "}":
            stack.pop()
        elif key == "OFFSET" and stack and stack[-1] is not None:
            offsets[stack[-1]] = np.array([float(w) for w in words[1:4]])
        elif key == "CHANNELS":
            assert stack[-1] is not None
            channels[stack[-1]] = words[2: 2 + int(words[1])]
    n_frames = int(lines[i + 1].split(":")[1])
    frame_time = float(lines[i + 2].split(":")[1])
    data = np.array([[float(w) for w in ln.split()] for ln in lines[i + 3:] if ln], dtype=np.float64)
    assert data.shape == (n_frames, sum(len(c) for c in channels))

    def rot(axis: str, deg: np.ndarray) -> np.ndarray:
        a = np.radians(deg)
        c, s = np.cos(a), np.sin(a)
        o, z = np.ones_like(a), np.zeros_like(a)
        m = {"X": [[o, z, z], [z, c, -s], [z, s, c]],
             "Y": [[c, z, s], [z, o, z], [-s, z, c]],
             "Z": [[c, -s, z], [s, c, z], [z, z, o]]}[axis]
        return np.moveaxis(np.array(m), [0, 1], [-2, -1])  # (T, 3, 3)

    j_n = len(names)
    pos = np.zeros((n_frames, j_n, 3))
    wrot = np.zeros((n_frames, j_n, 3, 3))
    col = 0
    for j in range(j_n):
        trans = np.repeat(offsets[j][None], n_frames, axis=0)
        r = np.repeat(np.eye(3)[None], n_frames, axis=0)
        for ch in channels[j]:
            v = data[:, col]
            col += 1
            if ch.endswith("position"):
                trans[:, "XYZ".index(ch[0])] = v
            else:
                r = r @ rot(ch[0], v)
        p = parents[j]
        if p < 0:
            pos[:, j], wrot[:, j] = trans, r
        else:
            pos[:, j] = pos[:, p] + np.einsum("tij,tj->ti", wrot[:, p], trans)
            wrot[:, j] = wrot[:, p] @ r
    return names, pos, frame_time


# ------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def music6(music_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """6 s of a real song (from 30 s in), as the file comes: 44.1 kHz stereo, written as WAV."""
    return cut_song(music_dir / VIBE_ACE, 30.0, CUT_S, tmp_path_factory.mktemp("music") / "vibe_ace_6s.wav")


@pytest.fixture(scope="module")
def engine_args(tiny_library_path: Path, random_models_dir: Path) -> list[str]:
    return ["--library", str(tiny_library_path), "--models", str(random_models_dir), "--k", "16", "--seed", "2"]


@pytest.fixture(scope="module")
def outputs(music6: Path, engine_args: list[str], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One dance of the same music and seed written as .npz (with a .gif preview), .bvh and .json."""
    d = tmp_path_factory.mktemp("dance_out")
    out = {ext: d / f"dance{ext}" for ext in (".npz", ".bvh", ".json")}
    assert main(["dance", str(music6), "-o", str(out[".npz"]), "--preview", str(d / "preview.gif"), *engine_args]) == 0
    out[".gif"] = d / "preview.gif"
    for ext in (".bvh", ".json"):
        assert main(["dance", str(music6), "-o", str(out[ext]), *engine_args]) == 0
    return out


# ---------------------------------------------------------------------------------------- tests
def test_npz_output(outputs: dict[str, Path], tiny_library) -> None:
    z = np.load(outputs[".npz"])
    n = n_output_frames(CUT_S, 20)
    assert z["positions"].shape == (n, tiny_library.skeleton.n_joints, 3)
    assert z["root"].shape == (n, 3)
    assert int(z["fps"]) == 20
    assert list(z["joint_names"]) == list(tiny_library.skeleton.joint_names)
    assert list(z["parents"]) == list(tiny_library.skeleton.parents)
    assert np.isfinite(z["positions"]).all()
    nodes = json.loads(str(z["nodes"]))
    assert [r["t"] for r in nodes] == list(range(-(-n // 20)))
    assert all(r["performance"] in tiny_library.names for r in nodes)


def test_json_output_matches_npz(outputs: dict[str, Path]) -> None:
    doc = json.loads(outputs[".json"].read_text())
    z = np.load(outputs[".npz"])
    assert doc["fps"] == 20 and doc["units"] == "metres" and doc["up"] == "y"
    assert doc["duration_s"] == pytest.approx(CUT_S, abs=1e-3)
    np.testing.assert_allclose(np.array(doc["positions"]), z["positions"], atol=1e-5)
    np.testing.assert_allclose(np.array(doc["root"]), z["root"], atol=1e-5)
    assert doc["joint_names"] == list(z["joint_names"])
    assert doc["credits"]
    text = outputs[".json"].read_text()
    positions = text[text.index('"positions"'): text.index('"root"')]
    assert max(len(n) for n in positions.replace("[", " ").replace("]", " ").replace(",", " ").split()[1:]) <= 9, (
        "positions are written to 5 decimals, not as float32 noise")


def test_bvh_reparsed_independently_gives_the_positions(outputs: dict[str, Path]) -> None:
    names, pos, frame_time = read_bvh(outputs[".bvh"].read_text())
    z = np.load(outputs[".npz"])
    assert frame_time == pytest.approx(1 / 20)
    assert set(str(n) for n in z["joint_names"]) <= set(names)  # a canonical library's BVH adds the rig's bones
    order = [names.index(str(n)) for n in z["joint_names"]]
    err = np.linalg.norm(pos[:, order] - z["positions"], axis=2)
    assert pos.shape[0] == z["positions"].shape[0]
    assert err.max() < 1e-3, f"BVH positions differ by up to {err.max() * 1000:.2f} mm"


def test_preview_written_with_the_dance(outputs: dict[str, Path]) -> None:
    from PIL import Image, ImageSequence

    with Image.open(outputs[".gif"]) as im:
        assert im.format == "GIF"
        assert sum(1 for _ in ImageSequence.Iterator(im)) == n_output_frames(CUT_S, 20)


def one_line_error(capsys: pytest.CaptureFixture[str]) -> str:
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    errors = [ln for ln in err if ln.startswith("choreograph: error:")]
    assert len(errors) == 1, err
    return errors[0]


def test_unknown_output_extension(music6: Path, engine_args: list[str], tmp_path: Path,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["dance", str(music6), "-o", str(tmp_path / "dance.txt"), *engine_args])
    assert rc != 0
    line = one_line_error(capsys)
    assert "dance.txt" in line and ".bvh" in line and ".npz" in line and ".json" in line
    assert not (tmp_path / "dance.txt").exists()


@pytest.mark.parametrize("kind", ["garbage", "zero-bytes", "missing"])
def test_unreadable_audio(kind: str, engine_args: list[str], tmp_path: Path,
                          capsys: pytest.CaptureFixture[str]) -> None:
    music = tmp_path / "song.wav"
    if kind == "garbage":
        music.write_bytes(b"this is not audio\n" * 50)
    elif kind == "zero-bytes":
        music.write_bytes(b"")
    out = tmp_path / "dance.npz"
    rc = main(["dance", str(music), "-o", str(out), *engine_args])
    assert rc != 0
    line = one_line_error(capsys)
    assert "song.wav" in line
    expected = {"missing": "no such audio file", "zero-bytes": "empty audio file (0 bytes)",
                "garbage": "cannot decode audio"}
    assert expected[kind] in line
    assert not out.exists()


def test_empty_audio(engine_args: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    music = tmp_path / "empty.wav"
    sf.write(str(music), np.zeros((0, 2), np.float32), 44100)
    out = tmp_path / "dance.bvh"
    rc = main(["dance", str(music), "-o", str(out), *engine_args])
    assert rc != 0
    line = one_line_error(capsys)
    assert "empty.wav" in line and "no samples" in line
    assert not out.exists()


def test_short_and_silent_audio_still_dance(engine_args: list[str], tmp_path: Path) -> None:
    """Shorter than a window (padded) and silent: a dance of exactly the music's length, no NaN."""
    music = tmp_path / "quiet.flac"
    sf.write(str(music), np.zeros((int(2.5 * 32000), 1), np.float32), 32000)
    out = tmp_path / "dance.npz"
    assert main(["dance", str(music), "-o", str(out), *engine_args]) == 0
    z = np.load(out)
    assert z["positions"].shape[0] == n_output_frames(2.5, 20)
    assert np.isfinite(z["positions"]).all()


def test_bad_preview_extension(music6: Path, engine_args: list[str], tmp_path: Path,
                               capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["dance", str(music6), "-o", str(tmp_path / "d.npz"), "--preview", str(tmp_path / "p.avi"),
               *engine_args])
    assert rc != 0
    assert "p.avi" in one_line_error(capsys)
