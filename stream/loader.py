"""Loading a library and models from disk and building an engine from them (shared by all commands)."""

from __future__ import annotations

import logging
import time

import torch
from dataclasses import dataclass
from pathlib import Path

from engine.choreographer import Choreographer, EngineConfig
from engine.clipindex import ClipIndex
from engine.library import Library
from engine.models.bundle import ModelBundle

from .libfile import DEFAULT_LIBRARY, load_library
from .model_io import DEFAULT_MODELS, load_models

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


def load_all(library: str | Path | None = None, models: str | Path | None = None,
             inference_threads: int = 1) -> Loaded:
    """Load and cross-check; raises LibraryFormatError / CheckpointError with the file named.

    The per-clip index is computed with torch's default threads; afterwards torch uses
    ``inference_threads`` (one window per hop is latency-bound: more threads only contend)."""
    t0 = time.monotonic()
    lp = Path(library) if library else DEFAULT_LIBRARY
    mp = Path(models) if models else DEFAULT_MODELS
    lib = load_library(lp)
    bundle = load_models(mp)
    bundle.check_library(lib.skeleton, lib.rates, f"{mp} with {lp}")
    index = ClipIndex.build(lib, bundle)
    torch.set_num_threads(inference_threads)
    dt = time.monotonic() - t0
    log.info("loaded %s (%d clips) and %s in %.2f s", lp, lib.n_clips, mp, dt)
    return Loaded(lib, bundle, index, lp, mp, dt)
