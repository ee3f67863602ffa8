"""The nodes of one stream as they are chosen, sampled at any output frame rate (interpolated, never timed)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ..config import RATES, Rates
from ..motion.bones import nlerp
from .dance import frame_node, n_output_frames
from .live import NodeFrames


def node_first_frame(t: int, fps: int) -> int:
    """The first output frame at ``fps`` of node ``t`` (frame_node's inverse: node t plays [t, t + 1) s)."""
    return t * fps


class Timeline:
    """The nodes of one stream as they are chosen, sampled at any of the output frame rates.

    Frame i at rate f is music time i / f. At 20 fps it is the engine's frame exactly; at 30 and 60 it is
    interpolated between the node's 20-fps frames, and past a node's last frame extrapolated from its last
    two (the next node may not exist yet at low latency), so the output never depends on timing.

    Every change calls ``on_change`` (when given): the server's pacers wait for it.
    """

    def __init__(self, rates: Rates = RATES, on_change: Callable[[], None] | None = None) -> None:
        self.rates = rates
        self.on_change = on_change
        self.nodes: dict[int, NodeFrames] = {}
        self.duration_s: float | None = None  # the stream's length once its audio ended
        self.expected_s: float | None = None  # the length the source announced (a file's), if any
        self.complete = False  # every node of the stream has been chosen

    def add(self, node: NodeFrames) -> None:
        self.nodes[node.t] = node
        self._changed()

    def expect(self, duration_s: float) -> None:
        """The source knows the stream's length in advance: no frame past it is sent."""
        self.expected_s = duration_s
        self._changed()

    def end(self, duration_s: float) -> None:
        """The audio ended after ``duration_s`` seconds."""
        self.duration_s = duration_s
        self._changed()

    def finish(self) -> None:
        """The engine chose the stream's last node."""
        self.complete = True
        self._changed()

    def _changed(self) -> None:
        if self.on_change is not None:
            self.on_change()

    def n_frames(self, fps: int) -> int | None:
        """Frames of the stream at ``fps`` (the length of `choreograph dance`), once known.

        Before the audio ends that is only known when the source announced it. At low latency a
        stream that ends unannounced (a microphone, a publisher without a length) may have sent up to
        the music clock's lead of frames past its end."""
        d = self.duration_s if self.duration_s is not None else self.expected_s
        return None if d is None else n_output_frames(d, fps)

    def sample(self, i: int, fps: int) -> tuple[np.ndarray, bool]:
        """(J, 3) positions of frame i at fps, and whether a motion beat falls on it (node must exist)."""
        n = self.rates.motion_fps
        j0, rem = divmod(i * n, fps)
        node = self.nodes[frame_node(i, fps, self.rates)]
        k = j0 % n
        w = node.world
        if rem == 0:
            pos = w[k]
        else:
            frac = rem / fps
            nxt = w[k + 1] if k + 1 < n else w[k] + (w[k] - w[k - 1])
            pos = (w[k] * (1.0 - frac) + nxt * frac).astype(np.float32)
        beat = bool(j0 * fps > (i - 1) * n and np.any(node.beats == k))
        return pos, beat

    def frame(self, i: int, fps: int) -> tuple[np.ndarray, bool, np.ndarray | None, bool]:
        """Frame i at fps: positions and motion beat as ``sample``, the local bone rotations (B, 4)
        interpolated the same way (normalised lerp of the node's 20-fps quaternions; None without a
        rig), and whether a music beat falls on it (the frame whose span [i / fps, (i + 1) / fps) holds it)."""
        pos, beat = self.sample(i, fps)
        n = self.rates.motion_fps
        j0, rem = divmod(i * n, fps)
        node = self.nodes[frame_node(i, fps, self.rates)]
        k = j0 % n
        rot = node.rotations
        if rot is not None and rem:
            frac = rem / fps
            rot = nlerp(rot[k], rot[k + 1], frac) if k + 1 < n else nlerp(rot[k - 1], rot[k], 1.0 + frac)
        elif rot is not None:
            rot = rot[k]
        t0 = node.t * self.rates.hop_seconds
        music_beat = bool(np.any(np.floor((t0 + node.music_beats) * fps + 1e-9).astype(np.int64) == i))
        return pos, beat, rot, music_beat

    def has_frame(self, i: int, fps: int) -> bool:
        """Whether frame ``i`` at ``fps`` can be sampled: its node was chosen (and not trimmed)."""
        return frame_node(i, fps, self.rates) in self.nodes

    def due(self, i: int, fps: int, music_s: float, latency_s: float) -> int:
        """The first frame from ``i`` on that the music has not passed at ``music_s``: frames [i, due) have their
        node, are past their time (frame j plays when the music reaches j / fps + latency_s; a frame whose time is
        ``music_s`` itself is not past: a viewer who comes at music time 0 gets frame 0) and inside the stream
        (``n_frames``). Pure arithmetic on the music position: the caller waits for the clock."""
        j = max(i, math.ceil((music_s - latency_s) * fps))
        while j > i and not music_s > (j - 1) / fps + latency_s:  # exact at the boundary, whatever the rounding
            j -= 1
        while music_s > j / fps + latency_s:
            j += 1
        t = frame_node(i, fps, self.rates)
        while t in self.nodes:
            t += 1
        j = min(j, node_first_frame(t, fps))
        total = self.n_frames(fps)
        return max(i, j if total is None else min(j, total))

    def trim(self, below: int) -> None:
        """Forget nodes before ``below`` (every pacer has passed them)."""
        for t in [t for t in self.nodes if t < below]:
            del self.nodes[t]
