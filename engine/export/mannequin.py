"""The project's own avatar: a VRM 1.0 mannequin of rounded segments, rigidly skinned to the humanoid bones.

Built by code, no third-party assets (credit: ChoreoGraph Live). Each segment is a tapered capsule (two
half-ellipsoid caps joined by a cone) with an elliptical cross-section, posed in the T-pose between the
rig's joints and bound wholly (weight 1) to one bone, so at a bent joint the rounded ends of the two
segments overlap like a wooden artist's mannequin. Three plain PBR materials (body, torso, hands and
feet with the nose, which shows where the figure faces: +z). The file is a GLB with the VRMC_vrm 1.0
extension (meta and humanoid), the rest pose VRM 1.0's normalised T-pose (identity node rotations), so the
stream's rotations drive it as they are. ``mannequin_glb`` adds a dance as a glTF animation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..motion.bones import Rig
from ..motion.canonical import CANONICAL_RIG
from .gltf import ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER, GltfBuilder
from .humanoid import add_animation, add_bone_nodes

NAME = "ChoreoGraph mannequin"
AUTHORS = ("ChoreoGraph Live",)
LICENSE_URL = "https://vrm.dev/licenses/1.0/"
SEGMENTS, CAP_RINGS = 16, 5

MATERIALS = (  # name, base colour (linear), roughness
    ("body", (0.70, 0.71, 0.74, 1.0), 0.55),
    ("torso", (0.16, 0.32, 0.62, 1.0), 0.6),
    ("ends", (0.09, 0.09, 0.11, 1.0), 0.5),
)


@dataclass(frozen=True)
class Segment:
    """A tapered capsule on one bone: axis from ``a`` to ``b`` (metres, T-pose), radii r0 at a and r1 at b;
    across the axis the radius along ``ref`` (projected off the axis) is scaled by ``flat``; the caps'
    depth along the axis is scaled by ``cap``."""

    bone: str
    material: int
    a: tuple[float, float, float]
    b: tuple[float, float, float]
    r0: float
    r1: float
    ref: tuple[float, float, float] = (0.0, 0.0, 1.0)
    flat: float = 1.0
    cap: float = 1.0


def capsule(seg: Segment) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N, 3) and outward-facing triangles (M, 3) of one segment (two poles, 2 * CAP_RINGS rings)."""
    a, b = np.asarray(seg.a, np.float64), np.asarray(seg.b, np.float64)
    d = b - a
    d /= np.linalg.norm(d)
    ref = np.asarray(seg.ref, np.float64)
    ev = ref - (ref @ d) * d
    ev /= np.linalg.norm(ev)
    eu = np.cross(ev, d)
    rings: list[tuple[np.ndarray, float, float]] = []  # (centre, radius, axial offset)
    for k in range(1, CAP_RINGS + 1):  # bottom cap, pole excluded, up to the equator
        t = -np.pi / 2 + k * (np.pi / 2) / CAP_RINGS
        rings.append((a, seg.r0 * np.cos(t), seg.r0 * seg.cap * np.sin(t)))
    for k in range(CAP_RINGS):  # top cap from its equator
        t = k * (np.pi / 2) / CAP_RINGS
        rings.append((b, seg.r1 * np.cos(t), seg.r1 * seg.cap * np.sin(t)))
    phi = 2 * np.pi * np.arange(SEGMENTS) / SEGMENTS
    around = np.cos(phi)[:, None] * eu + seg.flat * np.sin(phi)[:, None] * ev  # (S, 3)
    verts = [a - seg.r0 * seg.cap * d]
    for c, r, h in rings:
        verts.extend(c + h * d + r * around)
    verts.append(b + seg.r1 * seg.cap * d)
    v = np.asarray(verts)
    s, n_r = SEGMENTS, len(rings)
    tris: list[tuple[int, int, int]] = []
    for j in range(s):
        jn = (j + 1) % s
        tris.append((0, 1 + jn, 1 + j))
        for i in range(n_r - 1):
            p, q = 1 + i * s, 1 + (i + 1) * s
            tris += [(p + j, p + jn, q + jn), (p + j, q + jn, q + j)]
        last = 1 + (n_r - 1) * s
        tris.append((len(v) - 1, last + j, last + jn))
    f = np.asarray(tris, np.int64)
    c0 = v.mean(axis=0)
    vol = np.einsum("ij,ij->i", v[f[:, 0]] - c0, np.cross(v[f[:, 1]] - c0, v[f[:, 2]] - c0)).sum()
    return v, (f if vol > 0 else f[:, ::-1])


def vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(N, 3) unit area-weighted vertex normals of a closed mesh."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def segments(rig: Rig = CANONICAL_RIG) -> list[Segment]:
    """The mannequin's parts on ``rig`` (T-pose bone heads and joints; sizes for a 1.70 m figure)."""
    h = {n: rig.rest_heads[k] for k, n in enumerate(rig.bone_names)}
    joints = rig.rest_joints()
    jn = {n: joints[k] for k, n in enumerate(rig.skeleton.joint_names)}

    def p(v: np.ndarray, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0) -> tuple[float, float, float]:
        return (float(v[0] + dx), float(v[1] + dy), float(v[2] + dz))

    hip_y = float(h["leftUpperLeg"][1])
    chest, neck, head = h["chest"], h["neck"], h["head"]
    out = [
        Segment("hips", 1, p(h["rightUpperLeg"], 0.015, 0.03), p(h["leftUpperLeg"], -0.015, 0.03), 0.105, 0.105,
                flat=0.85, ref=(0.0, 0.0, 1.0)),
        Segment("spine", 1, p(h["spine"], dy=0.0), p(chest, dy=-0.03), 0.11, 0.12, flat=0.75, cap=0.7),
        Segment("chest", 1, p(chest, dy=0.02), p(neck, dy=-0.06), 0.125, 0.15, flat=0.62, cap=0.5),
        Segment("neck", 0, p(neck, dy=-0.03), p(head, dy=-0.09), 0.045, 0.04),
        Segment("head", 0, p(head, dy=-0.0), p(head, dy=0.03, dz=0.0), 0.085, 0.085, flat=1.15, cap=1.0),
        Segment("head", 2, p(head, dy=0.005, dz=0.094), p(head, dy=0.03, dz=0.098), 0.016, 0.012),
    ]
    for side, s in (("left", 1.0), ("right", -1.0)):
        sh, ua, la, hd = (h[f"{side}{b}"] for b in ("Shoulder", "UpperArm", "LowerArm", "Hand"))
        ul, ll, ft = (h[f"{side}{b}"] for b in ("UpperLeg", "LowerLeg", "Foot"))
        heel, toe = jn[f"{side}_heel"], jn[f"{side}_toe"]
        out += [
            Segment(f"{side}Shoulder", 1, p(sh, s * 0.04, -0.015), p(ua, -s * 0.02, -0.005), 0.05, 0.055, flat=0.9),
            Segment(f"{side}UpperArm", 0, p(ua, s * 0.01), p(la), 0.05, 0.04),
            Segment(f"{side}LowerArm", 0, p(la, s * 0.005), p(hd), 0.04, 0.03),
            Segment(f"{side}Hand", 2, p(hd, s * 0.04), p(hd, s * 0.12), 0.042, 0.038, ref=(0.0, 1.0, 0.0),
                    flat=0.45),
            Segment(f"{side}UpperLeg", 0, p(ul, dy=min(0.0, hip_y - float(ul[1]))), p(ll), 0.08, 0.055),
            Segment(f"{side}LowerLeg", 0, p(ll, dy=-0.005), p(ft), 0.052, 0.038),
            Segment(f"{side}Foot", 2, p(heel, dy=0.04, dz=0.015), p(toe, dy=0.034, dz=-0.035), 0.045, 0.04,
                    ref=(0.0, 1.0, 0.0), flat=0.8, cap=0.9),
        ]
    return out


def _add_mesh(b: GltfBuilder, rig: Rig) -> int:
    """The mannequin mesh (one primitive per material, POSITION, NORMAL, JOINTS_0, WEIGHTS_0); its index."""
    mats = []
    for name, color, rough in MATERIALS:
        mats.append(b.add("materials", {"name": name, "pbrMetallicRoughness": {
            "baseColorFactor": list(color), "metallicFactor": 0.0, "roughnessFactor": rough}}))
    prims = []
    segs = segments(rig)
    for m in range(len(MATERIALS)):
        pos, nrm, jnt, idx = [], [], [], []
        base = 0
        for seg in (s for s in segs if s.material == m):
            v, f = capsule(seg)
            pos.append(v)
            nrm.append(vertex_normals(v, f))
            jnt.append(np.full(len(v), rig.bone_names.index(seg.bone)))
            idx.append(f + base)
            base += len(v)
        if not pos:
            continue
        n_v = base
        joints = np.zeros((n_v, 4), np.uint8)
        joints[:, 0] = np.concatenate(jnt)
        weights = np.zeros((n_v, 4), np.float32)
        weights[:, 0] = 1.0
        attrs = {"POSITION": b.accessor(np.concatenate(pos).astype(np.float32), ARRAY_BUFFER, bounds=True),
                 "NORMAL": b.accessor(np.concatenate(nrm).astype(np.float32), ARRAY_BUFFER),
                 "JOINTS_0": b.accessor(joints, ARRAY_BUFFER),
                 "WEIGHTS_0": b.accessor(weights, ARRAY_BUFFER)}
        prims.append({"attributes": attrs, "indices": b.accessor(
            np.concatenate(idx).reshape(-1).astype(np.uint16), ELEMENT_ARRAY_BUFFER), "material": mats[m]})
    return b.add("meshes", {"name": "mannequin", "primitives": prims})


def _vrm_extension(rig: Rig, bone_nodes: list[int]) -> dict:
    return {
        "specVersion": "1.0",
        "meta": {
            "name": NAME, "version": "1", "authors": list(AUTHORS),
            "copyrightInformation": "Made by code in ChoreoGraph Live (engine/export/mannequin.py); "
                                    "no third-party assets",
            "licenseUrl": LICENSE_URL, "avatarPermission": "everyone", "commercialUsage": "corporation",
            "creditNotation": "unnecessary", "allowRedistribution": True,
            "modification": "allowModificationRedistribution",
            "allowExcessivelyViolentUsage": False, "allowExcessivelySexualUsage": False,
            "allowPoliticalOrReligiousUsage": False, "allowAntisocialOrHateUsage": False,
        },
        "humanoid": {"humanBones": {n: {"node": bone_nodes[k]} for k, n in enumerate(rig.bone_names)}},
    }


def _build(rig: Rig) -> tuple[GltfBuilder, list[int]]:
    b = GltfBuilder()
    b.use_extension("VRMC_vrm")
    bones = add_bone_nodes(b, rig.rest_heads, rig.bone_names, rig.bone_parents)
    mesh = _add_mesh(b, rig)
    ibm = np.zeros((rig.n_bones, 16), np.float32)  # column-major translation by -head (rest rotations: identity)
    ibm[:, [0, 5, 10, 15]] = 1.0
    ibm[:, 12:15] = -rig.rest_heads
    skin = b.add("skins", {"name": "mannequin", "joints": bones, "skeleton": bones[0],
                           "inverseBindMatrices": b.accessor(ibm)})
    body = b.add("nodes", {"name": "mannequin", "mesh": mesh, "skin": skin})
    b.doc["scene"] = 0
    b.doc["scenes"] = [{"name": "mannequin", "nodes": [bones[k] for k, p in enumerate(rig.bone_parents) if p < 0]
                        + [body]}]
    b.doc["extensions"] = {"VRMC_vrm": _vrm_extension(rig, bones)}
    return b, bones


def mannequin_vrm(rig: Rig = CANONICAL_RIG) -> bytes:
    """The mannequin as a .vrm file (GLB with VRMC_vrm 1.0), T-pose on ``rig``."""
    return _build(rig)[0].glb()


def mannequin_glb(rotations: np.ndarray, root: np.ndarray, fps: float, rig: Rig = CANONICAL_RIG) -> bytes:
    """The mannequin with a dance as its glTF animation (any glTF viewer plays it; it is still a valid VRM).

    rotations: (T, B, 4) local bone rotations (x, y, z, w) on ``rig``; root: (T, 3) the hips' head, metres."""
    b, bones = _build(rig)
    add_animation(b, bones, rotations, root, fps)
    return b.glb()
