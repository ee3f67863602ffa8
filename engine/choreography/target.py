"""The warp's target for a window: T_m's predicted tempo-density and the beat tracker's beats, weighed by confidence."""

from __future__ import annotations

import numpy as np

from ..config import EngineConfig
from ..music.beattrack import BeatCue


def tempo_target(density: np.ndarray, cue: BeatCue | None, style_dist: np.ndarray, cfg: EngineConfig
                 ) -> tuple[np.ndarray, float]:
    """The warper's target for one window and the tracker's weight in it: (q (80,), w in [0, 1]).

    density: T_m's (80,); cue: the tracked beats' bump curve (same convention) and confidence;
    style_dist: (n_clips,) distances of the window's s_m to the library's clip styles. T_m's confidence
    is how close the music is to the music it was trained with: exp(-d^2 / (2 tm_domain_scale^2)), d the
    mean distance to the 16 nearest clips. "fused": q = (c_bt bumps + c_tm density) / (c_bt + c_tm);
    "tm": the density (the paper); "tracker": the bumps (the density where the tracker has no beats)."""
    d = np.asarray(density, np.float64)
    if cue is None or cfg.tempo_target == "tm":
        return d, 0.0
    bumps = np.asarray(cue.bumps, np.float64)
    if cfg.tempo_target == "tracker":
        return (bumps, 1.0) if cue.beats.size else (d, 0.0)
    n = min(16, style_dist.shape[0])
    near = float(np.partition(style_dist, n - 1)[:n].mean()) if n else np.inf
    c_tm = float(np.exp(-0.5 * (near / cfg.tm_domain_scale) ** 2))
    c_bt = float(cue.confidence) if cue.beats.size else 0.0
    if c_bt + c_tm <= 0.0:
        return d, 0.0
    w = c_bt / (c_bt + c_tm)
    return w * bumps + (1.0 - w) * d, w
