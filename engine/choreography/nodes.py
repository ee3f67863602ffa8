"""The Dynamic Graph's records: a segment of K warped candidates, and the blended node chosen for one second."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DANCE = "dance"
IDLE = "idle"
HELD = "held"  # a second the engine failed on: the last pose held (engine.choreography.live)


@dataclass
class Segment:
    """K warped 4-s candidates inserted at second ``t``: clip ids and source positions per frame."""

    t: int
    clips: np.ndarray  # (K,) clip index
    pos: np.ndarray  # (K, 80) fractional source frame for each warped frame
    style: np.ndarray  # (K, 32)


@dataclass
class Node:
    """The blended output for one second: 20 frames of world positions and what was chosen."""

    t: int
    world: np.ndarray  # (20, J, 3) metres, y up
    local: np.ndarray  # (20, J, 3) root-relative, after alignment and blending
    root: np.ndarray  # (20, 3) metres
    beats: np.ndarray  # (b,) motion-beat frames within the node (from the warped source beats)
    clip: int
    segment_t: int
    node_index: int  # which of the segment's four nodes (0..3)
    cost: float
    candidates: int
    source_pos: np.ndarray  # (20,) fractional frame of the clip played at each output frame (the time map)
    mode: str = DANCE  # DANCE: a node of the Dynamic Graph; IDLE: calm standing motion; HELD: a held pose (clip -1)

    def continues(self, prev: Node) -> bool:
        """Whether this node is the next node of the same warped candidate as ``prev`` (same segment, same clip,
        node index one higher: a segment's K clips are distinct, so segment and clip name the candidate); a node
        that does not is a join."""
        return self.segment_t == prev.segment_t and self.clip == prev.clip and self.node_index == prev.node_index + 1
