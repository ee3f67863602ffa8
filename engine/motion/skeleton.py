"""Skeleton descriptions (joint names, parent list) and the Dance with Melody skeleton."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ConfigError


@dataclass(frozen=True)
class Skeleton:
    """A named joint tree. ``parents[j]`` is the parent index of joint j, -1 for the root joint."""

    name: str
    joint_names: tuple[str, ...]
    parents: tuple[int, ...]

    def __post_init__(self) -> None:
        if len(self.joint_names) != len(self.parents):
            raise ConfigError(f"skeleton {self.name}: {len(self.joint_names)} names, {len(self.parents)} parents")
        roots = [j for j, p in enumerate(self.parents) if p < 0]
        if len(roots) != 1:
            raise ConfigError(f"skeleton {self.name}: needs exactly one root, has {len(roots)}")
        for j, p in enumerate(self.parents):
            if p >= len(self.parents):
                raise ConfigError(f"skeleton {self.name}: joint {j} has parent {p} out of range")
        # acyclic: every joint reaches the root
        for j in range(len(self.parents)):
            seen = 0
            k = j
            while k >= 0:
                k = self.parents[k]
                seen += 1
                if seen > len(self.parents):
                    raise ConfigError(f"skeleton {self.name}: cycle through joint {j}")

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def root(self) -> int:
        return self.parents.index(-1)

    def index(self, name: str) -> int:
        return self.joint_names.index(name)

    def edges(self) -> list[tuple[int, int]]:
        """(parent, child) pairs, one per bone."""
        return [(p, j) for j, p in enumerate(self.parents) if p >= 0]

    def topological_order(self) -> list[int]:
        """Joint indices so that every parent comes before its children."""
        order: list[int] = []
        depth = {}
        for j in range(self.n_joints):
            d, k = 0, j
            while self.parents[k] >= 0:
                k = self.parents[k]
                d += 1
            depth[j] = d
        order = sorted(range(self.n_joints), key=lambda j: (depth[j], j))
        return order

    def adjacency(self) -> np.ndarray:
        """(J, J) float32 symmetric adjacency with self loops, row-normalised (for ST-GCN)."""
        a = np.eye(self.n_joints, dtype=np.float32)
        for p, c in self.edges():
            a[p, c] = a[c, p] = 1.0
        return a / a.sum(axis=1, keepdims=True)

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "joint_names": list(self.joint_names), "parents": list(self.parents)}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Skeleton:
        try:
            return cls(str(d["name"]), tuple(str(n) for n in d["joint_names"]), tuple(int(p) for p in d["parents"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"bad skeleton description: {exc}") from exc


# Dance with Melody publishes 23 unnamed joints. Joints 21 and 22 duplicate hand points and are
# dropped; the sides were derived from the data (see tests/engine/test_skeleton_sides.py): with y up
# and a right-handed frame, the facing direction taken from the feet (ankle -> toe) and from the
# knees (the knee sits ahead of the hip-ankle line) puts chain 16-20 and arm 12-15 on the dancer's
# left. 10 is the heel, 11 the toe (the toe point lies farther from the ankle).
DWM_SOURCE_INDEX: tuple[int, ...] = tuple(range(21))
DWM_SKELETON = Skeleton(
    name="dance-with-melody-21",
    joint_names=(
        "head_a", "head_b", "pelvis",
        "right_shoulder", "right_elbow", "right_wrist", "right_hand",
        "right_hip", "right_knee", "right_ankle", "right_heel", "right_toe",
        "left_shoulder", "left_elbow", "left_wrist", "left_hand",
        "left_hip", "left_knee", "left_ankle", "left_heel", "left_toe",
    ),
    parents=(2, 0, -1, 2, 3, 4, 5, 2, 7, 8, 9, 9, 2, 12, 13, 14, 2, 16, 17, 18, 18),
)


def facing_direction(joints: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """Per-frame horizontal facing unit vector from the feet: mean of ankle->toe, y removed.

    joints: (T, J, 3) metres, y up. Returns (T, 3). Needs joints named *_ankle and *_toe.
    """
    f = np.zeros((joints.shape[0], 3))
    for side in ("left", "right"):
        f += joints[:, skeleton.index(f"{side}_toe")] - joints[:, skeleton.index(f"{side}_ankle")]
    f[:, 1] = 0.0
    return f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-9)


def left_vector(facing: np.ndarray) -> np.ndarray:
    """The dancer's left for a facing direction in a right-handed, y-up frame: up x facing."""
    return np.cross(np.array([0.0, 1.0, 0.0]), facing)
