"""Performances (recorded dances with music) and the clip library built from them, in memory."""

from __future__ import annotations

import dataclasses
import hashlib
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import overload

import numpy as np

from ..config import RATES, Rates
from ..errors import InputError
from ..motion.bones import has_rig
from ..motion.canonical import CANONICAL_SKELETON, is_canonical, retarget_world
from ..motion.cleaning import DEFAULT_CLEAN, CleanConfig, CleanReport, clean_motion, floor_curve, spans_of, too_fast
from ..motion.skeleton import Skeleton
from ..music.features import FEATURES_VERSION, LogMel, MotionBeatConfig, motion_beats, music_beats, onset_strength
from .idle import DEFAULT_IDLE, IdleConfig, find_idle_spans
from .styles import BALLROOM, family_of

FAMILY_CLEAN = {BALLROOM: dataclasses.replace(DEFAULT_CLEAN, distal_speed_max=10.0)}
"""Cleaning limits per style family (engine.motion.cleaning's notes: ballroom's limbs move slower than
street dance's); a family not listed (street, or none) keeps DEFAULT_CLEAN."""


def clean_config_for(genre: str | None, source: str = "") -> CleanConfig:
    """The cleaning limits of a performance of ``genre`` from ``source`` (FAMILY_CLEAN by its family)."""
    fam = family_of(genre, source)
    return FAMILY_CLEAN.get(fam, DEFAULT_CLEAN) if fam is not None else DEFAULT_CLEAN

log = logging.getLogger(__name__)

FORMAT_VERSION = 4  # 2: floor at y = 0, glitches repaired or their clips left out, cleaning report
# 3: every source retargeted onto the canonical rig (engine.motion.canonical); per-performance tempo of
#    motion-only performances (AIST++ track tempo)
# 4: the idle stretches (engine.choreography.idle: calm standing motion, found at build)
DEFAULT_BEAT_CONFIG = MotionBeatConfig()


@dataclass
class Performance:
    """One recorded dance at the canonical motion rate, with its music when it has some.

    joints: (T, J, 3) metres, y up, relative to the root trajectory.
    root: (T, 3) metres, y up, the root trajectory.
    audio: (N,) float32 mono at rates.sample_rate, sample 0 at motion frame 0, or None.
    cleaning: what :func:`clean_performance` did (None: taken as recorded).
    tempo_bpm: the tempo the dance was made to when it is known without its music (AIST++: the track's).
    """

    name: str
    skeleton: Skeleton
    joints: np.ndarray
    root: np.ndarray
    audio: np.ndarray | None
    genre: str | None
    source: str
    credit: str
    cleaning: CleanReport | None = None
    tempo_bpm: float | None = None

    @property
    def n_frames(self) -> int:
        return int(self.joints.shape[0])

    def world(self) -> np.ndarray:
        """(T, J, 3) world positions in metres."""
        return self.joints + self.root[:, None, :]


@dataclass
class Library:
    """The clip library: per-performance arrays plus an index of 8-second clips (1-second stride).

    Per performance p (frames at rates.motion_fps, mel at rates.mel_fps):
      joints[p]: (T_p, J, 3) float32 metres root-relative; root[p]: (T_p, 3) float32 metres;
      mel[p]: (T_p * 3, 96) float32 dB or None (read from a file: a QuantizedMel); onset[p]: (T_p * 3,) float32 or
      None (None exactly where mel is: ``has_music``);
      music_beats[p]: (B,) seconds; motion_beats[p]: (B',) frame indices.
    Clips: clip_perf (C,) int, clip_start (C,) int seconds, clip_mid_beats (C,) int (motion beats in
    the middle 4 s), clip_has_music (C,) bool. cleaning: per performance name, what import cleaning did
    (floor, repairs) and how many clips the build left out for impossible motion. idle_spans (S, 3) int64:
    [performance, start frame, end frame) of every calm standing stretch (engine.choreography.idle).
    """

    skeleton: Skeleton
    rates: Rates
    names: list[str]
    genres: list[str | None]
    sources: list[str]
    credits: list[str]
    joints: list[np.ndarray]
    root: list[np.ndarray]
    mel: Sequence[np.ndarray | None]
    onset: list[np.ndarray | None]
    tempo: list[float]
    music_beats: list[np.ndarray]
    motion_beats: list[np.ndarray]
    clip_perf: np.ndarray
    clip_start: np.ndarray
    clip_mid_beats: np.ndarray
    beat_config: MotionBeatConfig = field(default_factory=MotionBeatConfig)
    cleaning: dict[str, CleanReport] = field(default_factory=dict)
    idle_spans: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))

    # ------------------------------------------------------------------ views
    @property
    def n_clips(self) -> int:
        return int(self.clip_perf.shape[0])

    def has_music(self, p: int) -> bool:
        """Whether performance p has music (asked of its onsets: a QuantizedMel stays quantized)."""
        return self.onset[p] is not None

    @property
    def clip_has_music(self) -> np.ndarray:
        return np.array([self.onset[p] is not None for p in self.clip_perf], dtype=bool)

    @property
    def genre_names(self) -> list[str]:
        return sorted({g for g in self.genres if g})

    def clip_genre(self) -> list[str | None]:
        return [self.genres[p] for p in self.clip_perf]

    def minutes(self) -> float:
        return sum(j.shape[0] for j in self.joints) / self.rates.motion_fps / 60.0

    def clip_motion(self, c: int) -> tuple[np.ndarray, np.ndarray]:
        """(joints (160, J, 3), root (160, 3)) of clip c, float32 metres."""
        p, s = int(self.clip_perf[c]), int(self.clip_start[c]) * self.rates.motion_fps
        n = self.rates.clip_frames
        return self.joints[p][s: s + n], self.root[p][s: s + n]

    def clip_mel(self, c: int) -> np.ndarray:
        """(480, 96) dB of clip c. Raises InputError for a clip without music."""
        p, s = int(self.clip_perf[c]), int(self.clip_start[c]) * self.rates.mel_fps
        mel = self.mel[p]
        if mel is None:
            raise InputError(f"clip {c} ({self.names[p]}) has no music")
        return mel[s: s + self.rates.clip_mel]

    def clip_motion_beats(self, c: int) -> np.ndarray:
        """Motion beats of clip c as frame indices relative to the clip start."""
        p, s = int(self.clip_perf[c]), int(self.clip_start[c]) * self.rates.motion_fps
        b = self.motion_beats[p]
        b = b[(b >= s) & (b < s + self.rates.clip_frames)]
        return b - s

    def clip_music_beats(self, c: int) -> np.ndarray:
        """Music beats of clip c in seconds relative to the clip start."""
        p, s = int(self.clip_perf[c]), float(self.clip_start[c])
        b = self.music_beats[p]
        b = b[(b >= s) & (b < s + self.rates.clip_seconds)]
        return b - s

    def frames(self) -> tuple[np.ndarray, np.ndarray]:
        """(joints (N, J, 3), root (N, 3)) float32: every performance's frames, one after the other. No copy for a
        library read from its file (its performances are consecutive views of one array); else concatenated."""
        return _joined(self.joints), _joined(self.root)

    def clip_first_frame(self) -> np.ndarray:
        """(C,) int64 each clip's first frame in ``frames()``."""
        offsets = np.concatenate([[0], np.cumsum([j.shape[0] for j in self.joints])])[:-1].astype(np.int64)
        return offsets[self.clip_perf] + self.clip_start * self.rates.motion_fps

    def clip_batch(self, clips: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(joints (n, 160, J, 3), root (n, 160, 3)) float32 of the clips ``clips`` (n,) (a copy)."""
        joints, root = self.frames()
        i = self.clip_first_frame()[np.asarray(clips, np.int64)][:, None] + np.arange(self.rates.clip_frames)
        return joints[i].astype(np.float32, copy=False), root[i].astype(np.float32, copy=False)

    def all_clip_motion(self) -> np.ndarray:
        """(C, 160, J, 3) float32 root-relative joints of every clip (a copy: 300 MB for the default library)."""
        return self.clip_batch(np.arange(self.n_clips))[0]

    def fingerprint(self) -> str:
        """Short hash of the library's content (names, clip index, motion and root), for checkpoints and caches."""
        h = hashlib.sha256()
        h.update(f"features-v{FEATURES_VERSION}|".encode())
        h.update("|".join(self.names).encode())
        h.update(self.clip_perf.tobytes())
        h.update(self.clip_start.tobytes())
        for j in self.joints:
            h.update(np.ascontiguousarray(j[::97]).astype(np.float16).tobytes())
        for r in self.root:
            h.update(np.ascontiguousarray(r[::97]).astype(np.float16).tobytes())
        return h.hexdigest()[:16]


class QuantizedMel(Sequence["np.ndarray | None"]):
    """Every performance's mel (T_p * 3, 96) float32 dB, held as it is stored (``q`` (M, 96) uint8 steps; ``spans``
    [a, b) rows of q per performance, None for one without music) and dequantized, all at once, when one is first
    read: a server that never reads the library's music holds 15 MB of it, not 59 MB."""

    def __init__(self, q: np.ndarray, spans: Sequence[tuple[int, int] | None],
                 dequantize: Callable[[np.ndarray], np.ndarray]) -> None:
        self._q: np.ndarray | None = q
        self._spans = list(spans)
        self._dequantize = dequantize
        self._mel: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self._spans)

    @overload
    def __getitem__(self, i: int) -> np.ndarray | None: ...

    @overload
    def __getitem__(self, i: slice) -> list[np.ndarray | None]: ...

    def __getitem__(self, i: int | slice) -> np.ndarray | None | list[np.ndarray | None]:
        if isinstance(i, slice):
            return [self[j] for j in range(len(self))[i]]
        span = self._spans[i]
        if span is None:
            return None
        if self._mel is None:
            assert self._q is not None
            self._mel, self._q = self._dequantize(self._q), None
        return self._mel[span[0]: span[1]]


def _joined(parts: Sequence[np.ndarray]) -> np.ndarray:
    """The parts (each (T_p, ...)) as one array: their common base when they are consecutive C-contiguous views
    of it, in order (no copy), else ``np.concatenate``."""
    if not parts:
        return np.concatenate(parts)
    base = parts[0].base
    if isinstance(base, np.ndarray) and base.flags.c_contiguous and base.shape[1:] == parts[0].shape[1:] \
            and base.dtype == parts[0].dtype and base.shape[0] == sum(p.shape[0] for p in parts):
        at = int(base.__array_interface__["data"][0])
        for p in parts:
            if p.base is not base or not p.flags.c_contiguous or int(p.__array_interface__["data"][0]) != at:
                break
            at += p.nbytes
        else:
            return base
    return np.concatenate(parts)


def clip_starts(n_frames: int, rates: Rates = RATES) -> np.ndarray:
    """Start seconds of every full 8-second window with a 1-second stride in n_frames of motion."""
    n_sec = n_frames // rates.motion_fps
    last = n_sec - rates.clip_seconds
    if last < 0:
        return np.zeros(0, np.int64)
    return np.arange(0, last + 1, rates.clip_stride_seconds, dtype=np.int64)


def clean_performance(perf: Performance, rates: Rates = RATES, cfg: CleanConfig | None = None,
                      canonical: bool = True) -> Performance:
    """The performance on one floor (y = 0) with its short glitches repaired (engine.motion.cleaning), then,
    when its skeleton has the humanoid's joints and ``canonical``, retargeted onto the canonical rig
    (:func:`to_canonical`); a copy whose ``cleaning`` reports what was done and which frames are impossible
    motion left as recorded. ``cfg``: the limits (None: its family's, ``clean_config_for``). Every importer
    ends with this."""
    cfg = cfg or clean_config_for(perf.genre, perf.source)
    joints, root, report = clean_motion(perf.joints, perf.root, rates.motion_fps, cfg, perf.skeleton.parents)
    log.info("%s: floor %+.3f m (%+.3f..%+.3f), %d frames repaired, %d frames of impossible motion",
             perf.name, report.floor_offset_m, report.floor_min_m, report.floor_max_m, report.frames_repaired,
             report.bad_frames)
    out = dataclasses.replace(perf, joints=joints, root=root, cleaning=report)
    if canonical and has_rig(perf.skeleton) and not is_canonical(perf.skeleton):
        out = to_canonical(out, rates, cfg)
    return out


def to_canonical(perf: Performance, rates: Rates = RATES, cfg: CleanConfig = DEFAULT_CLEAN) -> Performance:
    """The performance retargeted onto the canonical rig (engine.motion.canonical.retarget_world: its own
    rotations on the fixed bone lengths), its floor put at y = 0 again (the canonical feet differ from the
    dancer's). Needs a skeleton with the humanoid's joint names; a copy on CANONICAL_SKELETON."""
    world = perf.world()
    order = [perf.skeleton.index(n) for n in CANONICAL_SKELETON.joint_names]
    out, _ = retarget_world(world[:, order], floor_y=0.0)
    bad = perf.cleaning.bad_mask(perf.n_frames) if perf.cleaning is not None else None
    floor, _ = floor_curve(out, rates.motion_fps, cfg, exclude=bad)
    pelvis = CANONICAL_SKELETON.root
    root = out[:, pelvis].copy()
    root[:, 1] -= floor
    joints = out - out[:, pelvis][:, None, :]
    report = perf.cleaning
    if report is not None:
        # the canonical limbs are not the dancer's: frames now faster than the family's limits are impossible too
        fast = too_fast(root[:, None, :] + joints, rates.motion_fps, cfg, CANONICAL_SKELETON.parents)
        before = report.bad_mask(perf.n_frames)
        report = dataclasses.replace(report, floor_offset_m=report.floor_offset_m + float(floor.mean()),
                                     bad_spans=spans_of(before | fast))
        if (fast & ~before).any():
            log.info("%s: %d more frames of impossible motion on the canonical rig", perf.name,
                     int((fast & ~before).sum()))
    log.info("%s: retargeted onto the canonical rig (floor moved %+.3f m)", perf.name, float(floor.mean()))
    return dataclasses.replace(perf, skeleton=CANONICAL_SKELETON, joints=joints, root=root, cleaning=report)


def clean_clip_starts(starts: np.ndarray, bad: np.ndarray, rates: Rates = RATES) -> np.ndarray:
    """The clip starts (seconds) whose 8-s clip holds no bad frame; bad: (T,) bool per motion frame."""
    if starts.size == 0 or not bad.any():
        return starts
    cum = np.concatenate([[0], np.cumsum(bad)])
    lo = starts * rates.motion_fps
    hi = np.minimum(lo + rates.clip_frames, bad.shape[0])
    return starts[cum[hi] - cum[lo] == 0]


def check_performance(perf: Performance, rates: Rates = RATES) -> None:
    """Raise InputError (naming the performance) for NaN, wrong shapes or audio shorter than motion."""
    j, r = perf.joints, perf.root
    if j.ndim != 3 or j.shape[1:] != (perf.skeleton.n_joints, 3):
        raise InputError(f"{perf.name}: joints have shape {j.shape}, expected (T, {perf.skeleton.n_joints}, 3)")
    if r.shape != (j.shape[0], 3):
        raise InputError(f"{perf.name}: root has shape {r.shape}, expected ({j.shape[0]}, 3)")
    if not (np.isfinite(j).all() and np.isfinite(r).all()):
        bad = int(np.argmax(~np.isfinite(j).all(axis=(1, 2)) | ~np.isfinite(r).all(axis=1)))
        raise InputError(f"{perf.name}: motion has NaN/Inf values (first at frame {bad})")
    if perf.audio is not None:
        need = int(np.ceil(perf.n_frames / rates.motion_fps * rates.sample_rate))
        if perf.audio.shape[0] < need:
            raise InputError(f"{perf.name}: audio is {perf.audio.shape[0] / rates.sample_rate:.2f} s, "
                             f"shorter than the motion ({perf.n_frames / rates.motion_fps:.2f} s)")
        if not np.isfinite(perf.audio).all():
            raise InputError(f"{perf.name}: audio has NaN/Inf samples")


def build_library(perfs: Sequence[Performance], rates: Rates = RATES,
                  beat_config: MotionBeatConfig = DEFAULT_BEAT_CONFIG,
                  progress: Callable[[int, int, str], None] | None = None) -> Library:
    """Cut performances into clips and precompute their features.

    All performances must share one skeleton and have distinct names. A performance shorter than one clip is
    skipped with a warning; InputError if none is left. Clips holding a frame that the performance's cleaning report
    marks as impossible motion are left out (the performance is kept, for its other clips).
    """
    if not perfs:
        raise InputError("no performances to build a library from")
    skel = perfs[0].skeleton
    for other in perfs:
        if other.skeleton != skel:
            raise InputError(f"{other.name}: skeleton {other.skeleton.name} differs from {skel.name}; "
                             "build one library per skeleton")
    seen: dict[str, int] = {}
    for i, perf in enumerate(perfs):  # names key the cleaning reports, the split and the training's lookups
        if perf.name in seen:
            raise InputError(f"two performances are named {perf.name!r} (sources {seen[perf.name] + 1} and {i + 1}, "
                             "e.g. take.bvh in two folders): rename one")
        seen[perf.name] = i
    logmel = LogMel(rates)
    mels: list[np.ndarray | None] = []
    lib = Library(skeleton=skel, rates=rates, names=[], genres=[], sources=[], credits=[], joints=[], root=[],
                  mel=mels, onset=[], tempo=[], music_beats=[], motion_beats=[],
                  clip_perf=np.zeros(0, np.int64), clip_start=np.zeros(0, np.int64),
                  clip_mid_beats=np.zeros(0, np.int64), beat_config=beat_config)
    cp: list[np.ndarray] = []
    cs: list[np.ndarray] = []
    cb: list[np.ndarray] = []
    for i, perf in enumerate(perfs):
        if progress:
            progress(i, len(perfs), perf.name)
        check_performance(perf, rates)
        starts = clip_starts(perf.n_frames, rates)
        if starts.size == 0:
            log.warning("%s: %.1f s is shorter than one %d-s clip; skipped", perf.name,
                        perf.n_frames / rates.motion_fps, rates.clip_seconds)
            continue
        # keep whole seconds only, so mel and motion cover the same span exactly
        n_sec = perf.n_frames // rates.motion_fps
        t = n_sec * rates.motion_fps
        if perf.cleaning is not None:
            kept = clean_clip_starts(starts, perf.cleaning.bad_mask(perf.n_frames)[:t], rates)
            if kept.size < starts.size:
                log.warning("%s: %d of %d clips left out (impossible motion in %d frames)", perf.name,
                            starts.size - kept.size, starts.size, perf.cleaning.bad_frames)
            lib.cleaning[perf.name] = dataclasses.replace(perf.cleaning, clips_left_out=int(starts.size - kept.size))
            starts = kept
        joints = perf.joints[:t].astype(np.float32)
        root = perf.root[:t].astype(np.float32)
        mel = onset = None
        tempo, mbeats = float(perf.tempo_bpm or 0.0), np.zeros(0)
        if perf.audio is not None:
            # half a window of the audio that follows, where there is some, so the last frames see
            # the real continuation (as a live stream would) rather than zero padding
            audio = perf.audio[: n_sec * rates.sample_rate + rates.n_fft // 2]
            mel = logmel.offline(audio)[: n_sec * rates.mel_fps]
            onset = onset_strength(mel, rates)
            tempo, mbeats = music_beats(onset, rates)
        dbeats = motion_beats(joints + root[:, None, :], rates.motion_fps, beat_config)
        p = len(lib.names)
        lib.names.append(perf.name)
        lib.genres.append(perf.genre)
        lib.sources.append(perf.source)
        lib.credits.append(perf.credit)
        lib.joints.append(joints)
        lib.root.append(root)
        mels.append(mel)
        lib.onset.append(onset)
        lib.tempo.append(tempo)
        lib.music_beats.append(mbeats)
        lib.motion_beats.append(dbeats)
        cp.append(np.full(starts.shape, p, np.int64))
        cs.append(starts)
        lo = (starts + rates.window_seconds // 2) * rates.motion_fps
        hi = lo + rates.window_frames
        cb.append(np.searchsorted(dbeats, hi) - np.searchsorted(dbeats, lo))
    if progress:
        progress(len(perfs), len(perfs), "done")
    if not cp or not sum(c.size for c in cp):
        raise InputError("no performance is long enough for one clip (of clean motion)")
    lib.clip_perf = np.concatenate(cp)
    lib.clip_start = np.concatenate(cs)
    lib.clip_mid_beats = np.concatenate(cb).astype(np.int64)
    lib.idle_spans = library_idle_spans(lib)
    return lib


def library_idle_spans(lib: Library, cfg: IdleConfig = DEFAULT_IDLE) -> np.ndarray:
    """(S, 3) int64 [performance, start, end) of the calm standing stretches of every performance (frames
    that cleaning marked as impossible motion excluded)."""
    fps = lib.rates.motion_fps
    rows = []
    for p, name in enumerate(lib.names):
        world = lib.joints[p] + lib.root[p][:, None, :]
        report = lib.cleaning.get(name)
        bad = report.bad_mask(world.shape[0]) if report is not None else None
        for a, b in find_idle_spans(world, lib.skeleton, fps, cfg, bad):
            rows.append((p, int(a), int(b)))
    spans = np.array(rows, np.int64).reshape(-1, 3)
    log.info("%d idle stretches, %.1f s of calm standing motion", spans.shape[0],
             float((spans[:, 2] - spans[:, 1]).sum()) / fps if spans.size else 0.0)
    return spans
