"""BVH parsing, forward kinematics and writing; the written files are checked with a separate parser."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from engine.errors import InputError
from engine.motion.bvh import bvh_skeleton, forward_kinematics, parse_bvh, positions_to_bvh
from engine.motion.skeleton import Skeleton

DWM_DIR = Path("/work/shared/data/dance-with-melody/DANCE_C_2")
CMU_FILE = Path("/work/shared/data/bvh/cmu_131_01.bvh")


# --------------------------------------------------------------- an independent BVH reader
# Written apart from engine.motion.bvh, in another style (recursive node dicts, one frame at a time,
# plain-Python rotations), following the Blender reading of BVH: local transform = T @ R with
# R the product of the rotation channels in listed order, and position channels standing in for
# the OFFSET components they name.
def _rot(axis: str, deg: float) -> list[list[float]]:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    if axis == "X":
        return [[1, 0, 0], [0, c, -s], [0, s, c]]
    if axis == "Y":
        return [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    return [[c, -s, 0], [s, c, 0], [0, 0, 1]]


def _mm(a: list[list[float]], b: list[list[float]]) -> list[list[float]]:
    return [[sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def _mv(a: list[list[float]], v: list[float]) -> list[float]:
    return [sum(a[i][k] * v[k] for k in range(3)) for i in range(3)]


def independent_read(text: str) -> tuple[list[str], np.ndarray]:
    """(joint names, (T, J, 3) world positions) of BVH text, End Sites left out."""
    words = text.split()
    pos = 0

    def take() -> str:
        nonlocal pos
        pos += 1
        return words[pos - 1]

    def node(name: str) -> dict:
        assert take() == "{"
        n: dict = {"name": name, "offset": [0.0, 0.0, 0.0], "channels": [], "kids": []}
        while True:
            w = take()
            if w == "OFFSET":
                n["offset"] = [float(take()) for _ in range(3)]
            elif w == "CHANNELS":
                n["channels"] = [take() for _ in range(int(take()))]
            elif w == "JOINT":
                n["kids"].append(node(take()))
            elif w == "End":
                take()
                assert take() == "{" and take() == "OFFSET"
                [take() for _ in range(3)]
                assert take() == "}"
            elif w == "}":
                return n

    assert take() == "HIERARCHY" and take() == "ROOT"
    root = node(take())
    assert take() == "MOTION" and take() == "Frames:"
    n_frames = int(take())
    assert take() == "Frame" and take() == "Time:"
    take()
    values = [float(w) for w in words[pos:]]
    order: list[dict] = []

    def flatten(n: dict) -> None:
        order.append(n)
        for k in n["kids"]:
            flatten(k)

    flatten(root)
    n_ch = sum(len(n["channels"]) for n in order)
    assert len(values) == n_frames * n_ch
    out = np.zeros((n_frames, len(order), 3))
    eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]

    def walk(n: dict, row: list[float], cursor: int, prot: list[list[float]], ppos: list[float],
             world: dict[str, list[float]]) -> int:
        t = list(n["offset"])
        r = eye
        for ch in n["channels"]:
            v = row[cursor]
            cursor += 1
            if ch.endswith("position"):
                t["XYZ".index(ch[0])] = v
            else:
                r = _mm(r, _rot(ch[0], v))
        p = [a + b for a, b in zip(ppos, _mv(prot, t), strict=True)]
        wr = _mm(prot, r)
        world[n["name"]] = p
        for k in n["kids"]:
            cursor = walk(k, row, cursor, wr, p, world)
        return cursor

    for f in range(n_frames):
        world: dict[str, list[float]] = {}
        used = walk(root, values[f * n_ch:(f + 1) * n_ch], 0, eye, [0.0, 0.0, 0.0], world)
        assert used == n_ch
        out[f] = [world[n["name"]] for n in order]
    return [n["name"] for n in order], out


# ------------------------------------------------------------------------ hand-made files
def two_joint_bvh(root_channels: str, child_channels: str, values: list[float],
                  child_offset: str = "1 0 0", end_site: str = "0 0 2") -> str:
    nr, nc = len(root_channels.split()), len(child_channels.split())
    return f"""HIERARCHY
ROOT Hips
{{
  OFFSET 0 0 0
  CHANNELS {nr} {root_channels}
  JOINT Arm
  {{
    OFFSET {child_offset}
    CHANNELS {nc} {child_channels}
    End Site
    {{
      OFFSET {end_site}
    }}
  }}
}}
MOTION
Frames: 1
Frame Time: 0.04
{' '.join(map(str, values))}
"""


def test_parse_structure_and_fk_translation_only() -> None:
    text = two_joint_bvh("Xposition Yposition Zposition Zrotation Yrotation Xrotation", "Zrotation Yrotation Xrotation",
                         [1, 2, 3, 0, 0, 0, 0, 0, 0])
    b = parse_bvh(text)
    assert b.joint_names == ("Hips", "Arm") and b.parents == (-1, 0)
    assert b.channels[0] == ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
    assert b.end_site_parents == (1,)
    assert b.fps == 25.0 and b.n_frames == 1
    x = forward_kinematics(b)
    np.testing.assert_allclose(x[0], [[1, 2, 3], [2, 2, 3]], atol=1e-12)
    xe = forward_kinematics(b, end_sites=True)
    np.testing.assert_allclose(xe[0, 2], [2, 2, 5], atol=1e-12)


def test_zyx_rotation_known_answer() -> None:
    # root turned 90 degrees about z: the child offset (1, 0, 0) points along +y
    text = two_joint_bvh("Xposition Yposition Zposition Zrotation Yrotation Xrotation", "Zrotation Yrotation Xrotation",
                         [0, 0, 0, 90, 0, 0, 0, 0, 0])
    x = forward_kinematics(parse_bvh(text), end_sites=True)[0]
    np.testing.assert_allclose(x[1], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(x[2], [0, 1, 2], atol=1e-12)


def test_xyz_order_differs_from_zyx_known_answers() -> None:
    # X=90 then Y=90 applied to (1, 0, 0): Rx(90) @ Ry(90) @ (1,0,0) = Rx(90) @ (0,0,-1) = (0, 1, 0)
    xyz = two_joint_bvh("Xposition Yposition Zposition Xrotation Yrotation Zrotation", "Xrotation Yrotation Zrotation",
                        [0, 0, 0, 90, 90, 0, 0, 0, 0])
    np.testing.assert_allclose(forward_kinematics(parse_bvh(xyz))[0, 1], [0, 1, 0], atol=1e-12)
    # the same angles listed Y then X: Ry(90) @ Rx(90) @ (1,0,0) = Ry(90) @ (1,0,0) = (0, 0, -1)
    yx = two_joint_bvh("Xposition Yposition Zposition Yrotation Xrotation Zrotation", "Xrotation Yrotation Zrotation",
                       [0, 0, 0, 90, 90, 0, 0, 0, 0])
    np.testing.assert_allclose(forward_kinematics(parse_bvh(yx))[0, 1], [0, 0, -1], atol=1e-12)


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_every_euler_order_matches_independent_reader(order: str) -> None:
    rot = " ".join(f"{a}rotation" for a in order)
    rng = np.random.default_rng(len(order) + ord(order[0]) * 7 + ord(order[1]))
    vals = [0.3, -0.2, 0.1, *rng.uniform(-170, 170, 3), *rng.uniform(-170, 170, 3)]
    text = two_joint_bvh(f"Xposition Yposition Zposition {rot}", rot, vals, child_offset="0.2 0.7 -0.4")
    names, ref = independent_read(text)
    np.testing.assert_allclose(forward_kinematics(parse_bvh(text)), ref, atol=1e-12)


def test_position_channels_on_a_joint_replace_the_offset_in_any_channel_order() -> None:
    text = two_joint_bvh("Zrotation Xposition Yposition Zposition Yrotation Xrotation",
                         "Xrotation Yposition Xposition Zposition Zrotation Yrotation",
                         [90, 1, 0, 0, 0, 0, 0, 5, 3, 0, 0, 0], child_offset="9 9 9")
    x = forward_kinematics(parse_bvh(text))[0]
    # child translation (3, 5, 0) replaces the offset, then the root's 90-degree z turn: (-5, 3, 0)
    np.testing.assert_allclose(x, [[1, 0, 0], [1 - 5, 3, 0]], atol=1e-12)
    np.testing.assert_allclose(independent_read(text)[1][0], x, atol=1e-12)


def test_skeleton_from_bvh_is_shared_by_equal_hierarchies() -> None:
    a = bvh_skeleton(parse_bvh(two_joint_bvh("Xposition Yposition Zposition", "Zrotation", [0, 0, 0, 0])))
    b = bvh_skeleton(parse_bvh(two_joint_bvh("Xposition Yposition Zposition", "Xrotation", [1, 1, 1, 5])))
    assert a == b and a.name.startswith("bvh:2:")


@pytest.mark.parametrize("bad, why", [
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\n\n", "OFFSET"),
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Wrotation\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\n0\n",
     "unknown channel"),
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\n}\nMOTION\nFrames: 2\nFrame Time: 0.1\n0\n",
     "expected 2 frames"),
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\nnan\n", "NaN"),
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\n}\nMOTION\nFrames: 0\nFrame Time: 0.1\n", "no frames"),
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\nabc\n",
     "non-numeric"),
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\nMOTION\nFrames: 1\nFrame Time: 0.1\n0\n", "missing"),
    ("hello", "HIERARCHY"),
])
def test_malformed_bvh_raises_input_error(bad: str, why: str) -> None:
    with pytest.raises(InputError, match=why):
        parse_bvh(bad)


def test_cmu_file_parses_and_matches_independent_reader() -> None:
    text = CMU_FILE.read_text()
    b = parse_bvh(text)
    assert b.n_joints == 31 and b.n_frames == 994 and b.fps == 120.0
    names, ref = independent_read("\n".join(text.splitlines()[:187 + 40]).replace("Frames: 994", "Frames: 40"))
    assert tuple(names) == b.joint_names
    np.testing.assert_allclose(forward_kinematics(b)[:40], ref, atol=1e-9)


# --------------------------------------------------------------------------------- writer
def _check_blender_syntax(text: str, n_frames: int) -> None:
    lines = [s.strip() for s in text.splitlines()]
    assert lines[0] == "HIERARCHY" and lines[1].startswith("ROOT ")
    assert "End Site" in lines and "MOTION" in lines
    m = lines.index("MOTION")
    assert lines[m + 1] == f"Frames: {n_frames}" and lines[m + 2].startswith("Frame Time: ")
    assert len(lines) == m + 3 + n_frames


def test_round_trip_on_dance_with_melody_within_1mm() -> None:
    from stream.storage.importers.dwm import read_performance

    perf = read_performance(DWM_DIR)
    world = perf.world()
    text = positions_to_bvh(world, perf.skeleton, 20.0)
    _check_blender_syntax(text, perf.n_frames)
    names, back = independent_read(text)
    idx = [names.index(n) for n in perf.skeleton.joint_names]
    err = np.linalg.norm(back[:, idx] - world, axis=-1)
    assert err.max() < 1e-3, f"round-trip error {err.max() * 1000:.3f} mm"
    # bones of recorded data stretch: rotations alone cannot hold them (centimetres off)
    rot_only = parse_bvh(positions_to_bvh(world, perf.skeleton, 20.0, translations="root"))
    e2 = np.linalg.norm(forward_kinematics(rot_only)[:, idx] - world, axis=-1)
    assert e2.max() > 0.01


def test_rigid_motion_is_written_with_rotations_only() -> None:
    b = parse_bvh(CMU_FILE.read_text())
    world = forward_kinematics(b)[::8] * 0.05644
    skel = bvh_skeleton(b)
    text = positions_to_bvh(world, skel, 15.0, order="ZXY")
    assert text.count("Xposition") == 1  # root only
    assert "Zrotation Xrotation Yrotation" in text
    names, back = independent_read(text)
    assert tuple(names) == skel.joint_names  # same depth-first order as the source
    np.testing.assert_allclose(back, world, atol=1e-5)


def test_multi_child_joint_rotation_is_recovered_by_best_fit() -> None:
    skel = Skeleton("t", ("pelvis", "a", "b", "c", "a2"), (-1, 0, 0, 0, 1))
    rest = np.array([[0, 0, 0], [0.2, -0.1, 0], [-0.2, -0.1, 0], [0, 0.5, 0.1], [0.2, -0.6, 0]], float)
    rng = np.random.default_rng(3)
    frames = [rest]
    true_r = [np.eye(3)]
    for _ in range(30):
        q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        q *= np.sign(np.linalg.det(q))
        frames.append(rest @ q.T + rng.normal(size=3))
        true_r.append(q)
    world = np.stack(frames)
    text = positions_to_bvh(world, skel, 30.0)
    assert text.count("Xposition") == 1
    names, back = independent_read(text)
    assert names == ["pelvis", "a", "a2", "b", "c"]  # depth first
    np.testing.assert_allclose(back[:, [0, 1, 3, 4, 2]], world, atol=1e-5)
    b = parse_bvh(text)
    rz, ry, rx = b.motion[:, 3], b.motion[:, 4], b.motion[:, 5]
    for t in (5, 17):
        r = np.array(_mm(_mm(_rot("Z", rz[t]), _rot("Y", ry[t])), _rot("X", rx[t])))
        np.testing.assert_allclose(r, true_r[t], atol=1e-6)


def test_writer_rejects_bad_input() -> None:
    skel = Skeleton("t", ("r", "c"), (-1, 0))
    with pytest.raises(InputError):
        positions_to_bvh(np.zeros((3, 3, 3)), skel, 20.0)
    with pytest.raises(InputError):
        positions_to_bvh(np.full((3, 2, 3), np.nan), skel, 20.0)
    with pytest.raises(InputError):
        positions_to_bvh(np.zeros((3, 2, 3)), skel, 20.0, order="XXY")
