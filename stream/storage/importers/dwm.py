"""Importer for Dance with Melody folders (skeletons.json, config.json, audio.ogg|audio.mp3)."""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from engine.choreography.library import Performance, check_performance, clean_performance
from engine.config import RATES
from engine.errors import InputError
from engine.motion.resample import resample_motion
from engine.motion.skeleton import DWM_SKELETON, DWM_SOURCE_INDEX

from ..audio_io import load_audio

log = logging.getLogger(__name__)

DWM_FPS = 25.0
DWM_GENRES = {"W": "waltz", "R": "rumba", "C": "cha-cha", "T": "tango"}
DWM_CREDIT = ("Dance with Melody (Tang, Jia, Mao, ACM Multimedia 2018: 'Dance with Melody: An "
              "LSTM-autoencoder Approach to Music-oriented Dance Synthesis'); research data, cited as its authors ask")
AUDIO_NAMES = ("audio.ogg", "audio.mp3")


def is_performance_dir(d: Path) -> bool:
    return (d / "skeletons.json").is_file()


def dwm_genre(name: str) -> str | None:
    parts = name.split("_")
    return DWM_GENRES.get(parts[1]) if len(parts) >= 3 and parts[0] == "DANCE" else None


def read_performance(d: Path) -> Performance:
    """One DANCE_<G>_<n> folder -> Performance at 20 fps, metres, audio aligned to frame 0, cleaned
    (engine.choreography.library.clean_performance: the floor, which drifts up to 0.5 m within these recordings, put
    at y = 0; short glitches repaired; impossible motion marked so that its clips are left out)."""
    skel_path, cfg_path = d / "skeletons.json", d / "config.json"
    audio_path = next((d / n for n in AUDIO_NAMES if (d / n).is_file()), None)
    if audio_path is None:
        raise InputError(f"{d}: no audio.ogg or audio.mp3")
    if not cfg_path.is_file():
        raise InputError(f"{cfg_path}: missing")
    try:
        raw = json.loads(skel_path.read_text())
        skel = np.asarray(raw["skeletons"], dtype=np.float64)
        center = np.asarray(raw["center"], dtype=np.float64)
        length = int(raw["length"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{skel_path}: unreadable ({exc.__class__.__name__}: {exc})") from exc
    try:
        cfg = json.loads(cfg_path.read_text())
        start = float(cfg["start_position"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{cfg_path}: unreadable ({exc.__class__.__name__}: {exc})") from exc
    if skel.ndim != 3 or skel.shape[1:] != (23, 3):
        raise InputError(f"{skel_path}: skeletons have shape {skel.shape}, expected (T, 23, 3)")
    if center.shape != (skel.shape[0], 3) or length != skel.shape[0]:
        raise InputError(f"{skel_path}: mismatched frame counts (length {length}, "
                         f"{skel.shape[0]} skeleton frames, {center.shape[0]} centre frames)")
    if not (np.isfinite(skel).all() and np.isfinite(center).all()):
        raise InputError(f"{skel_path}: skeleton has NaN/Inf values")
    joints = resample_motion(skel[:, DWM_SOURCE_INDEX] / 100.0, DWM_FPS, RATES.motion_fps)
    root = resample_motion(center / 100.0, DWM_FPS, RATES.motion_fps)
    audio = load_audio(audio_path)
    offset = int(round(start / DWM_FPS * RATES.sample_rate))
    audio = audio[offset:]
    perf = Performance(name=d.name, skeleton=DWM_SKELETON, joints=joints, root=root, audio=audio,
                       genre=dwm_genre(d.name), source="dance-with-melody", credit=DWM_CREDIT)
    try:
        check_performance(perf)  # the motion was checked above: what is left to fail is the audio
    except InputError as exc:
        raise InputError(f"{audio_path}: {exc}") from exc
    return clean_performance(perf)


def import_dwm(src: Path) -> Iterator[Performance]:
    """A single performance folder or a folder of them (sorted by name)."""
    if is_performance_dir(src):
        yield read_performance(src)
        return
    dirs = sorted(d for d in src.iterdir() if d.is_dir() and is_performance_dir(d))
    if not dirs:
        raise InputError(f"{src}: no Dance with Melody performance folders (with skeletons.json)")
    for d in dirs:
        yield read_performance(d)
