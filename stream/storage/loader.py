"""Loading a library and models from disk and building an engine from them (shared by all commands)."""

from __future__ import annotations

import ctypes
import ctypes.util
import hashlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from engine.choreography.choreographer import Choreographer, EngineConfig
from engine.choreography.clipindex import ClipIndex, clip_energy
from engine.choreography.library import Library
from engine.models.bundle import ModelBundle
from engine.models.listen import ListenerModel
from engine.models.style_heads import StyleHeads, style_digest
from engine.motion.bones import Rig, has_rig
from engine.motion.canonical import is_canonical, rig_for

from .fileio import atomic_path, cache_dir
from .libfile import DEFAULT_LIBRARY, load_library
from .model_io import DEFAULT_MODELS, STYLE_FILE, TEMPO_FILE, load_listener, load_models, load_style_heads

log = logging.getLogger(__name__)
Report = Callable[[str, str, "float | None"], None]
"""``report(phase, detail, fraction)``: what loading is doing now (fraction 0..1 when known)."""


@dataclass
class Loaded:
    """A library, its models and the per-clip index computed from both."""

    library: Library
    models: ModelBundle
    index: ClipIndex
    library_path: Path
    models_path: Path
    seconds: float
    listener: ListenerModel | None = None  # what tells music from speech and quiet (None: always dance)
    heads: StyleHeads | None = None  # the music's style heads: the family and ballroom genre of auto (None: none)

    def choreographer(self, cfg: EngineConfig) -> Choreographer:
        """A Choreographer (it chooses and blends one node per second) over this index and models, set by ``cfg``."""
        return Choreographer(self.index, self.models, cfg, self.library.rates, heads=self.heads)

    @cached_property
    def rig(self) -> Rig | None:
        """The bone rig of the library's skeleton, worked out once (engine.motion.canonical.rig_for: the canonical
        rig for a canonical library, else a rest pose from every 10th world frame), or None when it cannot be
        mapped (poses then go out without bone rotations)."""
        lib = self.library
        sk = lib.skeleton
        if not is_canonical(sk) and not has_rig(sk):
            log.warning("skeleton %s has no Dance with Melody joint names: poses go out without bone rotations",
                        sk.name)
            return None
        world = None if is_canonical(sk) else np.concatenate(
            [j[::10] + r[::10, None, :] for j, r in zip(lib.joints, lib.root, strict=True)])
        return rig_for(sk, world)  # world poses: the rig's floor_y is where the feet stand


def load_all(library: str | Path | None = None, models: str | Path | None = None, inference_threads: int = 1,
             report: Report | None = None, build_threads: int | None = None, read: Library | None = None,
             with_listener: bool = True) -> Loaded:
    """Load and cross-check; raises LibraryFormatError / CheckpointError with the file named.

    ``report`` hears each step (the clip-index cache, built once per library and models, with progress);
    ``build_threads``: torch's threads for building it (None: torch's default; 1 when another process
    compiles the kernels beside it: two threads on a busy core took 46 s where one took 21 s); ``read``: the
    library already read from ``library`` (``choreograph serve`` reads it while torch imports).

    The per-clip index is computed with torch's and BLAS's default threads; afterwards both use
    ``inference_threads`` (one window per hop is latency-bound: more threads only contend; a second
    OpenBLAS thread made the mel's (60, 1025) x (1025, 96) product 78 ms instead of 0.2 ms on a busy
    2-core machine)."""
    t0 = time.monotonic()
    lp = Path(library) if library else DEFAULT_LIBRARY
    mp = Path(models) if models else DEFAULT_MODELS
    say: Report = report or (lambda phase, detail, fraction: None)
    say("loading the library and models", f"{lp.name}, {mp.name}", None)
    lib = read if read is not None else load_library(lp)
    bundle = load_models(mp)
    listener = load_listener(mp) if with_listener else None
    heads = checked_heads(load_style_heads(mp), bundle, mp)
    bundle.check_library(lib.skeleton, lib.rates, f"{mp} with {lp}")
    if build_threads is not None:
        torch.set_num_threads(build_threads)
    learned, music_ref, energy = _cached_features(lib, bundle, lp, mp, say)
    index = ClipIndex.build(lib, bundle, learned, music_ref=music_ref, energy=energy)
    torch.set_num_threads(inference_threads)
    limit_blas_threads(inference_threads)
    release_freed_memory()
    dt = time.monotonic() - t0
    log.info("loaded %s (%d clips) and %s in %.2f s", lp, lib.n_clips, mp, dt)
    return Loaded(lib, bundle, index, lp, mp, dt, listener, heads)


def checked_heads(heads: StyleHeads | None, bundle: ModelBundle, where: Path) -> StyleHeads | None:
    """The style heads if they were fit on this S_m's outputs; otherwise None and a warning (``auto`` then
    decides the family from the S_m distance: refit them with ``choreograph train-style``)."""
    if heads is None:
        return None
    if heads.s_m_digest != style_digest(bundle.music_style):
        log.warning("%s: the style heads were fit on another S_m (retrained models?): auto decides the family from "
                    "the S_m distance; refit them with `choreograph train-style --models %s`", where, where)
        return None
    return heads


def release_freed_memory() -> None:
    """Give the memory that loading freed back to the OS (glibc's ``malloc_trim``: freed temporaries below its
    mmap threshold otherwise stay resident; 17-30 MB after a load). Nothing elsewhere."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return
    trim(0)


def limit_blas_threads(n: int) -> None:
    """Let numpy's and scipy's BLAS use ``n`` threads from now on (threadpoolctl comes with librosa's
    scikit-learn; without it the OS's defaults stay)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - librosa depends on scikit-learn, which depends on it
        log.debug("threadpoolctl is not installed: BLAS keeps its default threads")
        return
    threadpool_limits(limits=n, user_api="blas")


def _file_key(*paths: Path) -> str:
    """A hash of the files' contents (not their paths or times: a copied or freshly cloned tree keeps its cache)."""
    h = hashlib.sha256()
    for p in paths:
        with open(p, "rb") as f:
            h.update(hashlib.file_digest(f, "sha256").digest())
    return h.hexdigest()[:20]


Features = tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""((S_d, T_d) of every clip, the music reference (ClipIndex.music_reference), every clip's energy
(clipindex.clip_energy)): what ClipIndex.build derives from the library and models that takes time."""
FEATURES_CACHE = "clipfeatures-v3"
SHIPPED_FEATURES = "clipfeatures.npz"
"""The default models' folder ships the cache of the default library (key inside), so a first start skips it."""


def _read_features(path: Path, key: str | None = None) -> Features | None:
    """The cached features in ``path`` (when it holds ``key``, if given), or None."""
    try:
        with np.load(path) as z:
            if key is not None and ("key" not in z.files or bytes(z["key"]).decode() != key):
                return None
            return ((z["style"], z["density"]), (z["music_ref"], z["music_ref_perf"], z["music_ref_tempo"],
                                                 z["music_ref_energy"]), z["energy"])
    except (OSError, ValueError, KeyError) as exc:
        log.warning("ignoring unreadable feature cache %s (%s)", path, exc)
        return None


def write_features(path: Path, key: str, features: Features) -> None:
    """Save ``features`` under ``key`` (atomically, compressed)."""
    (style, density), ref, energy = features
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, key=np.frombuffer(key.encode(), np.uint8), style=style, density=density,
                            music_ref=ref[0], music_ref_perf=ref[1], music_ref_tempo=ref[2], music_ref_energy=ref[3],
                            energy=energy)


def features_key(lib: Library, lp: Path, mp: Path) -> str:
    """What the cached features depend on: the cache's version, the library's content and file, the two models."""
    return f"{FEATURES_CACHE}-{lib.fingerprint()}-{_file_key(lp, mp / STYLE_FILE, mp / TEMPO_FILE)}"


def _cached_features(lib: Library, bundle: ModelBundle, lp: Path, mp: Path, say: Report) -> Features:
    """The features ClipIndex.build needs, from the cache (or the one the models' folder ships) when the library
    and model files are unchanged; else computed (with progress) and cached."""
    key = features_key(lib, lp, mp)
    path = cache_dir() / f"{key}.npz"
    for where, need in ((path, None), (mp / SHIPPED_FEATURES, key)):
        if where.is_file() and (got := _read_features(where, need)) is not None:
            return got
    what = "building the clip-index cache (once per library and models)"
    say(what, f"0/{lib.n_clips} clips", 0.0)
    learned = ClipIndex.learned_features(lib, bundle, lambda done, n: say(what, f"{done}/{n} clips", done / n))
    say(what, "the music reference (S_m of the library's music)", 1.0)
    ref = ClipIndex.music_reference(lib, bundle)
    frames, _ = lib.frames()
    features = (learned, ref, clip_energy(frames, lib.clip_first_frame(), lib.rates.clip_frames, lib.rates.motion_fps))
    try:
        write_features(path, key, features)
    except OSError as exc:
        log.warning("could not write the feature cache %s (%s)", path, exc)
    return features
