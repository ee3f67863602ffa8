"""Per-clip data the engine needs every hop, computed once at load: motion, style, density, beats."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from ..models.numpy_infer import MusicInference
from ..motion.ground import frame_lifts
from .idle import IdleIndex
from .library import Library
from .styles import family_of, motion_energy, music_energy

if TYPE_CHECKING:
    from ..models.bundle import ModelBundle

log = logging.getLogger(__name__)


@dataclass
class ClipIndex:
    """Arrays over the C library clips (8 s, F = 160 frames each).

    frames (N, J, 3) float32 metres root-relative and frame_root (N, 3) float32 metres: the library's frames
    (``Library.frames()``: views of the library's own arrays, not a copy per clip); clip_first (C,) int64 each
    clip's first frame in them (``clip_joints``, ``clip_root``, ``joints_at``);
    style (C, 32) S_d of the middle 4 s; density (C, F) T_d; mid_beats (C,) motion beats in the
    middle 4 s (N_B of eq. 1); beat_cum (C, F + 1) int32 running count of motion beats, so the beats
    in source frames (a, b] are beat_cum[b + 1] - beat_cum[a + 1].

    For the style setting and the selection terms that transfer to any music: genre, family (C,) per clip
    (engine.choreography.styles); tempo (C,) bpm of the clip's performance (0: unknown); energy (C,) mean
    joint speed of the middle 4 s (m/s; ``clip_energy``); music_ref (R, 32) S_m of the library's music windows
    (every ``music_ref_stride``-th clip's middle 4 s), music_ref_perf (R,) their performance, music_ref_tempo
    (R,), music_ref_energy (R,) their onset energy (styles.music_energy). max_rate (C,): the fastest the warp
    may play each clip (``clip_max_rate``). idle: the library's idle stretches. frame_speed (N,) float32 the
    mean joint speed of the step into each frame (``frame_speeds``) and second_speed (C, F // 20) float32 each
    clip's per-second mean of it, as recorded: what the node cost's stillness term reads (derived at
    construction, 0.1 s for the default library). frame_lift (N,) float32 metres added to every frame's root
    height when it is danced (engine.motion.ground: each moment's lowest point on one floor, y = 0; derived at
    construction when not given).
    """

    frames: np.ndarray
    frame_root: np.ndarray
    clip_first: np.ndarray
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
    max_rate: np.ndarray = field(default_factory=lambda: np.zeros(0))
    idle: IdleIndex | None = None  # the idle's calm standing motion (None: the engine cannot idle)
    frame_speed: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    second_speed: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    frame_lift: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))

    def __post_init__(self) -> None:
        n = self.n_clips
        if not self.genre:
            self.genre = [None] * n
        if not self.family:
            self.family = [None] * n
        if self.tempo.shape[0] != n:
            self.tempo = np.zeros(n)
        if self.energy.shape[0] != n:
            self.energy = clip_energy(self.frames, self.clip_first, self.clip_len, 20)
        if self.max_rate.shape[0] != n:
            self.max_rate = clip_max_rate(self.frames, self.clip_first, self.clip_len, 20, self.family)
        if self.frame_speed.shape[0] != self.frames.shape[0]:
            self.frame_speed = frame_speeds(self.frames, 20)
        if self.second_speed.shape[0] != n:
            f = self.clip_len - self.clip_len % 20
            per = self.frame_speed[self.clip_first[:, None] + np.arange(1, f)]  # (C, f - 1): a clip's own steps
            self.second_speed = np.concatenate([per[:, :1], per], axis=1).reshape(n, -1, 20).mean(axis=2)
        if self.frame_lift.shape[0] != self.frames.shape[0]:
            self.frame_lift = frame_lifts(self.frames, self.frame_root, self.clip_first, self.clip_len, 20)

    @staticmethod
    def from_clips(joints: np.ndarray, root: np.ndarray, **rest: Any) -> ClipIndex:
        """An index over clips given as blocks: joints (C, F, J, 3), root (C, F, 3) (hand-made indexes, tests)."""
        c, f = joints.shape[:2]
        return ClipIndex(joints.reshape(c * f, *joints.shape[2:]), root.reshape(c * f, 3),
                         np.arange(c, dtype=np.int64) * f, **rest)

    @property
    def n_clips(self) -> int:
        return int(self.clip_first.shape[0])

    @property
    def n_joints(self) -> int:
        return int(self.frames.shape[1])

    @property
    def clip_len(self) -> int:
        """F: frames per clip."""
        return int(self.beat_cum.shape[1]) - 1

    def clip_joints(self, c: int) -> np.ndarray:
        """(F, J, 3) root-relative joints of clip c (a view)."""
        f = int(self.clip_first[c])
        return self.frames[f: f + self.clip_len]

    def clip_root(self, c: int) -> np.ndarray:
        """(F, 3) root trajectory of clip c (a view)."""
        f = int(self.clip_first[c])
        return self.frame_root[f: f + self.clip_len]

    def clip_lift(self, c: int) -> np.ndarray:
        """(F,) the ground lift of clip c's frames (metres, a view): added to ``clip_root``'s height when danced."""
        f = int(self.clip_first[c])
        return self.frame_lift[f: f + self.clip_len]

    def joints_at(self, clips: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """(..., J, 3) joints of frames ``frames`` (0..F-1) of clips ``clips`` (broadcast together)."""
        return self.frames[self.clip_first[clips] + frames]

    @staticmethod
    def learned_features(lib: Library, models: ModelBundle,
                         progress: Callable[[int, int], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(style (C, 32), density (C, 160)): the model outputs per clip (the slow part of build).

        Computed 256 clips at a time (the models' own batches, so the result does not depend on it; each batch's
        frames gathered on its own, so the 300 MB of every clip's frames never exist at once);
        ``progress(done, C)`` after each."""
        r = lib.rates
        q = r.window_frames // 2
        n, step = lib.n_clips, 256
        if n == 0:
            joints, root = lib.clip_batch(np.zeros(0, np.int64))
            return models.motion_style_of(joints[:, q : q + r.window_frames]), models.motion_density(joints, root)
        style, density = [], []
        for i in range(0, n, step):
            joints, root = lib.clip_batch(np.arange(i, min(i + step, n)))
            style.append(models.motion_style_of(joints[:, q : q + r.window_frames], batch=step))
            density.append(models.motion_density(joints, root, batch=step))
            if progress is not None:
                progress(min(i + step, n), n)
        return np.concatenate(style), np.concatenate(density)

    @staticmethod
    def music_reference(lib: Library, models: MusicInference, stride: int = 2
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
    def build(lib: Library, models: MusicInference, learned: tuple[np.ndarray, np.ndarray] | None = None,
              music_ref_stride: int = 2,
              music_ref: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
              energy: np.ndarray | None = None, beat_cum: np.ndarray | None = None,
              max_rate: np.ndarray | None = None, idle: IdleIndex | None = None,
              speeds: tuple[np.ndarray, np.ndarray] | None = None, lift: np.ndarray | None = None) -> ClipIndex:
        """Index every clip; ``learned`` may supply cached ``learned_features``, ``music_ref`` a cached
        ``music_reference``, ``energy`` a cached ``clip_energy``, and ``beat_cum``, ``max_rate``, ``idle``
        (the default IdleConfig's), ``speeds`` (frame_speed, second_speed) and ``lift`` (frame_lift) those of an
        index built before from the same library and models."""
        models.check_library(lib.skeleton, lib.rates, "library")
        r = lib.rates
        frames, frame_root = lib.frames()
        first = lib.clip_first_frame()
        # without cached features the models must be a ModelBundle: S_d and T_d run with torch
        style, density = (learned if learned is not None
                          else ClipIndex.learned_features(lib, cast("ModelBundle", models)))
        if style.shape[0] != lib.n_clips or density.shape != (lib.n_clips, r.clip_frames):
            raise ValueError("cached clip features do not match the library")
        if energy is None:
            energy = clip_energy(frames, first, r.clip_frames, r.motion_fps)
        elif energy.shape != (lib.n_clips,):
            raise ValueError("cached clip energy does not match the library")
        if beat_cum is None:
            mask = np.zeros((lib.n_clips, r.clip_frames), np.int32)
            for c in range(lib.n_clips):
                mask[c, lib.clip_motion_beats(c)] = 1
            beat_cum = np.concatenate(
                [np.zeros((lib.n_clips, 1), np.int32), np.cumsum(mask, axis=1, dtype=np.int32)], axis=1
            )
            del mask
        elif beat_cum.shape != (lib.n_clips, r.clip_frames + 1):
            raise ValueError("cached beat counts do not match the library")
        if max_rate is not None and max_rate.shape != (lib.n_clips,):
            raise ValueError("cached clip rates do not match the library")
        frame_speed, second_speed = speeds if speeds is not None else (np.zeros(0, np.float32),
                                                                       np.zeros((0, 0), np.float32))
        if speeds is not None and (frame_speed.shape != (frames.shape[0],) or second_speed.shape[0] != lib.n_clips):
            raise ValueError("cached clip speeds do not match the library")
        if lift is not None and lift.shape != (frames.shape[0],):
            raise ValueError("cached ground lifts do not match the library")
        return ClipIndex(
            frames,
            frame_root,
            first,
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
            energy=energy,
            max_rate=max_rate if max_rate is not None else np.zeros(0),
            idle=idle if idle is not None else IdleIndex.gather(lib.joints, lib.root, lib.idle_spans, r.motion_fps,
                                                                lib.skeleton),
            frame_speed=frame_speed, second_speed=second_speed,
            frame_lift=lift if lift is not None else np.zeros(0, np.float32),
            **dict(zip(("music_ref", "music_ref_perf", "music_ref_tempo", "music_ref_energy"),
                       music_ref if music_ref is not None else ClipIndex.music_reference(lib, models, music_ref_stride),
                       strict=True)),
        )


def clip_energy(frames: np.ndarray, first: np.ndarray, clip_len: int, fps: int, step: int = 256) -> np.ndarray:
    """(C,) mean joint speed (m/s, styles.motion_energy) of the middle half of every clip: frames (N, J, 3),
    first (C,) each clip's first frame, ``step`` clips at a time (each clip on its own: the same result)."""
    lo, hi = clip_len // 4, 3 * clip_len // 4
    span = np.arange(lo, hi)
    out = [motion_energy(frames[first[i: i + step, None] + span], fps) for i in range(0, first.shape[0], step)]
    return np.concatenate(out) if out else np.zeros(0)


def frame_speeds(frames: np.ndarray, fps: int, step: int = 16384) -> np.ndarray:
    """(N,) float32 mean joint speed (m/s, root-relative: the body's own motion, not its travel; the mean over all J
    joints, the root's own 0 included) of the step into every frame from the one before, frames (N, J, 3) metres;
    frame 0 has none (0). Where two takes meet in the block the step is meaningless: a clip reads only its own
    frames' steps (its first frame: its second's)."""
    out = np.zeros(frames.shape[0], np.float32)
    for i in range(1, frames.shape[0], step):
        j = min(i + step, frames.shape[0])
        d = frames[i:j].astype(np.float32) - frames[i - 1: j - 1].astype(np.float32)
        out[i:j] = np.sqrt(np.square(d).sum(axis=-1)).mean(axis=-1) * fps
    return out


def clip_max_rate(frames: np.ndarray, first: np.ndarray, clip_len: int, fps: int,
                  family: list[str | None], clip_q: float = 99.0, family_q: float = 99.9,
                  step: int = 16384) -> np.ndarray:
    """(C,) the highest rate the warp may play each clip at, so that a fast passage is not played faster than
    the dancers of its family move: the family's reference speed (the ``family_q`` percentile of the per-frame
    fastest joint over all its clips, m/s) over the clip's own (its ``clip_q`` percentile), clamped to
    [1, dtw.MAX_RATE]. frames (N, J, 3) root-relative metres; first (C,) each clip's first frame."""
    from .dtw import MAX_RATE

    n = first.shape[0]
    if n == 0:
        return np.zeros(0)
    # per frame: its fastest joint's speed to the next frame (pairs across two takes lie in no clip)
    step_sp = np.empty(max(frames.shape[0] - 1, 0), np.float32)
    for i in range(0, step_sp.shape[0], step):
        j = min(i + step, step_sp.shape[0])
        d = frames[i + 1: j + 1].astype(np.float32) - frames[i: j].astype(np.float32)
        step_sp[i: i + d.shape[0]] = np.sqrt(np.square(d).sum(axis=-1)).max(axis=-1) * fps
    fast = step_sp[first[:, None] + np.arange(clip_len - 1)]  # (C, F - 1)
    own = np.percentile(fast, clip_q, axis=1)
    fam = np.array([f or "" for f in family]) if len(family) == n else np.full(n, "")
    ref = np.empty(n)
    for f in np.unique(fam):
        sel = fam == f
        ref[sel] = np.percentile(fast[sel], family_q)
    return np.clip(ref / np.maximum(own, 1e-6), 1.0, MAX_RATE)
