"""A dance exactly as long as its music (what `choreograph dance` and the evaluation get), and its frame count.

The dance itself is made by the live session (engine.choreography.session.dance_audio: the stream's own path
at full latency over an array), so there is one per-second loop, the stream's."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import RATES, Rates
from .choreographer import Node


@dataclass
class DanceResult:
    """A dance exactly as long as its music.

    world (T, J, 3) metres y up; root (T, 3) metres; fps; nodes (one per second, the last may be cut).
    """

    world: np.ndarray
    root: np.ndarray
    fps: int
    nodes: list[Node]
    duration_s: float
    padded: bool  # the music was shorter than one 4-s window and was padded
    music_beats: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (B,) s: the tracked beats, as streamed
    rotations: np.ndarray | None = None  # (T, B, 4) float32 local bone rotations (x, y, z, w) on the rig, or None

    @property
    def boundaries(self) -> np.ndarray:
        """Frame indices where a new node starts (1 s apart), excluding frame 0."""
        n = self.nodes[0].world.shape[0] if self.nodes else 20
        return np.arange(n, self.world.shape[0], n)

    def motion_beats_s(self) -> np.ndarray:
        """Beats carried by the chosen (warped) source motion, in seconds."""
        n = self.nodes[0].world.shape[0] if self.nodes else 20
        b = [node.t * n + node.beats for node in self.nodes]
        frames = np.concatenate(b) if b else np.zeros(0)
        return frames[frames < self.world.shape[0]] / self.fps

    def node_table(self, clip_names: list[str] | None = None, clip_starts: np.ndarray | None = None
                   ) -> list[dict[str, Any]]:
        rows = []
        for nd in self.nodes:
            row: dict[str, Any] = {"t": nd.t, "clip": nd.clip, "segment_t": nd.segment_t, "node": nd.node_index,
                                   "cost": round(nd.cost, 4)}
            if clip_names is not None:
                row["performance"] = clip_names[nd.clip]
            if clip_starts is not None:
                row["clip_start_s"] = int(clip_starts[nd.clip])
            rows.append(row)
        return rows


def frame_node(i: int, fps: int, rates: Rates = RATES) -> int:
    """The node (second) that output frame ``i`` at ``fps`` comes from: the one place frames map to nodes
    (frame i plays music time i / fps; its 20-fps source frame is floor(i * 20 / fps))."""
    n = rates.motion_fps
    return (i * n // fps) // n


def n_output_frames(duration_s: float, fps: int) -> int:
    """Frames of a dance lasting duration_s: round(duration * fps), at least 1."""
    return max(1, int(round(duration_s * fps)))
