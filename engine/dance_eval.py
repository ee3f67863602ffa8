"""Metrics of generated dances against music and real motion (the `choreograph eval` table)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import RATES, Rates
from .features import MotionBeatConfig, motion_beats
from .metrics import (
    beat_align_score,
    beat_alignment,
    diversity,
    fid_k,
    fmd,
    fpd,
    kinetic_features,
    max_boundary_jump,
    normalise_features,
)


@dataclass
class Piece:
    """One dance (generated or real) on one piece of music. world (T, J, 3) metres; beats in seconds."""

    name: str
    world: np.ndarray
    music_beats_s: np.ndarray
    boundaries: np.ndarray  # node boundary frames (empty for real dances)
    seconds: float = 0.0  # compute time


def windows(world: np.ndarray, frames: int) -> list[np.ndarray]:
    """Non-overlapping windows of ``frames`` frames (the tail shorter than a window is dropped)."""
    return [world[i : i + frames] for i in range(0, world.shape[0] - frames + 1, frames)]


def beat_scores(pieces: list[Piece], fps: int, beat_cfg: MotionBeatConfig | None = None
                ) -> tuple[list[float], list[float], list[float]]:
    """Per piece: motion2audio, audio2motion (squared 60-fps frames) and the Beat Align Score of the
    motion's own beats (speed minima) against the piece's music beats."""
    beat_cfg = beat_cfg or MotionBeatConfig()
    m2a, a2m, bas = [], [], []
    for p in pieces:
        db = motion_beats(p.world, fps, beat_cfg) / fps
        x, y = beat_alignment(db, p.music_beats_s)
        m2a.append(x)
        a2m.append(y)
        bas.append(beat_align_score(db, p.music_beats_s))
    return m2a, a2m, bas


def variant_row(
    pieces: list[Piece],
    real: list[np.ndarray],
    root: int,
    rates: Rates = RATES,
    beat_cfg: MotionBeatConfig | None = None,
    kinetic_window_s: float = 10.0,
) -> dict[str, float]:
    """Means over pieces of motion2audio / audio2motion (squared 60-fps frames) and BAS; FPD and FMD
    of all pieces pooled against the real motion; FID_k and diversity over 10-s windows (kinetic
    features, normalised by the real windows); the largest joint jump at node boundaries (metres)."""
    fps = rates.motion_fps
    m2a, a2m, bas = beat_scores(pieces, fps, beat_cfg)
    gen_w = [w for p in pieces for w in windows(p.world, int(kinetic_window_s * fps))]
    real_w = [w for r in real for w in windows(r, int(kinetic_window_s * fps))]
    jumps = [max_boundary_jump(p.world, p.boundaries) for p in pieces if p.boundaries.size]
    row = {
        "motion2audio": float(np.nanmean(m2a)),
        "audio2motion": float(np.nanmean(a2m)),
        "beat_align_score": float(np.nanmean(bas)),
        "fpd": fpd([p.world for p in pieces], real, root=root),
        "fmd": fmd([p.world for p in pieces], real, root=root),
        "fid_k": fid_k(gen_w, real_w, fps) if len(gen_w) > 1 else float("nan"),
        "diversity": float("nan"),
        "max_boundary_jump_m": float(np.nanmax(jumps)) if jumps else float("nan"),
        "seconds": float(sum(p.seconds for p in pieces)),
    }
    if len(gen_w) > 1:
        g = np.stack([kinetic_features(w, fps) for w in gen_w])
        r_ = np.stack([kinetic_features(w, fps) for w in real_w])
        row["diversity"] = diversity(normalise_features(g, r_)[0])
    return row
