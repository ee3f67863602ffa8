"""Stick-figure previews of a dance: an animated GIF (Pillow) or an MP4 (through an ``ffmpeg`` binary).

The figure is drawn in a 3/4 view from slightly above, with a floor grid; the camera follows the
root's smoothed horizontal path, so the dancer stays in frame while the grid shows where it travels.
Bones come from the skeleton's parent list (the dancer's left side blue, right side orange). Two
markers flash in the top-left corner: red on frames just after a music beat (beats tracked from the
music file with the engine's own features), green just after a motion beat of the chosen nodes, so
a person can see whether the dance hits the music. Frames are drawn at ``fps`` (default 20, the
engine's motion rate: one preview frame per dance frame) and ``size`` pixels square.

GIF frames are encoded and written one at a time (constant memory for any song length); MP4 frames
are piped raw to ffmpeg, with the music as the sound track.
"""

from __future__ import annotations

import logging
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from PIL import GifImagePlugin, Image, ImageDraw, ImageFont
from scipy.ndimage import uniform_filter1d

from engine.choreography.dance import DanceResult
from engine.config import RATES, Rates
from engine.errors import InputError
from engine.motion.skeleton import Skeleton

from .fileio import atomic_path

log = logging.getLogger(__name__)

PREVIEW_KINDS = (".gif", ".mp4")

# palette indices (the frames are drawn directly in "P" mode with this fixed palette)
BG, GRID, SHADOW, BONE, LEFT, RIGHT, MUSIC_ON, MUSIC_OFF, MOTION_ON, MOTION_OFF, TEXT = range(11)
PALETTE = [
    (22, 22, 28),
    (62, 64, 76),
    (44, 44, 54),
    (232, 232, 232),
    (80, 160, 255),
    (255, 150, 60),
    (255, 60, 60),
    (90, 36, 36),
    (60, 225, 120),
    (34, 80, 52),
    (200, 200, 205),
]
FLASH_S = 0.1  # a marker stays lit this long after its beat
VIEW_YAW_DEG = 35.0  # 3/4 view
VIEW_PITCH_DEG = 14.0  # looking slightly down, so the floor shows
CAMERA_SMOOTH_S = 1.5  # the camera follows the root's moving average over this window
GRID_STEP_M = 0.5
GRID_HALF_M = 2.5


def check_preview_path(out: str | Path) -> Path:
    """The output path if it can be written: .gif, or .mp4 with ffmpeg on PATH; else InputError."""
    p = Path(out)
    ext = p.suffix.lower()
    if ext not in PREVIEW_KINDS:
        raise InputError(f"{p}: unknown preview type {ext or '(none)'}; use .gif or .mp4")
    if ext == ".mp4" and shutil.which("ffmpeg") is None:
        raise InputError(f"{p}: an .mp4 preview needs the ffmpeg program on PATH; use a .gif preview or install ffmpeg")
    return p


def music_beat_times(music_path: str | Path, rates: Rates = RATES) -> np.ndarray:
    """Beat times (s) of a music file, tracked with the engine's log-mel and onset features."""
    from engine.music.features import LogMel, music_beats, onset_strength

    from .audio_io import load_audio

    audio = load_audio(music_path, rates.sample_rate)
    mel = LogMel(rates).offline(audio)
    _, beats = music_beats(onset_strength(mel, rates), rates)
    return beats


def _palette_bytes() -> list[int]:
    flat = [c for rgb in PALETTE for c in rgb]
    return flat + [0] * (3 * 16 - len(flat))  # a 16-colour table


def _recently(times_s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(n,) bool: some time in times_s lies in (t - FLASH_S, t] (with a little slack for rounding)."""
    if times_s.size == 0:
        return np.zeros(t.shape, bool)
    s = np.sort(times_s)
    i = np.searchsorted(s, t + 1e-6, side="right") - 1
    ok = i >= 0
    last = np.where(ok, s[np.clip(i, 0, None)], -np.inf)
    return ok & (t - last < FLASH_S - 1e-6)


class _Projector:
    """World (…, 3) metres -> screen pixels (…, 2) and depth (…) for one camera position."""

    def __init__(self, size: int, scale: float, floor_y: float) -> None:
        yaw, pitch = np.radians(VIEW_YAW_DEG), np.radians(VIEW_PITCH_DEG)
        ry = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
        rx = np.array([[1, 0, 0], [0, np.cos(pitch), -np.sin(pitch)], [0, np.sin(pitch), np.cos(pitch)]])
        self.rot = rx @ ry
        self.size, self.scale, self.floor_y = size, scale, floor_y

    def __call__(self, p: np.ndarray, cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = (p - np.array([cam[0], self.floor_y, cam[1]])) @ self.rot.T
        x = self.size / 2 + self.scale * q[..., 0]
        y = self.size * 0.84 - self.scale * q[..., 1]
        return np.stack([x, y], -1), q[..., 2]


def _head_joint(world: np.ndarray, skeleton: Skeleton) -> int | None:
    """The leaf joint that sits highest above the root on average (the head), if any is above it."""
    children = {p for p in skeleton.parents if p >= 0}
    leaves = [j for j in range(skeleton.n_joints) if j not in children]
    if not leaves:
        return None
    rel = world[:, leaves, 1].mean(axis=0) - world[:, skeleton.root, 1].mean()
    k = int(np.argmax(rel))
    return leaves[k] if rel[k] > 0 else None


def render_frames(
    res: DanceResult, skeleton: Skeleton, music_beats_s: np.ndarray, size: int = 320, fps: int = 20
) -> Iterator[Image.Image]:
    """The preview's frames ("P" mode, ``PALETTE``), one per 1/fps s of the dance."""
    world = np.asarray(res.world, np.float64)
    if world.ndim != 3 or world.shape[0] == 0 or world.shape[1] != skeleton.n_joints:
        raise InputError(f"cannot preview positions of shape {world.shape} with skeleton {skeleton.name}")
    n_out = max(1, int(round(world.shape[0] * fps / res.fps)))
    src = np.minimum(np.rint(np.arange(n_out) * res.fps / fps).astype(int), world.shape[0] - 1)
    root = world[:, skeleton.root]
    floor_y = float(np.percentile(world[..., 1].min(axis=1), 2))
    height = max(float(np.percentile(world[..., 1].max(axis=1) - floor_y, 99)), 1.0)
    proj = _Projector(size, 0.62 * size / height, floor_y)
    win = max(1, int(round(CAMERA_SMOOTH_S * res.fps)))
    cam = uniform_filter1d(root[:, [0, 2]], size=win, axis=0, mode="nearest")
    t = np.arange(n_out) / fps
    music_on = _recently(np.asarray(music_beats_s, np.float64), t)
    motion_on = _recently(res.motion_beats_s(), t)
    colour = [
        LEFT if n.lower().startswith(("left", "l_")) else RIGHT if n.lower().startswith(("right", "r_")) else BONE
        for n in skeleton.joint_names
    ]
    edges = skeleton.edges()
    head = _head_joint(world, skeleton)
    head_r = max(3, int(round(0.09 * proj.scale)))
    width = max(2, size // 110)
    g = np.arange(-GRID_HALF_M, GRID_HALF_M + 1e-9, GRID_STEP_M)
    font = ImageFont.load_default()
    base = Image.new("P", (size, size), BG)
    base.putpalette(_palette_bytes())
    d = ImageDraw.Draw(base)
    d.text((28, 9), "music beat", fill=TEXT, font=font)
    d.text((28, 29), "dance beat", fill=TEXT, font=font)
    for i in range(n_out):
        f = src[i]
        c = cam[f]
        im = base.copy()
        d = ImageDraw.Draw(im)
        # floor grid, snapped to world coordinates so it scrolls as the dancer travels
        gx = np.floor(c[0] / GRID_STEP_M) * GRID_STEP_M + g
        gz = np.floor(c[1] / GRID_STEP_M) * GRID_STEP_M + g
        for x in gx:
            a, _ = proj(np.array([[x, floor_y, gz[0]], [x, floor_y, gz[-1]]]), c)
            d.line([tuple(a[0]), tuple(a[1])], fill=GRID, width=1)
        for z in gz:
            a, _ = proj(np.array([[gx[0], floor_y, z], [gx[-1], floor_y, z]]), c)
            d.line([tuple(a[0]), tuple(a[1])], fill=GRID, width=1)
        # shadow under the root
        sh, _ = proj(np.array([root[f, 0], floor_y, root[f, 2]]), c)
        rx, ry = 0.25 * proj.scale, 0.08 * proj.scale
        d.ellipse([sh[0] - rx, sh[1] - ry, sh[0] + rx, sh[1] + ry], fill=SHADOW)
        # bones, far ones first
        pts, depth = proj(world[f], c)
        for p, ch in sorted(edges, key=lambda e: depth[e[0]] + depth[e[1]]):
            d.line([tuple(pts[p]), tuple(pts[ch])], fill=colour[ch], width=width)
        if head is not None:
            hx, hy = pts[head]
            d.ellipse([hx - head_r, hy - head_r, hx + head_r, hy + head_r], outline=BONE, width=width)
        # beat markers and time
        d.ellipse([8, 8, 22, 22], fill=MUSIC_ON if music_on[i] else MUSIC_OFF)
        d.ellipse([8, 28, 22, 42], fill=MOTION_ON if motion_on[i] else MOTION_OFF)
        if music_on[i]:
            d.rectangle([0, 0, size - 1, size - 1], outline=MUSIC_ON, width=2)
        d.text((8, size - 18), f"{t[i]:6.2f} s", fill=TEXT, font=font)
        yield im


def _write_gif(frames: Iterator[Image.Image], out: Path, fps: int) -> int:
    """Encode frames one by one into an endlessly looping GIF; returns the frame count."""
    duration = int(round(1000 / fps))
    n = 0
    with atomic_path(out) as tmp, open(tmp, "wb") as fp:
        for im in frames:
            if n == 0:
                header, _ = GifImagePlugin.getheader(im, None, {"loop": 0, "duration": duration})
                for block in header:
                    fp.write(block)
            for block in GifImagePlugin.getdata(im, duration=duration):
                fp.write(block)
            n += 1
        fp.write(b";")
    return n


def _write_mp4(frames: Iterator[Image.Image], out: Path, fps: int, size: int, music_path: str | Path | None) -> int:
    """Pipe RGB frames to ffmpeg (H.264 or ffmpeg's default MP4 codec, yuv420p), with the music as sound."""
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        raise InputError(
            f"{out}: an .mp4 preview needs the ffmpeg program on PATH; use a .gif preview or install ffmpeg"
        )
    cmd = [
        ffmpeg,
        "-y",
        "-loglevel",
        "error",
        "-f",
        "rawvideo",
        "-pix_fmt",
        "rgb24",
        "-s",
        f"{size}x{size}",
        "-r",
        str(fps),
        "-i",
        "-",
    ]
    if music_path is not None:
        cmd += ["-i", str(music_path), "-map", "0:v", "-map", "1:a?", "-c:a", "aac", "-shortest"]
    n = 0
    with atomic_path(out) as tmp:
        cmd += ["-pix_fmt", "yuv420p", "-f", "mp4", str(tmp)]
        with subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE) as proc:
            assert proc.stdin is not None and proc.stderr is not None
            try:
                for im in frames:
                    proc.stdin.write(im.convert("RGB").tobytes())
                    n += 1
            except BrokenPipeError:
                pass
            finally:
                proc.stdin.close()
            err = proc.stderr.read().decode(errors="replace").strip()
            rc = proc.wait()
        if rc != 0:
            raise InputError(f"{out}: ffmpeg failed (exit {rc}): {err.splitlines()[-1] if err else 'no message'}")
    return n


def render_preview(
    res: DanceResult,
    skeleton: Skeleton,
    out: Path,
    music_path: str | Path | None,
    *,
    rates: Rates = RATES,
    size: int = 320,
    fps: int = 20,
) -> None:
    """Write a stick-figure animation of ``res`` to ``out`` (.gif, or .mp4 with ffmpeg on PATH), the
    beats of ``music_path`` (None: no music markers) marked. InputError for a bad path or missing ffmpeg."""
    out = check_preview_path(out)
    if size < 64 or size % 2:
        raise InputError(f"preview size must be an even number of pixels >= 64, got {size}")
    if fps < 1:
        raise InputError(f"preview fps must be positive, got {fps}")
    beats = music_beat_times(music_path, rates) if music_path is not None else np.zeros(0)
    beats = beats[beats < res.duration_s]
    frames = render_frames(res, skeleton, beats, size, fps)
    if out.suffix.lower() == ".gif":
        n = _write_gif(frames, out, fps)
    else:
        n = _write_mp4(frames, out, fps, size, music_path)
    log.info("wrote %s: %d frames at %d fps, %d music beats marked", out, n, fps, beats.size)
