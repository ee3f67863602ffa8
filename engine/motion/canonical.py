"""The canonical humanoid rig every source is retargeted onto at import: fixed bone lengths, feet on y = 0.

Why one rig
-----------
A library holds one skeleton, and the stream sends VRM humanoid bone rotations beside positions. With
one rig of fixed bone lengths for every source (Dance with Melody, AIST++, BVH), clips of different
dancers sit side by side, and forward kinematics of the streamed rotations on this rig reproduces the
streamed positions (the rotations are all a VRM avatar receives).

The rig
-------
The joints are the Dance with Melody names (:data:`engine.motion.skeleton.DWM_SKELETON`'s 21 joints:
two head points at the ears, pelvis, shoulders, elbows, wrists, hands, hips, knees, ankles, heels, toes)
on the VRM 1.0 humanoid bones of :mod:`engine.motion.bones`. The T-pose proportions are Drillis and
Contini's segment lengths as fractions of the standing height H (D. A. Winter, *Biomechanics and Motor
Control of Human Movement*, fig. 4.1), for H = 1.70 m: ankle height 0.039 H, shank 0.246 H, thigh
0.245 H (hip joint at 0.530 H), shoulder joint at 0.818 H, upper arm 0.186 H, forearm 0.146 H, ear height
0.936 H, foot length 0.152 H; widths between joint centres as chosen below. Metres, y up, facing +z,
the dancer's left at +x.

Retargeting
-----------
:func:`retarget_world` solves the source's bone rotations on a rig built from its own poses
(:func:`engine.motion.bones.build_rig`: each source dancer keeps their own proportions while solving),
then poses the canonical rig with them. The hips follow the source's, scaled by the ratio of the two
rigs' hip heights (a shorter leg takes shorter steps and sits lower), about the floor y = 0.
"""

from __future__ import annotations

import numpy as np

from .bones import BoneSolver, Rig, build_rig, forward_kinematics, has_rig, solve_rotations
from .skeleton import DWM_SKELETON, Skeleton

CANONICAL_HEIGHT_M = 1.70
CANONICAL_SKELETON = Skeleton(
    name="choreograph-humanoid-21", joint_names=DWM_SKELETON.joint_names, parents=DWM_SKELETON.parents)
"""The one skeleton of every library built by this version: Dance with Melody's joint names and tree."""

# Fractions of H (see the module notes); x is the dancer's left, z forward.
_HIP_Y, _KNEE_Y, _ANKLE_Y = 0.530, 0.285, 0.039
_PELVIS_ABOVE_HIPS = 0.06  # the root joint (spine base) over the hip joint centres
_HIP_X = 0.05  # half the distance between the hip joint centres
_SHOULDER_Y, _SHOULDER_X = 0.818, 0.105
_UPPER_ARM, _FOREARM, _HAND = 0.186, 0.146, 0.07  # the hand point: the middle of the palm
_EAR_Y, _EAR_X = 0.936, 0.045
_TOE_Z, _HEEL_Z = 0.10, -0.035  # from the ankle, along the foot; both on the floor


def canonical_rest_joints(height: float = CANONICAL_HEIGHT_M) -> np.ndarray:
    """(21, 3) the canonical skeleton's joints in its T-pose, metres, y up, facing +z, feet on y = 0."""
    h = float(height)
    p: dict[str, tuple[float, float, float]] = {
        "pelvis": (0.0, _HIP_Y + _PELVIS_ABOVE_HIPS, 0.0),
        "head_a": (-_EAR_X, _EAR_Y, 0.0), "head_b": (_EAR_X, _EAR_Y, 0.0),
    }
    for side, s in (("left", 1.0), ("right", -1.0)):
        x = s * _HIP_X
        p[f"{side}_hip"] = (x, _HIP_Y, 0.0)
        p[f"{side}_knee"] = (x, _KNEE_Y, 0.0)
        p[f"{side}_ankle"] = (x, _ANKLE_Y, 0.0)
        p[f"{side}_toe"] = (x, 0.0, _TOE_Z)
        p[f"{side}_heel"] = (x, 0.0, _HEEL_Z)
        xs = s * _SHOULDER_X
        p[f"{side}_shoulder"] = (xs, _SHOULDER_Y, 0.0)
        p[f"{side}_elbow"] = (xs + s * _UPPER_ARM, _SHOULDER_Y, 0.0)
        p[f"{side}_wrist"] = (xs + s * (_UPPER_ARM + _FOREARM), _SHOULDER_Y, 0.0)
        p[f"{side}_hand"] = (xs + s * (_UPPER_ARM + _FOREARM + _HAND), _SHOULDER_Y, 0.0)
    return np.array([p[n] for n in CANONICAL_SKELETON.joint_names], np.float64) * h


CANONICAL_RIG: Rig = build_rig(CANONICAL_SKELETON, canonical_rest_joints()[None])
"""The canonical rest rig (VRM bones, T-pose, feet on y = 0)."""


def is_canonical(skeleton: Skeleton) -> bool:
    return skeleton == CANONICAL_SKELETON


def hip_height(rig: Rig) -> float:
    """Height of the hip joints over the floor in the rig's rest pose, metres."""
    legs = [rig.bone_names.index(b) for b in ("leftUpperLeg", "rightUpperLeg")]
    return float(np.mean(rig.rest_heads[legs, 1]))


def retarget_world(world: np.ndarray, source_rig: Rig | None = None, target: Rig = CANONICAL_RIG,
                   floor_y: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Pose ``target`` like the source motion.

    world: (T, 21, 3) metres, y up, the source's joints in CANONICAL_SKELETON order (named as it names
    them); source_rig: its rest rig (None: built from ``world`` itself); floor_y: the source's floor.
    Returns (world (T, 21, 3) on the target rig, local rotations (T, B, 4) float32).
    """
    world = np.asarray(world, np.float64)
    src = source_rig if source_rig is not None else build_rig(CANONICAL_SKELETON, world[:: max(1, len(world) // 2000)])
    rot = solve_rotations(src, world)
    pelvis = CANONICAL_SKELETON.index("pelvis")
    scale = hip_height(target) / max(hip_height(src), 1e-6)
    root = world[:, pelvis].copy()
    root[:, 1] = floor_y + (root[:, 1] - floor_y) * scale
    root[:, [0, 2]] *= scale
    out, _ = forward_kinematics(target, rot, root)
    return out, rot


def project_to_rig(rig: Rig, world: np.ndarray, previous: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The nearest pose the rig can take (its solved rotations, posed by forward kinematics at the same hips).

    world: (T, J, 3) metres on the rig's skeleton; previous: (B, 4) rotations of the frame before (for
    quaternion continuity). Returns (world (T, J, 3) float64, rotations (T, B, 4) float32); positions of a
    pose the rig can take come back unchanged (to float precision).
    """
    world = np.asarray(world, np.float64)
    rot = solve_rotations(rig, world, previous)
    root = world[:, rig.skeleton.root]
    out, _ = forward_kinematics(rig, rot, root)
    return out, rot


def rig_for(skeleton: Skeleton, samples: np.ndarray | None) -> Rig | None:
    """The bone rig of a library's skeleton: CANONICAL_RIG for the canonical skeleton, else a rest pose built
    from sample poses (T, J, 3) (libraries of foreign skeletons with the humanoid's joint names), else None."""
    if is_canonical(skeleton):
        return CANONICAL_RIG
    if samples is None or not has_rig(skeleton):
        return None
    return build_rig(skeleton, samples)


class RigProjector:
    """:func:`project_to_rig` over a stream of frame batches, in order (quaternions continuous across them)."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.solve = BoneSolver(rig)

    def __call__(self, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(world (T, J, 3) float32 on the rig, rotations (T, B, 4) float32) of positions (T, J, 3)."""
        world = np.asarray(world, np.float32)  # the same bits whether the caller held float32 or float64
        rot = self.solve(world)  # the stream's BoneSolver: quaternions continuous across batches
        out, _ = forward_kinematics(self.rig, rot, world[:, self.rig.skeleton.root])
        return out.astype(np.float32), rot

    def reset(self) -> None:
        self.solve.reset()
