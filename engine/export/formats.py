"""Which file a dance becomes, by extension: the table of motion formats and the builders of the rig formats.

``.npz`` and ``.json`` hold the positions as they are and are written by each caller (the dance command and
the recorder keep different arrays); ``.vrma``, ``.glb`` and ``.bvh`` on the canonical rig are built here from
bone rotations: the rotations streamed, or solved from positions (:func:`rig_motion`).
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError, InputError
from ..motion.bones import BONE_NAMES, has_rig, solve_rotations
from ..motion.bvh import positions_to_bvh
from ..motion.canonical import CANONICAL_RIG, hip_height, is_canonical, retarget_world
from ..motion.skeleton import Skeleton
from .bvh_rig import rotations_to_bvh
from .mannequin import mannequin_glb
from .vrma import vrma_bytes

FORMATS: dict[str, str] = {
    ".bvh": "BVH motion capture, on the canonical rig for a canonical library",
    ".glb": "glTF 2.0 binary: the VRM mannequin dancing, for any glTF viewer",
    ".json": "joint positions as JSON",
    ".npz": "NumPy arrays: positions, root, nodes",
    ".vrma": "VRM Animation, VRMC_vrm_animation, for any VRM 1.0 avatar",
}
RIG_FORMATS = (".vrma", ".glb")
"""The formats made only of bone rotations (they need a skeleton with the humanoid's joints)."""


def output_format(path: str, allowed: tuple[str, ...] | None = None) -> str:
    """The lower-case extension of ``path`` when it is one of ``allowed`` (default: every format), else a
    ConfigError naming the file and listing the formats (the CLI turns it into exit status 2)."""
    kinds = tuple(allowed) if allowed is not None else tuple(FORMATS)
    dot = path.rfind(".")
    ext = path[dot:].lower() if dot > max(path.rfind("/"), path.rfind("\\")) else ""
    if ext not in kinds:
        listed = ", ".join(f"{k} ({FORMATS[k]})" if k in FORMATS else k for k in kinds)
        raise ConfigError(f"{path}: unknown output format {ext or '(no extension)'}; use one of {listed}")
    return ext


def rig_motion(world: np.ndarray, skeleton: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """Bone rotations (T, B, 4) on CANONICAL_RIG and the hips' head (T, 3) for joint positions (T, J, 3).

    A canonical skeleton is solved on the canonical rig directly (forward kinematics of the rotations
    gives back any pose the rig can take); another skeleton with the humanoid's joints is retargeted
    (engine.motion.canonical.retarget_world: its own proportions while solving, the hips scaled)."""
    world = np.asarray(world, np.float64)
    if is_canonical(skeleton):
        return solve_rotations(CANONICAL_RIG, world), world[:, skeleton.root].copy()
    if not has_rig(skeleton):
        raise InputError(f"skeleton {skeleton.name} has no humanoid joint names: "
                         f"{', '.join(RIG_FORMATS)} and the rig BVH need them")
    posed, rot = retarget_world(world)
    return rot, posed[:, CANONICAL_RIG.skeleton.root]


def bvh_text(world: np.ndarray, skeleton: Skeleton, fps: float) -> str:
    """BVH of joint positions (T, J, 3): on the canonical rig for a canonical skeleton (T-pose OFFSETs, VRM bones,
    rotations only; its forward kinematics gives back the positions of any pose the rig takes), else the
    positions as they are (engine.motion.bvh.positions_to_bvh: the skeleton's own joints, exact)."""
    if not is_canonical(skeleton):
        return positions_to_bvh(world, skeleton, fps)
    rotations, root = rig_motion(world, skeleton)
    return rotations_to_bvh(CANONICAL_RIG, rotations, root, fps)


def rig_bytes(ext: str, rotations: np.ndarray, root: np.ndarray, fps: float,
              rest_heads: np.ndarray | None = None, floor_y: float = 0.0) -> bytes:
    """The ``.vrma`` or ``.glb`` file of bone rotations (T, 19, 4) and hips heads (T, 3).

    rest_heads: (19, 3) the T-pose the rotations are against, feet on y = 0 (default: the canonical rig's);
    floor_y: the height of the floor under ``root`` (moved to y = 0 in the file). The .vrma keeps the rest
    (players rescale the hips to their avatar); the .glb's mannequin is the canonical rig, so the hips are
    rescaled to it by the ratio of the hip heights, as engine.motion.canonical.retarget_world does."""
    rest = CANONICAL_RIG.rest_heads if rest_heads is None else np.asarray(rest_heads, np.float64)
    if rest.shape != (len(BONE_NAMES), 3):
        raise InputError(f"rest pose has shape {rest.shape}, expected ({len(BONE_NAMES)}, 3)")
    hips = np.asarray(root, np.float64) - np.array([0.0, floor_y, 0.0])
    if ext == ".vrma":
        return vrma_bytes(rotations, hips, fps, rest)
    if ext == ".glb":
        legs = [BONE_NAMES.index("leftUpperLeg"), BONE_NAMES.index("rightUpperLeg")]
        scale = hip_height(CANONICAL_RIG) / max(float(np.mean(rest[legs, 1])), 1e-6)
        return mannequin_glb(rotations, hips * scale, fps)
    raise ConfigError(f"{ext} is not a rig format ({', '.join(RIG_FORMATS)})")
