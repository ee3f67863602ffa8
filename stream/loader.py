"""Loading a library and models from disk and building an engine from them (shared by all commands)."""

from __future__ import annotations

import hashlib
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from engine.choreographer import Choreographer, EngineConfig
from engine.clipindex import ClipIndex
from engine.library import Library
from engine.models.bundle import ModelBundle

from .fileio import atomic_path
from .libfile import DEFAULT_LIBRARY, load_library
from .model_io import DEFAULT_MODELS, STYLE_FILE, TEMPO_FILE, load_models

log = logging.getLogger(__name__)


@dataclass
class Loaded:
    """A library, its models and the per-clip index computed from both."""

    library: Library
    models: ModelBundle
    index: ClipIndex
    library_path: Path
    models_path: Path
    seconds: float

    def engine(self, cfg: EngineConfig) -> Choreographer:
        return Choreographer(self.index, self.models, cfg, self.library.rates)


def load_all(library: str | Path | None = None, models: str | Path | None = None, inference_threads: int = 1) -> Loaded:
    """Load and cross-check; raises LibraryFormatError / CheckpointError with the file named.

    The per-clip index is computed with torch's and BLAS's default threads; afterwards both use
    ``inference_threads`` (one window per hop is latency-bound: more threads only contend; a second
    OpenBLAS thread made the mel's (60, 1025) x (1025, 96) product 78 ms instead of 0.2 ms on a busy
    2-core machine)."""
    t0 = time.monotonic()
    lp = Path(library) if library else DEFAULT_LIBRARY
    mp = Path(models) if models else DEFAULT_MODELS
    lib = load_library(lp)
    bundle = load_models(mp)
    bundle.check_library(lib.skeleton, lib.rates, f"{mp} with {lp}")
    index = ClipIndex.build(lib, bundle, _cached_features(lib, bundle, lp, mp))
    torch.set_num_threads(inference_threads)
    limit_blas_threads(inference_threads)
    dt = time.monotonic() - t0
    log.info("loaded %s (%d clips) and %s in %.2f s", lp, lib.n_clips, mp, dt)
    return Loaded(lib, bundle, index, lp, mp, dt)


def limit_blas_threads(n: int) -> None:
    """Let numpy's and scipy's BLAS use ``n`` threads from now on (threadpoolctl comes with librosa's
    scikit-learn; without it the OS's defaults stay)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - librosa depends on scikit-learn, which depends on it
        log.debug("threadpoolctl is not installed: BLAS keeps its default threads")
        return
    threadpool_limits(limits=n, user_api="blas")


def cache_dir() -> Path:
    """Where derived per-clip features are cached ($CHOREOGRAPH_CACHE, else $XDG_CACHE_HOME/choreograph)."""
    env = os.environ.get("CHOREOGRAPH_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "choreograph"


def _file_key(*paths: Path) -> str:
    h = hashlib.sha256()
    for p in paths:
        st = p.stat()
        h.update(f"{p.resolve()}|{st.st_size}|{st.st_mtime_ns}|".encode())
    return h.hexdigest()[:20]


def _cached_features(lib: Library, bundle: ModelBundle, lp: Path, mp: Path) -> tuple[np.ndarray, np.ndarray]:
    """S_d and T_d of every clip, from the cache when the library and model files are unchanged."""
    path = cache_dir() / f"clipfeatures-{lib.fingerprint()}-{_file_key(lp, mp / STYLE_FILE, mp / TEMPO_FILE)}.npz"
    if path.is_file():
        try:
            with np.load(path) as z:
                return z["style"], z["density"]
        except (OSError, ValueError, KeyError) as exc:
            log.warning("ignoring unreadable feature cache %s (%s)", path, exc)
    style, density = ClipIndex.learned_features(lib, bundle)
    try:
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, style=style, density=density)
    except OSError as exc:
        log.warning("could not write the feature cache %s (%s)", path, exc)
    return style, density
