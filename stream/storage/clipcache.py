"""The clip-index cache: everything ClipIndex.build derives from a library and its models, on disk once per pair."""

from __future__ import annotations

import hashlib
import logging
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from engine.choreography.clipindex import ClipIndex, clip_energy
from engine.choreography.idle import IdleIndex
from engine.choreography.library import Library
from engine.errors import CheckpointError
from engine.models.numpy_infer import MusicModels

from .fileio import NPZ_ERRORS, atomic_path, cache_dir
from .inference_io import file_sha256
from .model_io import STYLE_FILE, TEMPO_FILE, load_models

log = logging.getLogger(__name__)
Report = Callable[[str, str, "float | None"], None]
FEATURES_CACHE = "clipfeatures-v6"
"""The cache's version, in its key: bump it (and regenerate the shipped copy) when what it holds is computed
differently (the models' code, clip_energy, clip_max_rate, the beat counts, IdleIndex.gather or DEFAULT_IDLE,
frame_speeds, engine.motion.ground). v5: the clip speeds of the node cost's stillness term. v6: the ground lift
of every frame and the idle on the same floor."""
SHIPPED_FEATURES = "clipfeatures.npz"
"""The default models' folder ships the cache of the default library (key inside), so a first start skips it."""
_ARRAYS = ("style", "density", "music_ref", "music_ref_perf", "music_ref_tempo", "music_ref_energy", "energy",
           "beat_cum", "max_rate", "idle_joints", "idle_root", "idle_spans", "idle_perf", "frame_speed",
           "second_speed", "frame_lift")


@dataclass(frozen=True)
class ClipFeatures:
    """What ClipIndex.build derives that takes time: learned (S_d (C, 32), T_d (C, 160)) of every clip, the music
    reference (ClipIndex.music_reference), every clip's energy (C,) (clipindex.clip_energy), beat_cum (C, 161),
    max_rate (C,), the idle index (engine.choreography.idle.IdleIndex of the default IdleConfig), the clip speeds
    (ClipIndex.frame_speed (N,), second_speed (C, 8)) and the ground lift (ClipIndex.frame_lift (N,))."""

    learned: tuple[np.ndarray, np.ndarray]
    music_ref: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    energy: np.ndarray
    beat_cum: np.ndarray
    max_rate: np.ndarray
    idle: IdleIndex
    speeds: tuple[np.ndarray, np.ndarray]
    lift: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        i = self.idle
        return dict(zip(_ARRAYS, (*self.learned, *self.music_ref, self.energy, self.beat_cum, self.max_rate,
                                  i.joints, i.root, i.spans, i.perf, *self.speeds, self.lift), strict=True))

    @staticmethod
    def from_arrays(a: dict[str, np.ndarray]) -> ClipFeatures:
        return ClipFeatures((a["style"], a["density"]), (a["music_ref"], a["music_ref_perf"], a["music_ref_tempo"],
                            a["music_ref_energy"]), a["energy"], a["beat_cum"], a["max_rate"],
                            IdleIndex(a["idle_joints"], a["idle_root"], a["idle_spans"], a["idle_perf"]),
                            (a["frame_speed"], a["second_speed"]), a["frame_lift"])


def read_features(path: Path, key: str | None = None) -> ClipFeatures | None:
    """The cached features in ``path`` (when it holds ``key``, if given), or None."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if key is not None and ("key" not in z.files or bytes(z["key"]).decode() != key):
                return None
            return ClipFeatures.from_arrays({k: z[k] for k in _ARRAYS})
    except NPZ_ERRORS + (KeyError,) as exc:
        log.warning("ignoring unreadable feature cache %s (%s)", path, exc)
        return None


def write_features(path: Path, key: str, features: ClipFeatures) -> None:
    """Save ``features`` under ``key`` (atomically, compressed)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, key=np.frombuffer(key.encode(), np.uint8), **features.arrays())  # type: ignore[arg-type]


def features_key(lib: Library, lp: Path, mp: Path) -> str:
    """What the cached features depend on: the cache's version, the library's content and file, the two models."""
    h = hashlib.sha256()
    for p in (lp, mp / STYLE_FILE, mp / TEMPO_FILE):
        if not p.is_file():
            raise CheckpointError(f"{p}: missing (the clip-index cache is keyed on it; a model folder needs its "
                                  "checkpoints beside their inference exports)")
        h.update(bytes.fromhex(file_sha256(p)))  # contents, not paths or times: a fresh clone keeps its cache
    return f"{FEATURES_CACHE}-{lib.fingerprint()}-{h.hexdigest()[:20]}"


def derived_features(lib: Library, music: MusicModels, learned: tuple[np.ndarray, np.ndarray],
                     music_ref: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None) -> ClipFeatures:
    """Everything but S_d and T_d, from the library (and S_m for the music reference when not given)."""
    ref = music_ref if music_ref is not None else ClipIndex.music_reference(lib, music)
    frames, _ = lib.frames()
    energy = clip_energy(frames, lib.clip_first_frame(), lib.rates.clip_frames, lib.rates.motion_fps)
    index = ClipIndex.build(lib, music, learned, music_ref=ref, energy=energy)
    assert index.idle is not None  # build gathers it
    return ClipFeatures(learned, ref, energy, index.beat_cum, index.max_rate, index.idle,
                        (index.frame_speed, index.second_speed), index.frame_lift)


def cached_features(lib: Library, music: MusicModels, lp: Path, mp: Path, say: Report,
                    build_threads: int | None = None) -> ClipFeatures:
    """The features ClipIndex.build needs, from the cache (or the one the models' folder ships) when the library
    and model files are unchanged; else computed (S_d and T_d with torch, with progress) and cached."""
    key = features_key(lib, lp, mp)
    path = cache_dir() / f"{key}.npz"
    for where, need in ((path, None), (mp / SHIPPED_FEATURES, key)):
        if where.is_file() and (got := read_features(where, need)) is not None:
            return got
    what = "building the clip-index cache (once per library and models)"
    say(what, f"0/{lib.n_clips} clips (importing torch)", 0.0)
    bundle = load_models(mp)
    if build_threads is not None:
        sys.modules["torch"].set_num_threads(build_threads)
    learned = ClipIndex.learned_features(lib, bundle, lambda done, n: say(what, f"{done}/{n} clips", done / n))
    say(what, "the music reference (S_m of the library's music)", 1.0)
    features = derived_features(lib, music, learned)
    try:
        write_features(path, key, features)
    except OSError as exc:
        log.warning("could not write the feature cache %s (%s)", path, exc)
    return features
