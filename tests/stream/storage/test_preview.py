"""Stick-figure previews: GIF frames, beat markers, and the MP4 path through ffmpeg."""

from __future__ import annotations

import os
import shutil
import stat
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from PIL import Image, ImageSequence

from engine.choreography.dance import DanceResult
from engine.errors import InputError
from stream.storage.preview import MUSIC_ON, PALETTE, check_preview_path, render_preview

SECONDS = 3.0
CLICKS_S = np.arange(0.25, SECONDS, 0.5)


@pytest.fixture(scope="module")
def dance(tiny_library) -> DanceResult:
    """3 s of a real recorded dance (no engine needed): world positions of the first performance."""
    lib = tiny_library
    n = int(SECONDS * lib.rates.motion_fps)
    world = (lib.joints[0][:n] + lib.root[0][:n, None]).astype(np.float32)
    return DanceResult(world, lib.root[0][:n].copy(), lib.rates.motion_fps, [], SECONDS, False)


@pytest.fixture(scope="module")
def clicks(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A click every 0.5 s from 0.25 s (22.05 kHz mono WAV)."""
    sr = 22050
    y = np.zeros(int(SECONDS * sr), np.float32)
    rng = np.random.default_rng(0)
    for c in CLICKS_S:
        i = int(c * sr)
        y[i: i + 300] = rng.normal(0, 0.6, 300) * np.exp(-np.arange(300) / 60)
    p = tmp_path_factory.mktemp("clicks") / "clicks.wav"
    sf.write(str(p), y, sr)
    return p


def frames_of(path: Path) -> list[np.ndarray]:
    with Image.open(path) as im:
        return [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)]


def n_frames(im: Image.Image) -> int:
    return sum(1 for _ in ImageSequence.Iterator(im))


def test_gif_preview(dance: DanceResult, tiny_library, clicks: Path, tmp_path: Path) -> None:
    out = tmp_path / "preview.gif"
    render_preview(dance, tiny_library.skeleton, out, clicks)
    with Image.open(out) as im:
        assert im.format == "GIF" and im.size == (320, 320)
        assert n_frames(im) == dance.world.shape[0]
        assert im.info.get("duration") == 50 and im.info.get("loop") == 0
    frames = frames_of(out)
    # a figure is drawn: bone colours cover a fair number of pixels in every frame
    bone_colours = np.array([PALETTE[k] for k in (3, 4, 5)])
    for f in frames[::10]:
        hits = (f[:, :, None, :] == bone_colours[None, None]).all(-1).any(-1)
        assert hits.sum() > 150
    # the music marker is lit on the frames just after each click and only there
    lit = np.array([tuple(f[15, 15]) == PALETTE[MUSIC_ON] for f in frames])
    t = np.arange(len(frames)) / 20
    assert lit.sum() >= len(CLICKS_S) - 1
    for ti in t[lit]:
        assert np.min(np.abs(ti - CLICKS_S)) <= 0.15, f"marker lit at {ti:.2f} s, far from every click"


def test_gif_without_music(dance: DanceResult, tiny_library, tmp_path: Path) -> None:
    out = tmp_path / "nomusic.GIF"
    render_preview(dance, tiny_library.skeleton, out, None, size=128, fps=10)
    with Image.open(out) as im:
        assert n_frames(im) == 30 and im.size == (128, 128)


def test_bad_preview_paths(dance: DanceResult, tiny_library, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(InputError, match="use .gif or .mp4"):
        render_preview(dance, tiny_library.skeleton, tmp_path / "p.avi", None)
    with pytest.raises(InputError, match="use .gif or .mp4"):
        check_preview_path(tmp_path / "preview")
    empty = tmp_path / "empty_bin"
    empty.mkdir()
    monkeypatch.setenv("PATH", str(empty))
    with pytest.raises(InputError, match="ffmpeg") as exc:
        render_preview(dance, tiny_library.skeleton, tmp_path / "p.mp4", None)
    assert ".gif" in str(exc.value)
    assert not (tmp_path / "p.mp4").exists()


def fake_ffmpeg(bin_dir: Path, body: str) -> None:
    bin_dir.mkdir(exist_ok=True)
    p = bin_dir / "ffmpeg"
    p.write_text("#!/bin/sh\n" + body)
    p.chmod(p.stat().st_mode | stat.S_IXUSR)


def test_mp4_frames_are_piped_to_ffmpeg(dance: DanceResult, tiny_library, clicks: Path, tmp_path: Path,
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """A stand-in ffmpeg records its arguments and how many bytes of raw video it was sent."""
    bin_dir = tmp_path / "bin"
    fake_ffmpeg(bin_dir, 'for last; do :; done\n{ wc -c | tr -d " "; echo "$@"; } > "$last"\n')
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}")
    out = tmp_path / "p.mp4"
    render_preview(dance, tiny_library.skeleton, out, clicks, size=96)
    n_bytes, args = out.read_text().splitlines()[:2]
    assert int(n_bytes) == dance.world.shape[0] * 96 * 96 * 3
    assert "-f rawvideo -pix_fmt rgb24 -s 96x96 -r 20 -i -" in args
    assert str(clicks) in args and "yuv420p" in args


def test_mp4_ffmpeg_failure_is_reported(dance: DanceResult, tiny_library, tmp_path: Path,
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    bin_dir = tmp_path / "bin"
    fake_ffmpeg(bin_dir, 'cat > /dev/null\necho "Unknown encoder boom" >&2\nexit 1\n')
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}")
    with pytest.raises(InputError, match="ffmpeg failed.*boom"):
        render_preview(dance, tiny_library.skeleton, tmp_path / "p.mp4", None, size=64)
    assert list(tmp_path.glob("*.mp4*")) == [] and list(tmp_path.glob(".p.mp4*")) == []


@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="no ffmpeg on PATH")
def test_mp4_with_real_ffmpeg(dance: DanceResult, tiny_library, clicks: Path, tmp_path: Path) -> None:
    out = tmp_path / "p.mp4"
    render_preview(dance, tiny_library.skeleton, out, clicks)
    assert out.stat().st_size > 1000
