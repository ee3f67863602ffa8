"""Bone rotations from joint positions: rest pose, FK round trip on library dances, unit and continuous
quaternions, twist without spin, a known pose."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from engine.errors import ConfigError
from engine.motion.bones import (
    BONE_NAMES,
    BONE_PARENTS,
    BoneSolver,
    Rig,
    build_rig,
    forward_kinematics,
    has_rig,
    nlerp,
    quat_matrix,
    solve_rotations,
    solve_world,
)
from engine.motion.skeleton import DWM_SKELETON, Skeleton

DANCES = ("DANCE_C_2", "DANCE_R_4", "DANCE_T_5", "DANCE_W_20")
B = {n: i for i, n in enumerate(BONE_NAMES)}


@pytest.fixture(scope="module")
def rig(default_library) -> Rig:
    return build_rig(default_library.skeleton, np.concatenate([j[::10] for j in default_library.joints]))


@pytest.fixture(scope="module")
def dances(default_library) -> dict[str, np.ndarray]:
    return {n: default_library.joints[default_library.names.index(n)].astype(np.float64) for n in DANCES}


def _root(world: np.ndarray) -> np.ndarray:
    return world[:, DWM_SKELETON.index("pelvis")]


def test_rest_pose_is_a_t_pose_on_the_floor_with_identity_rotations(rig):
    assert rig.bone_names == BONE_NAMES and rig.bone_parents == BONE_PARENTS
    assert {"hips", "spine", "chest", "neck", "head", "leftUpperArm", "rightFoot"} <= set(BONE_NAMES)
    h = {n: rig.rest_heads[i] for n, i in B.items()}
    assert h["hips"][0] == 0 and h["hips"][2] == 0 and h["head"][1] > h["neck"][1] > h["chest"][1] > h["hips"][1]
    for s, sign in (("left", 1), ("right", -1)):
        arm = h[f"{s}Hand"] - h[f"{s}UpperArm"]
        assert arm[0] * sign > 0.3 and abs(arm[1]) < 1e-9 and abs(arm[2]) < 1e-9  # arms out along +-x
        leg = h[f"{s}Foot"] - h[f"{s}UpperLeg"]
        assert leg[1] < -0.6 and abs(leg[0]) < 1e-9 and abs(leg[2]) < 1e-9  # legs straight down
    joints = rig.rest_joints()
    feet = [DWM_SKELETON.index(f"{s}_{n}") for s in ("left", "right") for n in ("heel", "toe")]
    assert joints[feet, 1].min() == pytest.approx(0.0, abs=1e-9)  # soles on y = 0
    toe, heel = joints[DWM_SKELETON.index("left_toe")], joints[DWM_SKELETON.index("left_heel")]
    assert toe[2] > heel[2] and abs(toe[1] - heel[1]) < 1e-9  # feet flat, pointing forward (+z)
    q = solve_rotations(rig, joints[None] + [0.3, 0.2, -1.0])
    assert np.allclose(q[0], [0, 0, 0, 1], atol=1e-6)
    assert rig.floor_y < 0  # the library's feet stand below its origin


def test_fk_of_solved_rotations_on_library_dances_gives_back_poses_the_rig_can_take(rig, dances):
    """FK(solve(x)) is the dance as the rig performs it; solving that again and FK gives it back within 1 cm
    (in fact within a micrometre): the solver is exact on every pose the rest skeleton can take."""
    for name, world in dances.items():
        q = solve_rotations(rig, world)
        rigid, _ = forward_kinematics(rig, q, _root(world))
        again, _ = forward_kinematics(rig, solve_rotations(rig, rigid), _root(world))
        err = np.linalg.norm(again - rigid, axis=-1)
        assert err.max() < 0.01, name
        assert err.max() < 1e-5, name


def test_fk_on_raw_dances_points_every_bone_where_the_data_does(rig, dances):
    """On the recorded (non-rigid) data, FK reproduces each bone's direction exactly; what is left is the
    recorded bone lengths, which vary within a take (the rest rig has one length per bone)."""
    sk = DWM_SKELETON
    chains = [(sk.index(a), sk.index(b)) for a, b in (
        ("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"), ("right_wrist", "right_hand"),
        ("left_hip", "left_knee"), ("right_knee", "right_ankle"), ("left_ankle", "left_toe"),
        ("head_a", "head_b"), ("left_hip", "right_hip"))]
    for name, world in dances.items():
        fk, _ = forward_kinematics(rig, solve_rotations(rig, world), _root(world))
        for a, b in chains:
            u = world[:, b] - world[:, a]
            v = fk[:, b] - fk[:, a]
            cos = np.sum(u * v, -1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)
            assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 0.05, (name, sk.joint_names[b])
        err = np.linalg.norm(fk - world, axis=-1)
        assert err[:, sk.index("pelvis")].max() < 1e-6
        assert np.median(err) < 0.08, name  # the recorded lengths' spread, not the rotations


def test_random_rig_poses_round_trip(rig):
    """Random rotations of every bone but the chest and shoulders (the data cannot tell the chest's bend from
    the spine's, nor the neck base from the shoulders' centre, so the solver leaves those to the spine)."""
    rng = np.random.default_rng(3)
    rv = rng.normal(scale=0.5, size=(50, len(BONE_NAMES), 3))
    rv[:, [B["chest"], B["leftShoulder"], B["rightShoulder"]]] = 0.0
    q = Rotation.from_rotvec(rv.reshape(-1, 3)).as_quat().reshape(50, -1, 4)
    root = rng.normal(size=(50, 3))
    world, _ = forward_kinematics(rig, q, root)
    back, _ = forward_kinematics(rig, solve_rotations(rig, world), root)
    assert np.abs(back - world).max() < 1e-5


def test_quaternions_are_unit_and_hemisphere_continuous_also_across_batches(rig, dances):
    world = dances["DANCE_W_20"]
    q = solve_rotations(rig, world)
    assert q.dtype == np.float32 and q.shape == (world.shape[0], len(BONE_NAMES), 4)
    assert np.abs(np.linalg.norm(q, axis=-1) - 1).max() < 1e-5
    assert (np.sum(q[1:] * q[:-1], axis=-1) >= 0).all()
    rt = BoneSolver(rig)
    parts = np.concatenate([rt(world[i:i + 20]) for i in range(0, world.shape[0], 20)])
    assert np.allclose(parts, q, atol=1e-6)
    flipped = solve_rotations(rig, world[1:], previous=-q[0].astype(np.float64))
    assert (np.sum(flipped[0] * -q[0], axis=-1) >= 0).all()


def _pose(rig: Rig, bone_rot: dict[str, Rotation]) -> np.ndarray:
    q = np.zeros((1, len(BONE_NAMES), 4))
    q[..., 3] = 1.0
    for n, r in bone_rot.items():
        q[0, B[n]] = r.as_quat()
    return forward_kinematics(rig, q, rig.rest_heads[None, 0])[0]


def test_a_known_pose_left_arm_down_and_forearm_forward(rig):
    down = Rotation.from_euler("z", -90, degrees=True)  # +x (out) to -y (down): about +z, right-handed
    bend = Rotation.from_euler("y", -90, degrees=True)  # the elbow hinge of the left arm is -y
    world = _pose(rig, {"leftUpperArm": down, "leftLowerArm": bend})
    q = solve_rotations(rig, world)[0]
    assert np.allclose(q[B["leftUpperArm"]], down.as_quat(), atol=1e-5)
    assert np.allclose(q[B["leftLowerArm"]], bend.as_quat(), atol=1e-5)
    sk = DWM_SKELETON
    fore = world[0, sk.index("left_wrist")] - world[0, sk.index("left_elbow")]
    assert fore[2] > 0.1 and abs(fore[1]) < 1e-6  # the forearm points forward (+z) from the hanging upper arm
    others = [i for n, i in B.items() if n not in ("leftUpperArm", "leftLowerArm", "leftHand")]
    assert np.allclose(q[others], [0, 0, 0, 1], atol=1e-5)


def test_a_straight_limb_does_not_spin_and_a_bent_one_follows_its_plane(rig):
    """A straight arm swept around keeps the twist its parent gives it (no spin); bending it does not twist it."""
    ang = np.linspace(0, 160, 81)
    frames = [_pose(rig, {"leftUpperArm": Rotation.from_euler("zy", [-a, a / 2], degrees=True)})[0] for a in ang]
    w = solve_world(rig, np.stack(frames))[:, B["leftUpperArm"]]
    rel = np.swapaxes(w[:-1], -1, -2) @ w[1:]
    step = np.degrees(Rotation.from_matrix(rel).magnitude())
    assert step.max() < 6.0  # 2-3.5 degrees of swing per frame, smoothly: no twist flips
    bent = [_pose(rig, {"leftUpperArm": Rotation.from_euler("x", a, degrees=True),
                        "leftLowerArm": Rotation.from_euler("y", -60, degrees=True)})[0] for a in ang]
    q = solve_rotations(rig, np.stack(bent))
    want = Rotation.from_euler("x", ang[:, None], degrees=True).as_quat()
    assert np.allclose(np.abs(np.sum(q[:, B["leftUpperArm"]] * want, -1)), 1, atol=1e-5)  # the twist is recovered


def test_other_skeletons_are_refused_and_helpers_behave():
    other = Skeleton("three", ("a", "b", "c"), (-1, 0, 1))
    assert not has_rig(other) and has_rig(DWM_SKELETON)
    with pytest.raises(ConfigError, match="cannot solve bone rotations"):
        build_rig(other, np.zeros((2, 3, 3)))
    q0 = Rotation.from_euler("x", 10, degrees=True).as_quat()
    q1 = Rotation.from_euler("x", 30, degrees=True).as_quat()
    mid = nlerp(q0, -q1, 0.5)  # the other hemisphere is taken care of
    assert np.allclose(Rotation.from_quat(mid).as_euler("xyz", degrees=True), [20, 0, 0], atol=1e-4)
    assert np.allclose(quat_matrix(q1), Rotation.from_quat(q1).as_matrix())


def test_cross3_is_np_cross_bit_for_bit() -> None:
    """The solver's written-out cross product: np.cross's numbers, broadcasting as it does."""
    from engine.motion.bones import cross3

    rng = np.random.default_rng(11)
    a, b = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    np.testing.assert_array_equal(cross3(a, b), np.cross(a, b))
    np.testing.assert_array_equal(cross3(a, b[0]), np.cross(a, b[0]))  # (T, 3) x (3,)
    f32 = a.astype(np.float32)
    assert cross3(f32, f32[::-1]).dtype == np.float32
    np.testing.assert_array_equal(cross3(f32, f32[::-1]), np.cross(f32, f32[::-1]))
