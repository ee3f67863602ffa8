"""Loading a library and models from disk and building an engine from them (shared by all commands)."""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from engine.choreography.choreographer import Choreographer, EngineConfig
from engine.choreography.clipindex import ClipIndex
from engine.choreography.library import Library
from engine.models.listen import ListenerModel
from engine.models.numpy_infer import MusicModels
from engine.models.style_heads import StyleHeads
from engine.motion.bones import Rig, has_rig
from engine.motion.canonical import is_canonical, rig_for

from .clipcache import cached_features
from .libfile import DEFAULT_LIBRARY, load_library
from .model_io import DEFAULT_MODELS, load_listener, load_models, load_music_models, load_style_heads

if TYPE_CHECKING:
    from engine.models.bundle import ModelBundle

log = logging.getLogger(__name__)
Report = Callable[[str, str, "float | None"], None]
"""``report(phase, detail, fraction)``: what loading is doing now (fraction 0..1 when known)."""


@dataclass
class Loaded:
    """A library, its models (the music side for numpy inference: what serving and ``dance`` run) and the per-clip
    index computed from both; ``bundle`` loads every module with torch when something needs the motion side."""

    library: Library
    models: MusicModels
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
    def bundle(self) -> ModelBundle:
        """All the models with torch (S_d, T_d and T'_d too: evaluation, clip indexes), loaded on first use."""
        return load_models(self.models_path)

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

    The models are read from their inference exports (numpy; stream.storage.inference_io): torch is imported only
    when an export or the clip-index cache has to be built. ``report`` hears each step (the clip-index cache, built
    once per library and models, with progress); ``build_threads``: torch's threads for building it (None: torch's
    default; 1 when another process compiles the kernels beside it: two threads on a busy core took 46 s where one
    took 21 s); ``read``: the library already read from ``library`` (``choreograph serve`` reads it while the
    engine imports).

    Afterwards BLAS uses ``inference_threads`` (one window per hop is latency-bound: more threads only contend; a
    second OpenBLAS thread made the mel's (60, 1025) x (1025, 96) product 78 ms instead of 0.2 ms on a busy
    2-core machine)."""
    t0 = time.monotonic()
    lp = Path(library) if library else DEFAULT_LIBRARY
    mp = Path(models) if models else DEFAULT_MODELS
    say: Report = report or (lambda phase, detail, fraction: None)
    say("loading the library and models", f"{lp.name}, {mp.name}", None)
    lib = read if read is not None else load_library(lp)
    music = load_music_models(mp)
    listener = load_listener(mp) if with_listener else None
    heads = checked_heads(load_style_heads(mp), music, mp)
    music.check_library(lib.skeleton, lib.rates, f"{mp} with {lp}")
    f = cached_features(lib, music, lp, mp, say, build_threads)
    index = ClipIndex.build(lib, music, f.learned, music_ref=f.music_ref, energy=f.energy, beat_cum=f.beat_cum,
                            max_rate=f.max_rate, idle=f.idle, speeds=f.speeds, lift=f.lift)
    limit_blas_threads(inference_threads)
    if "torch" in sys.modules:  # it built an export or the cache
        sys.modules["torch"].set_num_threads(inference_threads)
    release_freed_memory()
    dt = time.monotonic() - t0
    log.info("loaded %s (%d clips) and %s in %.2f s", lp, lib.n_clips, mp, dt)
    return Loaded(lib, music, index, lp, mp, dt, listener, heads)


def checked_heads(heads: StyleHeads | None, music: MusicModels, where: Path) -> StyleHeads | None:
    """The style heads if they were fit on this S_m's outputs; otherwise None and a warning (``auto`` then
    decides the family from the S_m distance: refit them with ``choreograph train-style``)."""
    if heads is None:
        return None
    if heads.s_m_digest != music.s_m_digest:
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
