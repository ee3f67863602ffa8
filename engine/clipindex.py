"""Per-clip data the engine needs every hop, computed once at load: motion, style, density, beats."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .library import Library
from .models.bundle import ModelBundle

log = logging.getLogger(__name__)


@dataclass
class ClipIndex:
    """Arrays over the C library clips (8 s, 160 frames each).

    joints (C, 160, J, 3) float32 metres root-relative; root (C, 160, 3) float32 metres;
    style (C, 32) S_d of the middle 4 s; density (C, 160) T_d; mid_beats (C,) motion beats in the
    middle 4 s (N_B of eq. 1); beat_cum (C, 161) int32 running count of motion beats, so the beats
    in source frames (a, b] are beat_cum[b + 1] - beat_cum[a + 1].
    """

    joints: np.ndarray
    root: np.ndarray
    style: np.ndarray
    density: np.ndarray
    mid_beats: np.ndarray
    beat_cum: np.ndarray
    clip_perf: np.ndarray
    clip_start: np.ndarray
    names: list[str]

    @property
    def n_clips(self) -> int:
        return int(self.joints.shape[0])

    @staticmethod
    def learned_features(lib: Library, models: ModelBundle) -> tuple[np.ndarray, np.ndarray]:
        """(style (C, 32), density (C, 160)): the model outputs per clip (the slow part of build)."""
        r = lib.rates
        joints = lib.all_clip_motion()
        q = r.window_frames // 2
        style = models.motion_style_of(joints[:, q : q + r.window_frames])
        return style, models.motion_density(joints, lib.all_clip_root())

    @staticmethod
    def build(lib: Library, models: ModelBundle, learned: tuple[np.ndarray, np.ndarray] | None = None) -> ClipIndex:
        """Index every clip; ``learned`` may supply cached ``learned_features`` of the same library and models."""
        models.check_library(lib.skeleton, lib.rates, "library")
        r = lib.rates
        joints = lib.all_clip_motion()
        root = lib.all_clip_root()
        style, density = learned if learned is not None else ClipIndex.learned_features(lib, models)
        if style.shape[0] != lib.n_clips or density.shape != (lib.n_clips, r.clip_frames):
            raise ValueError("cached clip features do not match the library")
        mask = np.zeros((lib.n_clips, r.clip_frames), np.int32)
        for c in range(lib.n_clips):
            mask[c, lib.clip_motion_beats(c)] = 1
        beat_cum = np.concatenate(
            [np.zeros((lib.n_clips, 1), np.int32), np.cumsum(mask, axis=1, dtype=np.int32)], axis=1
        )
        return ClipIndex(
            joints,
            root,
            style,
            density,
            lib.clip_mid_beats.astype(np.float32),
            beat_cum,
            lib.clip_perf.copy(),
            lib.clip_start.copy(),
            list(lib.names),
        )
