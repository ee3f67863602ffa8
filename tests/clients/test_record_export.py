"""`choreograph record -o OUT.vrma / OUT.glb` (clients/record.py): the streamed rotations against the hello's
rest pose, valid for the official glTF validator, posing what was streamed; unknown extensions refused."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from clients.record import Recording, save
from engine.errors import ConfigError
from engine.motion.bones import BONE_NAMES, BONE_PARENTS, forward_kinematics
from engine.motion.canonical import CANONICAL_RIG, CANONICAL_SKELETON
from engine.wire import Hello

TESTS = Path(__file__).resolve().parents[1]


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


gltf_validator = _load("gltf_validator", TESTS / "engine" / "export" / "gltf_validator.py")
gltf_tests = _load("gltf_export_tests", TESTS / "engine" / "export" / "test_gltf_export.py")


def recording(rotations: bool = True, floor_y: float = 0.0) -> tuple[Recording, np.ndarray]:
    """A canonical stream as the server sends it (positions = forward kinematics of the rotations), and the
    joints relative to the floor."""
    q, root = gltf_tests.plausible_motion(30, seed=7)
    world = forward_kinematics(CANONICAL_RIG, q, root)[0]
    sk = CANONICAL_SKELETON
    hello = Hello(fps=20, joint_names=sk.joint_names, parents=sk.parents,
                  rest_offsets=np.zeros((sk.n_joints, 3), np.float32), latency_s=4.0, state="streaming",
                  skeleton=sk.name, bone_names=BONE_NAMES if rotations else (),
                  bone_parents=BONE_PARENTS if rotations else (),
                  bone_rest=CANONICAL_RIG.rest_heads.astype(np.float32) if rotations else np.zeros((0, 3), np.float32),
                  floor_y=floor_y)
    pos = (world + [0.0, floor_y, 0.0]).astype(np.float32)
    rot = q.astype(np.float32) if rotations else np.zeros((30, 0, 4), np.float32)
    rec = Recording(hello, np.arange(30) / 20, pos, rot, np.ones(30, bool), 1)
    return rec, world


@pytest.mark.parametrize("ext", [".vrma", ".glb"])
def test_recorded_rotations_make_valid_files_that_pose_the_stream(ext, tmp_path):
    rec, world = recording(floor_y=0.25)
    out = save(rec, tmp_path / f"rec{ext}")
    data = out.read_bytes()
    codes = gltf_validator.assert_valid(gltf_validator.validate(data, tmp_path / f"check{ext}"))
    assert set(codes) <= {"UNSUPPORTED_EXTENSION", "NODE_EMPTY"}
    back, fps = gltf_tests.fk_of_file(data, "VRMC_vrm_animation" if ext == ".vrma" else "VRMC_vrm")
    assert fps == pytest.approx(20.0)
    assert np.linalg.norm(back - world, axis=-1).max() < 0.01  # feet on the file's floor, y = 0


def test_a_stream_without_rotations_is_solved_from_its_positions(tmp_path):
    rec, world = recording(rotations=False)
    back, _ = gltf_tests.fk_of_file(save(rec, tmp_path / "rec.vrma").read_bytes(), "VRMC_vrm_animation")
    assert back.shape == world.shape and np.isfinite(back).all()


def test_unknown_recording_formats_are_refused(tmp_path):
    rec, _ = recording()
    with pytest.raises(ConfigError) as e:
        save(rec, tmp_path / "rec.fbx")
    assert all(k in str(e.value) for k in (".bvh", ".npz", ".vrma", ".glb"))
    assert not (tmp_path / "rec.fbx").exists()
