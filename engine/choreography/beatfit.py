"""The beat-fit node cost: how near a candidate node's warped motion beats land to the music's tracked beats."""

from __future__ import annotations

import numpy as np

from ..config import RATES, Rates
from ..music.beattrack import BeatCue


def frame_fit(cue: BeatCue, rates: Rates = RATES) -> np.ndarray | None:
    """(rates.motion_fps,) the cost of a motion beat on each frame of the window's first second (the node of this
    step: node a = t - seg.t of every active segment is that second).

    A motion beat at phase d / P from the nearest tracked beat of the window (d its distance, P the beat period)
    costs -cos(2 pi d / P), times the tracker's confidence: -1 on the beat, +1 on the off-beat, 0 on a sixteenth
    and 0 on average at a random phase. That is the phase-locking measure (the mean resultant of the beats'
    phases) as a cost. A node's cost is the sum over its motion beats, so a node with no beat costs what a node at
    a random phase does: the term does not favour slow candidates with fewer beats (a mean over a node's beats
    did: the dance slowed), and a dance in double time (a beat on every half-beat) costs nothing. (12 (d / P)^2 - 1,
    tried first, put +2 on the off-beat, so double time cost +0.5 a beat; README.) d is capped at P / 2, so a frame
    in a gap of the tracked chain longer than P costs +1. None without beats, a period or confidence (silence, a
    window the tracker has nothing for)."""
    mel_fps = rates.mel_fps
    period = float(cue.period) / mel_fps
    beats = (np.asarray(cue.beats, np.float64) - float(cue.start)) / mel_fps  # seconds into the window
    if beats.size == 0 or not period > 0 or not cue.confidence > 0:
        return None
    beats = np.concatenate([[beats[0] - period], beats, [beats[-1] + period]])  # a beat either side of the window's
    frames = np.arange(rates.motion_fps) / rates.motion_fps  # the node's frames, seconds into the window
    d = np.min(np.abs(frames[:, None] - beats[None, :]), axis=1)
    d = np.minimum(d, period / 2.0)
    return -float(cue.confidence) * np.cos(2.0 * np.pi * d / period)
