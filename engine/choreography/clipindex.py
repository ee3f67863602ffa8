"""Per-clip data the engine needs every hop, computed once at load: motion, style, density, beats."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..models.bundle import ModelBundle
from .idle import IdleIndex
from .library import Library
from .styles import family_of, motion_energy, music_energy

log = logging.getLogger(__name__)


@dataclass
class ClipIndex:
    """Arrays over the C library clips (8 s, 160 frames each).

    joints (C, 160, J, 3) float32 metres root-relative; root (C, 160, 3) float32 metres;
    style (C, 32) S_d of the middle 4 s; density (C, 160) T_d; mid_beats (C,) motion beats in the
    middle 4 s (N_B of eq. 1); beat_cum (C, 161) int32 running count of motion beats, so the beats
    in source frames (a, b] are beat_cum[b + 1] - beat_cum[a + 1].

    For the style setting and the selection terms that transfer to any music: genre, family (C,) per clip
    (engine.choreography.styles); tempo (C,) bpm of the clip's performance (0: unknown); energy (C,) mean
    joint speed of the middle 4 s (m/s); music_ref (R, 32) S_m of the library's music windows (every
    ``music_ref_stride``-th clip's middle 4 s), music_ref_perf (R,) their performance, music_ref_tempo (R,),
    music_ref_energy (R,) their onset energy (styles.music_energy). idle: the library's idle stretches.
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
    genre: list[str | None] = field(default_factory=list)
    family: list[str | None] = field(default_factory=list)
    tempo: np.ndarray = field(default_factory=lambda: np.zeros(0))
    energy: np.ndarray = field(default_factory=lambda: np.zeros(0))
    music_ref: np.ndarray = field(default_factory=lambda: np.zeros((0, 32), np.float32))
    music_ref_perf: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    music_ref_tempo: np.ndarray = field(default_factory=lambda: np.zeros(0))
    music_ref_energy: np.ndarray = field(default_factory=lambda: np.zeros(0))
    idle: IdleIndex | None = None  # the idle's calm standing motion (None: the engine cannot idle)

    def __post_init__(self) -> None:
        n = self.n_clips
        if not self.genre:
            self.genre = [None] * n
        if not self.family:
            self.family = [None] * n
        if self.tempo.shape[0] != n:
            self.tempo = np.zeros(n)
        if self.energy.shape[0] != n:
            self.energy = motion_energy(self.joints[:, self.joints.shape[1] // 4: 3 * self.joints.shape[1] // 4],
                                        20) if n else np.zeros(0)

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
    def music_reference(lib: Library, models: ModelBundle, stride: int = 2
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(S_m (R, 32), performance (R,), tempo (R,), onset energy (R,)) of the middle 4 s of every
        ``stride``-th clip with music: the music the style model knows (``auto`` and the energy term)."""
        r = lib.rates
        has = lib.clip_has_music
        cs = [c for i, c in enumerate(np.flatnonzero(has)) if i % stride == 0]
        q = r.window_mel // 2
        mels = [lib.clip_mel(int(c))[q: q + r.window_mel] for c in cs]
        if not mels:
            return np.zeros((0, 32), np.float32), np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
        w = np.stack(mels).astype(np.float32)
        s = np.concatenate([models.music_style_and_beats(w[i: i + 256])[0] for i in range(0, len(w), 256)])
        perf = lib.clip_perf[cs].astype(np.int64)
        tempo = np.array([float(lib.tempo[p] or 0.0) for p in perf])
        return s, perf, tempo, np.array([music_energy(m) for m in mels])

    @staticmethod
    def build(lib: Library, models: ModelBundle, learned: tuple[np.ndarray, np.ndarray] | None = None,
              music_ref_stride: int = 2,
              music_ref: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None) -> ClipIndex:
        """Index every clip; ``learned`` may supply cached ``learned_features`` and ``music_ref`` a cached
        ``music_reference`` of the same library and models."""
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
            genre=[lib.genres[p] for p in lib.clip_perf],
            family=[family_of(lib.genres[p], lib.sources[p]) for p in lib.clip_perf],
            tempo=np.array([float(lib.tempo[p] or 0.0) for p in lib.clip_perf]),
            energy=motion_energy(joints[:, r.window_frames // 2: r.window_frames // 2 + r.window_frames],
                                 r.motion_fps),
            idle=IdleIndex.gather(lib.joints, lib.root, lib.idle_spans, r.motion_fps, lib.skeleton),
            **dict(zip(("music_ref", "music_ref_perf", "music_ref_tempo", "music_ref_energy"),
                       music_ref if music_ref is not None else ClipIndex.music_reference(lib, models, music_ref_stride),
                       strict=True)),
        )
