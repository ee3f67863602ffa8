"""BVH on a bone rig: the rig's T-pose as the OFFSETs, the bones' local rotations as the only channels.

The hierarchy is the rig's VRM bones (engine/motion/bones.py) plus one leaf joint for every skeleton
joint that is not a bone's head (the ear points, the hand points, heels and toes). A joint is named after
the skeleton joint at its head where there is one (``pelvis`` for the hips, ``left_knee`` for the left lower
leg, ...), else after its VRM bone (``spine``, ``chest``, ``neck``, ``head``, ``leftShoulder``,
``rightShoulder``), so every skeleton joint is a BVH joint of the same name. Because the rest pose is the
T-pose with the bones' axes on the world axes, a bone's BVH rotation is exactly its local rotation, and
the file's forward kinematics (Biovision reading, engine/motion/bvh.py) is the rig's: it reproduces the
joints of any pose the rig takes (to the 6 decimals written). Only the root (``pelvis``) has position
channels; leaves have rotation channels that stay 0 (and an End Site), as most BVH readers expect.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError
from ..motion.bones import Rig
from ..motion.bvh import bvh_text
from .humanoid import check_motion

_END = 0.03  # End Site length, metres


def rig_joint_names(rig: Rig) -> tuple[list[str], list[int], np.ndarray, list[int]]:
    """The BVH joints of ``rig``: (names, parents, offsets (N, 3) metres, bone of each joint or -1 for a leaf),
    in the file's depth-first order."""
    sk = rig.skeleton
    at_head = {}
    for j, (b, off) in enumerate(zip(rig.joint_bone, rig.joint_offsets, strict=True)):
        if np.linalg.norm(off) < 1e-9 and b not in at_head:
            at_head[b] = sk.joint_names[j]
    leaves = {b: [j for j, jb in enumerate(rig.joint_bone)
                  if jb == b and np.linalg.norm(rig.joint_offsets[j]) >= 1e-9] for b in range(rig.n_bones)}
    names: list[str] = []
    parents: list[int] = []
    offsets: list[np.ndarray] = []
    bones: list[int] = []
    rest_off = rig.rest_offsets()

    def visit(b: int, parent: int) -> None:
        k = len(names)
        names.append(at_head.get(b, rig.bone_names[b]))
        parents.append(parent)
        offsets.append(np.zeros(3) if parent < 0 else rest_off[b])
        bones.append(b)
        for c, p in enumerate(rig.bone_parents):
            if p == b:
                visit(c, k)
        for j in leaves[b]:
            names.append(sk.joint_names[j])
            parents.append(k)
            offsets.append(rig.joint_offsets[j])
            bones.append(-1)

    for b, p in enumerate(rig.bone_parents):
        if p < 0:
            visit(b, -1)
    if len(set(names)) != len(names):
        raise InputError(f"rig of {sk.name} gives repeated BVH joint names")
    return names, parents, np.asarray(offsets), bones


def rotations_to_bvh(rig: Rig, rotations: np.ndarray, root: np.ndarray, fps: float, order: str = "ZYX") -> str:
    """BVH text (metres, y up) of local bone rotations (T, B, 4) (x, y, z, w) on ``rig`` with the hips' head
    at ``root`` (T, 3). order: the Euler order of the rotation channels ("ZYX": Rz @ Ry @ Rx)."""
    rot, hips = check_motion(rotations, root, fps, rig.n_bones)
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise InputError(f"Euler order must be a permutation of XYZ, got {order!r}")
    names, parents, offsets, bones = rig_joint_names(rig)
    t_n = rot.shape[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # gimbal lock: the angles still give the matrix
        eul = Rotation.from_quat(rot.reshape(-1, 4)).as_euler(order, degrees=True).reshape(t_n, rig.n_bones, 3)
    has_child = {p for p in parents if p >= 0}
    end_sites = {}
    for k, o in enumerate(offsets):
        if k not in has_child:
            n = np.linalg.norm(o)
            end_sites[k] = o / n * _END if n > 1e-9 else np.array([0.0, _END, 0.0])
    zeros = np.zeros((t_n, 3))
    rot_deg = np.stack([eul[:, b] if b >= 0 else zeros for b in bones], axis=1)
    return bvh_text(names, parents, offsets, rot_deg, {k: hips for k, p in enumerate(parents) if p < 0}, end_sites,
                    order, fps)
