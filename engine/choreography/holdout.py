"""Leave-one-performance-out views of a clip index: the same index without some performances' clips and music."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import numpy as np

from .clipindex import ClipIndex


def performance_ids(index: ClipIndex, names: Iterable[str]) -> np.ndarray:
    """The performance indices (into ``index.names``) of ``names``; names the index lacks are skipped."""
    want = set(names)
    return np.array([p for p, n in enumerate(index.names) if n in want], np.int64)


def without_performances(index: ClipIndex, names: Iterable[str]) -> ClipIndex:
    """A copy of ``index`` without the clips of the performances ``names`` and without their music windows
    (``music_ref*``: the ``auto`` reference and the music-energy reference). Performance numbering
    (``clip_perf``, ``music_ref_perf`` into ``names``), the frames the clips are views into and the idle
    are kept. Arrays are shared where nothing
    is dropped; ValueError when no clip would be left."""
    drop = performance_ids(index, names)
    if drop.size == 0:
        return index
    keep = ~np.isin(index.clip_perf, drop)
    if not keep.any():
        raise ValueError("leaving out these performances leaves no clip")
    rk = ~np.isin(index.music_ref_perf, drop)
    ci = np.flatnonzero(keep)
    return dataclasses.replace(
        index,
        clip_first=index.clip_first[ci], style=index.style[ci], density=index.density[ci],
        mid_beats=index.mid_beats[ci], beat_cum=index.beat_cum[ci], clip_perf=index.clip_perf[ci],
        clip_start=index.clip_start[ci], genre=[index.genre[c] for c in ci], family=[index.family[c] for c in ci],
        tempo=index.tempo[ci], energy=index.energy[ci], second_speed=index.second_speed[ci],
        music_ref=index.music_ref[rk], music_ref_perf=index.music_ref_perf[rk],
        music_ref_tempo=index.music_ref_tempo[rk], music_ref_energy=index.music_ref_energy[rk],
    )
