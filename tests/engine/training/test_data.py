"""Training windows: never across the frames cleaning marked as impossible motion."""

from __future__ import annotations

import dataclasses

import numpy as np

from engine.motion.cleaning import CleanReport
from engine.training.data import WindowSampler, compute_norm


def test_windows_skip_the_frames_cleaning_left_out(tiny_library) -> None:
    p = 0
    name = tiny_library.names[p]
    t = tiny_library.joints[p].shape[0]
    bad = [(200, 230), (t - 300, t - 250)]
    base = tiny_library.cleaning.get(name) or CleanReport(0.0, 0.0, 0.0, 0)
    lib = dataclasses.replace(tiny_library, cleaning={**tiny_library.cleaning,
                                                      name: dataclasses.replace(base, bad_spans=bad)})
    norm = compute_norm(lib, [p])
    sampler = WindowSampler(lib, [p], norm, with_music=False)
    rng = np.random.default_rng(0)
    mask = lib.cleaning[name].bad_mask(t)
    for frames in (lib.rates.clip_frames, lib.rates.window_frames):
        for _ in range(20):
            joints, _, _, _ = sampler.sample(rng, 8, frames, augment=False)
            for w in joints:
                # find the window by its frames: it is one of the clean starts
                starts = [s for s in range(t - frames + 1) if np.array_equal(lib.joints[p][s: s + frames], w)]
                assert starts and not mask[starts[0]: starts[0] + frames].any()
