"""VRM 1.0 humanoid bone rotations from joint positions: a T-pose rig, the solver and its forward kinematics.

Conventions
-----------
* Quaternions are ``(x, y, z, w)`` (scalar last, as scipy and three.js), unit, Hamilton product, acting
  on column vectors: ``v_world = q v q*``.
* The rest pose is a T-pose in which every bone's rotation is the identity and its axes are the world
  axes (metres, y up, right-handed, facing +z, the dancer's left at +x): VRM 1.0's normalised humanoid.
  A bone's rotation is *local*: ``W_bone = W_parent @ R(q_bone)``; the hips' parent is the world.
* Forward kinematics: ``head_b = head_parent + W_parent @ (rest_head_b - rest_head_parent)`` from the
  hips' head, which is the stream's root joint (``pelvis``).

Solving
-------
Each bone's world rotation is the rotation taking two rest vectors onto two observed ones (TRIAD): its
*primary* vector exactly (the bone's own direction: hip line, torso, limb), its *secondary* as nearly
as it can, which sets the twist: hips from the hip line and the pelvis' height over the hip centre;
spine and chest from the torso (pelvis to shoulder centre) twisted by the hip and shoulder lines;
neck and shoulders from the shoulder line; head from the line between the two head points; upper and
lower arms and legs from the plane of the limb (the elbow or knee hinge), blended with the hinge the
parent carries (arms) or the foot's direction (legs) as the limb straightens, so a straight limb does
not spin; hands from the forearm's twist; feet from the heel. Local rotations follow from the parent's.

The Dance with Melody skeleton has no spine joints: spine, chest and neck hang on the pelvis and the
shoulder and head centres. Its toe point is a tip, not a joint, so there is no toes bone (the foot
bone covers ankle to toe tip); eyes, jaw and fingers have no data either.

Forward kinematics of the solved rotations on the rest rig reproduces any pose the rig can take
exactly. Recorded skeletons are not rigid, though (Dance with Melody bone lengths vary by 2-5 cm,
std, within a take), so on raw data FK gives every bone's direction but not the recorded lengths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from .skeleton import Skeleton

BONES: tuple[tuple[str, str | None], ...] = (
    ("hips", None), ("spine", "hips"), ("chest", "spine"), ("neck", "chest"), ("head", "neck"),
    ("leftShoulder", "chest"), ("leftUpperArm", "leftShoulder"), ("leftLowerArm", "leftUpperArm"),
    ("leftHand", "leftLowerArm"),
    ("rightShoulder", "chest"), ("rightUpperArm", "rightShoulder"), ("rightLowerArm", "rightUpperArm"),
    ("rightHand", "rightLowerArm"),
    ("leftUpperLeg", "hips"), ("leftLowerLeg", "leftUpperLeg"), ("leftFoot", "leftLowerLeg"),
    ("rightUpperLeg", "hips"), ("rightLowerLeg", "rightUpperLeg"), ("rightFoot", "rightLowerLeg"),
)
"""The VRM 1.0 humanoid bones solved, parents first (names as VRM spells them)."""

BONE_NAMES: tuple[str, ...] = tuple(n for n, _ in BONES)
BONE_PARENTS: tuple[int, ...] = tuple(-1 if p is None else BONE_NAMES.index(p) for _, p in BONES)

REQUIRED_JOINTS: tuple[str, ...] = ("pelvis", "head_a", "head_b") + tuple(
    f"{s}_{j}" for s in ("left", "right")
    for j in ("hip", "knee", "ankle", "heel", "toe", "shoulder", "elbow", "wrist", "hand"))
"""Joint names the rig maps from (the Dance with Melody skeleton's)."""

HINGE_BLEND = 0.25
HINGE_FULL = 0.5
"""A limb's hinge is the plane normal n (|n| = sin of the bend) plus HINGE_BLEND * (1 - |n| / HINGE_FULL)
times a fallback hinge: below about 10 degrees of bend the fallback dominates, so a straight limb keeps
its twist instead of spinning; from 30 degrees on the plane alone sets the twist."""

_SIDES = ("left", "right")


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.cross of (..., 3) vectors (broadcast), written out: the same numbers bit for bit, without np.cross's
    axis handling, which is most of its time on the solver's small arrays."""
    a, b = np.asarray(a), np.asarray(b)
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), np.result_type(a, b))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)


def matrix_quat(m: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices -> (N, 4) unit quaternions (x, y, z, w): scipy's Rotation.from_matrix(m).as_quat()
    (Markley's method: the largest of the diagonal and the trace picks the formula; a matrix further than 1e-12
    from orthogonal is first replaced by its nearest rotation, U V^T), without importing scipy.spatial (0.35 s)."""
    m = np.array(m, dtype=np.float64).reshape(-1, 3, 3)
    if (np.linalg.det(m) <= 0).any():
        raise ValueError("non-positive determinant (left-handed or null coordinate frame) in a rotation matrix")
    off = ~np.isclose(m @ np.swapaxes(m, -1, -2), np.eye(3), rtol=1e-5, atol=1e-12).all(axis=(-2, -1))
    if off.any():
        u, _, vt = np.linalg.svd(m[off], full_matrices=False)
        m[off] = u @ vt
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    choice = np.argmax(np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], tr], axis=-1), axis=-1)
    q = np.empty((m.shape[0], 4))
    for c in range(3):
        sel = choice == c
        i, j, k = c, (c + 1) % 3, (c + 2) % 3
        ms = m[sel]
        q[sel, i] = 1 - tr[sel] + 2 * ms[:, i, i]
        q[sel, j] = ms[:, j, i] + ms[:, i, j]
        q[sel, k] = ms[:, k, i] + ms[:, i, k]
        q[sel, 3] = ms[:, k, j] - ms[:, j, k]
    sel = choice == 3
    ms = m[sel]
    q[sel, 0] = ms[:, 2, 1] - ms[:, 1, 2]
    q[sel, 1] = ms[:, 0, 2] - ms[:, 2, 0]
    q[sel, 2] = ms[:, 1, 0] - ms[:, 0, 1]
    q[sel, 3] = 1 + tr[sel]
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _frame(a: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(..., 3, 3) orthonormal frames, columns (a, s orthogonalised, a x s); degenerate s -> any perpendicular."""
    e1 = _unit(a)
    s2 = s - np.sum(s * e1, axis=-1, keepdims=True) * e1
    n = np.linalg.norm(s2, axis=-1, keepdims=True)
    alt = np.where(np.abs(e1[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    alt = alt - np.sum(alt * e1, axis=-1, keepdims=True) * e1
    e2 = _unit(np.where(n > 1e-9, s2, alt))
    e3 = cross3(e1, e2)
    return np.stack([e1, e2, e3], axis=-1)


def _points(world: np.ndarray, names: dict[str, int]) -> dict[str, np.ndarray]:
    """The joints by name plus the derived centres: H (hips), S (shoulders), M (head)."""
    p = {n: world[..., j, :] for n, j in names.items()}
    p["H"] = 0.5 * (p["left_hip"] + p["right_hip"])
    p["S"] = 0.5 * (p["left_shoulder"] + p["right_shoulder"])
    p["M"] = 0.5 * (p["head_a"] + p["head_b"])
    return p


def _rest_hinge(bone: str) -> np.ndarray:
    """The hinge axis of a limb in the T-pose: arms bend forward (+z), knees backward (-z)."""
    side = 1.0 if bone.startswith("left") else -1.0
    if "Arm" in bone or "Hand" in bone:
        return np.cross([side, 0.0, 0.0], [0.0, 0.0, 1.0])
    return np.array([1.0, 0.0, 0.0])


def _rest_direction(bone: str) -> np.ndarray:
    """A limb bone's direction in the T-pose: arms out to the side, legs down."""
    if "Arm" in bone:
        return np.array([1.0 if bone.startswith("left") else -1.0, 0.0, 0.0])
    return np.array([0.0, -1.0, 0.0])


def _swing_vector(a: np.ndarray, b: np.ndarray, h: np.ndarray) -> np.ndarray:
    """h rotated by the minimal rotation taking unit a onto unit b (rows); opposite a, b leave h as it is."""
    v = cross3(a, b)
    c = np.sum(a * b, axis=-1, keepdims=True)
    k = np.where(c > -1.0 + 1e-6, 1.0 / np.maximum(1.0 + c, 1e-6), 0.0)
    return h * c + cross3(v, h) + v * np.sum(v * h, axis=-1, keepdims=True) * k


def _hinge(n: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    w = HINGE_BLEND * np.clip(1.0 - np.linalg.norm(n, axis=-1, keepdims=True) / HINGE_FULL, 0.0, 1.0)
    return n + w * fallback


def _vectors(bone: str, p: dict[str, np.ndarray], parent_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(primary, secondary) observed vectors of ``bone`` (the secondary may use the parent's world rotation)."""
    side = bone[:4] if bone.startswith("left") else bone[:5]
    s = side if side in _SIDES else ""

    def j(n: str) -> np.ndarray:
        return p[f"{s}_{n}"]

    if bone == "hips":
        return p["left_hip"] - p["right_hip"], p["pelvis"] - p["H"]
    if bone == "spine":
        return p["S"] - p["pelvis"], _unit(p["left_hip"] - p["right_hip"]) + _unit(
            p["left_shoulder"] - p["right_shoulder"])
    if bone == "chest":
        return p["S"] - p["pelvis"], p["left_shoulder"] - p["right_shoulder"]
    if bone == "neck":
        return p["M"] - p["S"], p["left_shoulder"] - p["right_shoulder"]
    if bone == "head":
        return p["head_b"] - p["head_a"], p["M"] - p["S"]
    if bone.endswith("Shoulder"):
        return j("shoulder") - p["S"], p["S"] - p["pelvis"]
    carried = parent_w @ _rest_hinge(bone)
    if bone.endswith("UpperArm") or bone.endswith("LowerArm"):
        u1, u2 = _unit(j("elbow") - j("shoulder")), _unit(j("wrist") - j("elbow"))
        if bone.endswith("UpperArm"):  # the shoulder's hinge, swung (no twist) onto the upper arm
            carried = _swing_vector(parent_w @ _rest_direction(bone), u1, carried)
            return j("elbow") - j("shoulder"), _hinge(cross3(u1, u2), carried)
        return j("wrist") - j("elbow"), _hinge(cross3(u1, u2), carried)
    if bone.endswith("Hand"):
        return j("hand") - j("wrist"), carried
    if bone.endswith("UpperLeg") or bone.endswith("LowerLeg"):
        u1, u2 = _unit(j("knee") - j("hip")), _unit(j("ankle") - j("knee"))
        if bone.endswith("UpperLeg"):
            carried = _swing_vector(parent_w @ _rest_direction(bone), u1, carried)
        toe_dir = _unit(j("toe") - j("heel"))
        hinge = _hinge(cross3(u1, u2), cross3(toe_dir, u1) + carried)
        return (j("knee") - j("hip") if bone.endswith("UpperLeg") else j("ankle") - j("knee")), hinge
    if bone.endswith("Foot"):
        return j("toe") - j("ankle"), j("ankle") - j("heel")
    raise ConfigError(f"no rule for bone {bone}")


@dataclass(frozen=True, eq=False)
class Rig:
    """The T-pose rest rig of the VRM bones for one skeleton, and where each joint hangs on it.

    rest_heads: (B, 3) world bone heads in the T-pose (metres, feet on y = 0, hips above the origin).
    joint_bone: (J,) the bone carrying each joint; joint_offsets: (J, 3) from that bone's head, rest axes.
    floor_y: the floor height of the skeleton's data (world y the feet stand on; for clients).
    """

    skeleton: Skeleton
    rest_heads: np.ndarray
    joint_bone: tuple[int, ...]
    joint_offsets: np.ndarray
    rest_frames: np.ndarray  # (B, 3, 3) the rest TRIAD frame of each bone
    floor_y: float = 0.0
    bone_names: tuple[str, ...] = BONE_NAMES
    bone_parents: tuple[int, ...] = BONE_PARENTS

    @property
    def n_bones(self) -> int:
        return len(self.bone_names)

    def rest_offsets(self) -> np.ndarray:
        """(B, 3) each bone head's offset from its parent's head in the rest pose (the hips': its head)."""
        off = self.rest_heads.copy()
        for b, p in enumerate(self.bone_parents):
            if p >= 0:
                off[b] = self.rest_heads[b] - self.rest_heads[p]
        return off

    def rest_joints(self) -> np.ndarray:
        """(J, 3) the skeleton's joints in the rest pose."""
        return self.rest_heads[list(self.joint_bone)] + self.joint_offsets


def has_rig(skeleton: Skeleton) -> bool:
    """Whether ``build_rig`` can map this skeleton (it has the Dance with Melody joint names)."""
    return all(n in skeleton.joint_names for n in REQUIRED_JOINTS)


def _body_frames(p: dict[str, np.ndarray]) -> np.ndarray:
    """(T, 3, 3) upright body frames, columns x (the horizontal hip line), y (world up), z = x cross y (forward)."""
    x = _unit((p["left_hip"] - p["right_hip"]) * np.array([1.0, 0.0, 1.0]))
    y = np.broadcast_to(np.array([0.0, 1.0, 0.0]), x.shape)
    return np.stack([x, y, cross3(x, y)], axis=-1)


def build_rig(skeleton: Skeleton, world: np.ndarray) -> Rig:
    """The rest rig from sample poses (T, J, 3): a neutral torso and head (per-axis medians in the upright
    body frame), limbs straight in a T-pose with their median lengths, feet flat with their median shape."""
    if not has_rig(skeleton):
        missing = [n for n in REQUIRED_JOINTS if n not in skeleton.joint_names]
        raise ConfigError(f"skeleton {skeleton.name} has no joints {', '.join(missing)}: cannot solve bone rotations")
    world = np.asarray(world, np.float64)
    if world.ndim != 3 or world.shape[1:] != (skeleton.n_joints, 3) or world.shape[0] < 1:
        raise ConfigError(f"rig sample has shape {world.shape}, expected (T, {skeleton.n_joints}, 3)")
    names = {n: skeleton.index(n) for n in REQUIRED_JOINTS}
    p = _points(world, names)
    fb = _body_frames(p)  # columns: world axes of the body frame

    def med(v: np.ndarray) -> np.ndarray:  # per-axis median of world vectors in the body frame
        return np.median(np.einsum("tji,tj->ti", fb, v), axis=0)

    def length(a: str, b: str) -> float:
        return float(np.median(np.linalg.norm(p[b] - p[a], axis=-1)))

    r: dict[str, np.ndarray] = {"pelvis": np.zeros(3)}
    for n in ("left_hip", "right_hip", "left_shoulder", "right_shoulder", "head_a", "head_b"):
        r[n] = med(p[n] - p["pelvis"])
    for s in _SIDES:
        sign = 1.0 if s == "left" else -1.0
        r[f"{s}_knee"] = r[f"{s}_hip"] + [0.0, -length(f"{s}_hip", f"{s}_knee"), 0.0]
        r[f"{s}_ankle"] = r[f"{s}_knee"] + [0.0, -length(f"{s}_knee", f"{s}_ankle"), 0.0]
        ff = _frame(p[f"{s}_toe"] - p[f"{s}_heel"], p[f"{s}_ankle"] - p[f"{s}_heel"])  # z, y, x columns
        ff = ff[..., [2, 1, 0]] * np.array([-1, 1, 1])
        for n in ("toe", "heel"):
            r[f"{s}_{n}"] = r[f"{s}_ankle"] + np.median(
                np.einsum("tji,tj->ti", ff, p[f"{s}_{n}"] - p[f"{s}_ankle"]), axis=0)
        r[f"{s}_elbow"] = r[f"{s}_shoulder"] + [sign * length(f"{s}_shoulder", f"{s}_elbow"), 0.0, 0.0]
        r[f"{s}_wrist"] = r[f"{s}_elbow"] + [sign * length(f"{s}_elbow", f"{s}_wrist"), 0.0, 0.0]
        r[f"{s}_hand"] = r[f"{s}_wrist"] + [sign * length(f"{s}_wrist", f"{s}_hand"), 0.0, 0.0]
    feet = [r[f"{s}_{n}"][1] for s in _SIDES for n in ("toe", "heel")]
    lift = np.array([0.0, -min(feet), 0.0])
    rest_joints = np.zeros((skeleton.n_joints, 3))
    for n, j in names.items():
        rest_joints[j] = r[n] + lift
    rp = _points(rest_joints, names)
    heads = {"hips": rp["pelvis"], "spine": rp["pelvis"], "chest": 0.5 * (rp["pelvis"] + rp["S"]),
             "neck": rp["S"], "head": rp["M"]}
    for s in _SIDES:
        heads.update({f"{s}Shoulder": rp["S"], f"{s}UpperArm": rp[f"{s}_shoulder"],
                      f"{s}LowerArm": rp[f"{s}_elbow"], f"{s}Hand": rp[f"{s}_wrist"],
                      f"{s}UpperLeg": rp[f"{s}_hip"], f"{s}LowerLeg": rp[f"{s}_knee"], f"{s}Foot": rp[f"{s}_ankle"]})
    rest_heads = np.stack([heads[b] for b in BONE_NAMES])
    carrier = {"pelvis": "hips", "head_a": "head", "head_b": "head"}
    for s in _SIDES:
        carrier.update({f"{s}_hip": f"{s}UpperLeg", f"{s}_knee": f"{s}LowerLeg", f"{s}_ankle": f"{s}Foot",
                        f"{s}_heel": f"{s}Foot", f"{s}_toe": f"{s}Foot", f"{s}_shoulder": f"{s}UpperArm",
                        f"{s}_elbow": f"{s}LowerArm", f"{s}_wrist": f"{s}Hand", f"{s}_hand": f"{s}Hand"})
    joint_bone = [0] * skeleton.n_joints
    offsets = np.zeros((skeleton.n_joints, 3))
    for n, j in names.items():
        b = BONE_NAMES.index(carrier[n])
        joint_bone[j] = b
        offsets[j] = rest_joints[j] - rest_heads[b]
    eye = np.eye(3)
    frames = np.stack([_frame(*_vectors(b, rp, eye)) for b in BONE_NAMES])
    feet_now = np.stack([p[f"{s}_{n}"][..., 1] for s in _SIDES for n in ("toe", "heel")]).min(axis=0)
    return Rig(skeleton, rest_heads, tuple(joint_bone), offsets, frames, float(np.median(feet_now)))


def _orient(q: np.ndarray, previous: np.ndarray | None) -> np.ndarray:
    """Flip signs so each bone's quaternion is in the hemisphere of the frame before (the first: of
    ``previous``, or w >= 0). q: (T, B, 4)."""
    first = np.sum(q[0] * previous, axis=-1) if previous is not None else q[0, :, 3]
    s0 = np.where(first < 0, -1.0, 1.0)
    d = np.where(np.sum(q[1:] * q[:-1], axis=-1) < 0, -1.0, 1.0)
    signs = np.concatenate([s0[None], s0[None] * np.cumprod(d, axis=0)], axis=0)
    return q * signs[..., None]


def solve_world(rig: Rig, world: np.ndarray) -> np.ndarray:
    """World rotation matrices (T, B, 3, 3) of every bone for joint positions (T, J, 3)."""
    world = np.asarray(world, np.float64)
    if world.ndim == 2:
        world = world[None]
    names = {n: rig.skeleton.index(n) for n in REQUIRED_JOINTS}
    p = _points(world, names)
    t_n = world.shape[0]
    out = np.empty((t_n, rig.n_bones, 3, 3))
    eye = np.broadcast_to(np.eye(3), (t_n, 3, 3))
    for b, (name, par) in enumerate(zip(rig.bone_names, rig.bone_parents, strict=True)):
        pw = out[:, par] if par >= 0 else eye
        a, s = _vectors(name, p, pw)
        out[:, b] = _frame(a, s) @ rig.rest_frames[b].T
    return out


def solve_rotations(rig: Rig, world: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray:
    """Local bone rotations (T, B, 4) float32 (x, y, z, w) for joint positions (T, J, 3).

    Unit quaternions, hemisphere-continuous along T and with ``previous`` (B, 4), the frame before."""
    w = solve_world(rig, world)
    local = w.copy()
    for b, par in enumerate(rig.bone_parents):
        if par >= 0:
            local[:, b] = np.swapaxes(w[:, par], -1, -2) @ w[:, b]
    t_n, b_n = local.shape[:2]
    q = matrix_quat(local.reshape(-1, 3, 3)).reshape(t_n, b_n, 4)
    q = _orient(q / np.linalg.norm(q, axis=-1, keepdims=True), previous)
    return q.astype(np.float32)


class BoneSolver:
    """``solve_rotations`` over a stream, frame batches in order: keeps the hemisphere across batches."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.last: np.ndarray | None = None

    def reset(self) -> None:
        self.last = None

    def __call__(self, world: np.ndarray) -> np.ndarray:
        q = solve_rotations(self.rig, world, self.last)
        self.last = q[-1].astype(np.float64)
        return q


def quat_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) (x, y, z, w) -> (..., 3, 3) rotation matrices (need not be unit: normalised first)."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - z * w)
    m[..., 0, 2] = 2 * (x * z + y * w)
    m[..., 1, 0] = 2 * (x * y + z * w)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - x * w)
    m[..., 2, 0] = 2 * (x * z - y * w)
    m[..., 2, 1] = 2 * (y * z + x * w)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def forward_kinematics(rig: Rig, rotations: np.ndarray, root: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Joint positions (T, J, 3) and bone heads (T, B, 3) of local rotations (T, B, 4) on the rest rig,
    the hips' head at ``root`` (T, 3)."""
    r = quat_matrix(rotations)
    if r.ndim == 3:
        r = r[None]
    root = np.asarray(root, np.float64).reshape(-1, 3)
    t_n = r.shape[0]
    wr = np.empty_like(r)
    heads = np.empty((t_n, rig.n_bones, 3))
    for b, par in enumerate(rig.bone_parents):
        if par < 0:
            wr[:, b], heads[:, b] = r[:, b], root
        else:
            wr[:, b] = wr[:, par] @ r[:, b]
            heads[:, b] = heads[:, par] + wr[:, par] @ (rig.rest_heads[b] - rig.rest_heads[par])
    jb = list(rig.joint_bone)
    joints = heads[:, jb] + np.einsum("tjab,jb->tja", wr[:, jb], rig.joint_offsets)
    return joints, heads


def nlerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    """Normalised linear interpolation (a in [0, 1]; above 1 extrapolates) of same-hemisphere quaternions."""
    q1 = np.where(np.sum(q0 * q1, axis=-1, keepdims=True) < 0, -q1, q1)
    q = (1.0 - a) * np.asarray(q0, np.float64) + a * np.asarray(q1, np.float64)
    return (q / np.linalg.norm(q, axis=-1, keepdims=True)).astype(np.float32)
