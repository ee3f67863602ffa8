"""VRM Animation (.vrma) bytes: the humanoid bone nodes in the T-pose and the dance as one glTF animation.

VRMC_vrm_animation (vrm-c/vrm-specification, specification/VRMC_vrm_animation-1.0): a glTF file holding only
the humanoid's node tree, ``extensions.VRMC_vrm_animation.humanoid.humanBones`` mapping bone names to nodes,
and glTF animations whose channels are the bones' rotations and the hips' translation (no scale, no other
translation). The nodes' rest must be the VRM T-pose; ours have identity rotations (VRM 1.0 normalised), so
@pixiv/three-vrm-animation applies the tracks as they are, and scales the hips' translation by the target
model's hips height over this file's rest hips height (``restHipsPosition``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..motion.bones import BONE_NAMES, BONE_PARENTS
from .gltf import GltfBuilder
from .humanoid import add_animation, add_bone_nodes

SPEC_VERSION = "1.0"


def vrma_bytes(rotations: np.ndarray, root: np.ndarray, fps: float, rest_heads: np.ndarray,
               bone_names: Sequence[str] = BONE_NAMES, bone_parents: Sequence[int] = BONE_PARENTS) -> bytes:
    """The .vrma file of a dance.

    rotations: (T, B, 4) local bone rotations (x, y, z, w) against the rest ``rest_heads`` (B, 3) (T-pose bone
    heads, metres, y up, facing +z); root: (T, 3) the hips' head, metres; fps: frames per second."""
    b = GltfBuilder()
    b.use_extension("VRMC_vrm_animation")
    nodes = add_bone_nodes(b, rest_heads, bone_names, bone_parents)
    b.doc["scene"] = 0
    b.doc["scenes"] = [{"nodes": [nodes[k] for k, p in enumerate(bone_parents) if p < 0]}]
    add_animation(b, nodes, rotations, root, fps)
    b.doc["extensions"] = {"VRMC_vrm_animation": {
        "specVersion": SPEC_VERSION,
        "humanoid": {"humanBones": {n: {"node": nodes[k]} for k, n in enumerate(bone_names)}},
    }}
    return b.glb()
