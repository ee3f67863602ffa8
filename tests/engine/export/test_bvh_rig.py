"""BVH on the canonical rig (engine/export/bvh_rig.py): T-pose OFFSETs, rotations only, and forward kinematics of
the file (this project's parser and an independent reader) giving back the dance's joints within 1 cm."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from engine.errors import InputError
from engine.export.bvh_rig import rig_joint_names, rotations_to_bvh
from engine.export.formats import bvh_text, rig_motion
from engine.motion import bvh
from engine.motion.bones import BONE_NAMES
from engine.motion.canonical import CANONICAL_RIG, CANONICAL_SKELETON, retarget_world
from engine.motion.skeleton import DWM_SKELETON


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


HERE = Path(__file__).resolve().parent
gltf_tests = _load("gltf_export_tests", HERE / "test_gltf_export.py")
bvh_tests = _load("bvh_reference_reader", HERE.parents[1] / "engine" / "motion" / "test_bvh.py")


def errors_cm(text: str, world: np.ndarray) -> np.ndarray:
    """Distances (T, 21) in cm between the file's joints (forward kinematics) and ``world``."""
    data = bvh.parse_bvh(text)
    fk = bvh.forward_kinematics(data)
    order = [list(data.joint_names).index(n) for n in CANONICAL_SKELETON.joint_names]
    return 100 * np.linalg.norm(fk[:, order] - world, axis=-1)


def test_the_hierarchy_is_the_rig_in_its_t_pose():
    names, parents, offsets, bones = rig_joint_names(CANONICAL_RIG)
    assert set(CANONICAL_SKELETON.joint_names) <= set(names) and len(set(names)) == len(names)
    assert sorted(b for b in bones if b >= 0) == list(range(len(BONE_NAMES)))
    q, root = gltf_tests.plausible_motion(3)
    data = bvh.parse_bvh(rotations_to_bvh(CANONICAL_RIG, q, root, 20))
    assert data.joint_names == tuple(names) and data.parents == tuple(parents)
    assert [len(c) for c in data.channels] == [6] + [3] * (len(names) - 1)  # only the root translates
    rest = data.offsets.copy()
    for j, p in enumerate(parents):
        if p >= 0:
            rest[j] += rest[p]
    rest_joints = CANONICAL_RIG.rest_joints()
    for j, n in enumerate(CANONICAL_SKELETON.joint_names):  # the OFFSETs are the T-pose
        assert np.allclose(rest[names.index(n)] - rest[0], rest_joints[j] - CANONICAL_RIG.rest_heads[0], atol=1e-6)


def test_forward_kinematics_of_the_bvh_gives_a_canonical_dance():
    world = gltf_tests.canonical_dance(100, seed=5)
    text = bvh_text(world, CANONICAL_SKELETON, 20)
    err = errors_cm(text, world)
    assert err.max() < 1.0, f"max {err.max():.3f} cm, median {np.median(err):.4f} cm"
    names, back = bvh_tests.independent_read(text)  # a reader written from the BVH description alone
    order = [names.index(n) for n in CANONICAL_SKELETON.joint_names]
    assert np.abs(back[:, order] - world).max() < 0.01


def test_a_real_take_retargeted_onto_the_rig_round_trips(default_library):
    k = next((i for i, n in enumerate(default_library.names) if "DANCE_C_2" in n), 0)
    take = np.asarray(default_library.joints[k][:400], np.float64)
    world = take if default_library.skeleton == CANONICAL_SKELETON else retarget_world(take)[0]
    err = errors_cm(bvh_text(world, CANONICAL_SKELETON, 20), world)
    assert err.max() < 1.0, f"max {err.max():.3f} cm, median {np.median(err):.4f} cm"


def test_other_skeletons_keep_their_own_joints():
    world = gltf_tests.canonical_dance(5)
    assert bvh_text(world, DWM_SKELETON, 20) == bvh.positions_to_bvh(world, DWM_SKELETON, 20)


def test_bad_input_is_refused():
    q, root = rig_motion(gltf_tests.canonical_dance(4), CANONICAL_SKELETON)
    with pytest.raises(InputError, match="Euler order"):
        rotations_to_bvh(CANONICAL_RIG, q, root, 20, order="XXY")
    with pytest.raises(InputError, match="hips positions"):
        rotations_to_bvh(CANONICAL_RIG, q, root[:2], 20)
