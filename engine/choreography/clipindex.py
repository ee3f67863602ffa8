"""Per-clip data the engine needs every hop, computed once at load: motion, style, density, beats."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..models.bundle import ModelBundle
from .library import Library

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
    def learned_features(lib: Library, models: ModelBundle,
                         progress: Callable[[int, int], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(style (C, 32), density (C, 160)): the model outputs per clip (the slow part of build).

        Computed 256 clips at a time (the models' own batches, so the result does not depend on it);
        ``progress(done, C)`` after each."""
        r = lib.rates
        joints = lib.all_clip_motion()
        root = lib.all_clip_root()
        q = r.window_frames // 2
        n, step = joints.shape[0], 256
        if n == 0:
            return models.motion_style_of(joints[:, q : q + r.window_frames]), models.motion_density(joints, root)
        style, density = [], []
        for i in range(0, n, step):
            style.append(models.motion_style_of(joints[i : i + step, q : q + r.window_frames], batch=step))
            density.append(models.motion_density(joints[i : i + step], root[i : i + step], batch=step))
            if progress is not None:
                progress(min(i + step, n), n)
        return np.concatenate(style), np.concatenate(density)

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
