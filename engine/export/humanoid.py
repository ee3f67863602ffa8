"""The VRM humanoid as glTF: bone nodes in the T-pose rest and the dance as one glTF animation on them.

The rest pose is VRM 1.0's normalised T-pose (engine/motion/bones.py): every bone node has identity
rotation and unit scale, its translation is its head's offset from the parent bone's head (the hips':
its head in the scene), so a bone's glTF local rotation is exactly the stream's local rotation (x, y, z, w
in both) and glTF's node transform ``T(t) R(q)`` gives ``head_b = head_p + W_p (rest_b - rest_p)``, the
forward kinematics of :func:`engine.motion.bones.forward_kinematics`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..errors import InputError
from .gltf import GltfBuilder


def check_motion(rotations: np.ndarray, root: np.ndarray, fps: float, n_bones: int) -> tuple[np.ndarray, np.ndarray]:
    """Validated (rotations (T, B, 4) float64 unit, root (T, 3) float64); InputError for bad shapes or values."""
    rot = np.asarray(rotations, np.float64)
    hips = np.asarray(root, np.float64)
    if rot.ndim != 3 or rot.shape[1:] != (n_bones, 4) or rot.shape[0] < 1:
        raise InputError(f"rotations have shape {rot.shape}, expected (T, {n_bones}, 4)")
    if hips.shape != (rot.shape[0], 3):
        raise InputError(f"hips positions have shape {hips.shape}, expected ({rot.shape[0]}, 3)")
    if not (np.isfinite(rot).all() and np.isfinite(hips).all()):
        raise InputError("the motion has NaN/Inf values")
    n = np.linalg.norm(rot, axis=-1, keepdims=True)
    if (n < 1e-6).any():
        raise InputError("the motion has zero quaternions")
    if not fps > 0:
        raise InputError(f"fps must be positive, got {fps}")
    return rot / n, hips


def add_bone_nodes(b: GltfBuilder, rest_heads: np.ndarray, names: Sequence[str], parents: Sequence[int]) -> list[int]:
    """One node per bone (named as the bone), parents before children; returns the node index of each bone.

    rest_heads: (B, 3) T-pose bone heads, metres. The root bones are not added to a scene here."""
    heads = np.asarray(rest_heads, np.float64)
    first = len(b.doc.get("nodes", []))
    idx = [first + k for k in range(len(names))]
    for k, (name, par) in enumerate(zip(names, parents, strict=True)):
        t = heads[k] - (heads[par] if par >= 0 else 0.0)
        node: dict = {"name": name, "translation": [round(float(v), 6) for v in t]}
        kids = [idx[c] for c, p in enumerate(parents) if p == k]
        if kids:
            node["children"] = kids
        b.add("nodes", node)
    return idx


def add_animation(b: GltfBuilder, bone_nodes: Sequence[int], rotations: np.ndarray, root: np.ndarray,
                  fps: float, name: str = "dance") -> int:
    """One animation: a rotation channel per bone and the hips' (first bone's) translation, LINEAR, frame k at
    k / fps seconds. rotations: (T, B, 4) local (x, y, z, w); root: (T, 3) metres, the hips' head in the scene."""
    rot, hips = check_motion(rotations, root, fps, len(bone_nodes))
    times = (np.arange(rot.shape[0], dtype=np.float64) / fps).astype(np.float32)
    t_acc = b.accessor(times, bounds=True)
    samplers: list[dict] = []
    channels: list[dict] = []
    q = rot.astype(np.float32)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)  # unit in float32 too (the validator checks)
    for k, node in enumerate(bone_nodes):
        samplers.append({"input": t_acc, "interpolation": "LINEAR", "output": b.accessor(q[:, k])})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": "rotation"}})
    samplers.append({"input": t_acc, "interpolation": "LINEAR", "output": b.accessor(hips.astype(np.float32))})
    channels.append({"sampler": len(samplers) - 1, "target": {"node": bone_nodes[0], "path": "translation"}})
    return b.add("animations", {"name": name, "channels": channels, "samplers": samplers})
