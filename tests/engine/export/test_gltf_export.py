"""engine/export: the GLB writer's layout, the mannequin .vrm, the .vrma and .glb of a dance read back (forward
kinematics of the file's rotations on the file's rest nodes gives the dance's joints), and the official validator."""

from __future__ import annotations

import dataclasses
import importlib.util
import struct
from pathlib import Path

import numpy as np
import pytest

from engine.errors import ConfigError, InputError
from engine.export.formats import FORMATS, output_format, rig_bytes, rig_motion
from engine.export.gltf import ARRAY_BUFFER, GltfBuilder, accessor_array, read_glb
from engine.export.mannequin import mannequin_glb, mannequin_vrm
from engine.export.vrma import vrma_bytes
from engine.motion.bones import BONE_NAMES, BONE_PARENTS, forward_kinematics, quat_matrix
from engine.motion.canonical import CANONICAL_RIG, CANONICAL_SKELETON, project_to_rig

_spec = importlib.util.spec_from_file_location("gltf_validator", Path(__file__).with_name("gltf_validator.py"))
assert _spec is not None and _spec.loader is not None
gltf_validator = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gltf_validator)


def plausible_motion(n: int = 60, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Seeded smooth random rotations (T, 19, 4) (up to ~70 degrees a bone, any hips yaw) and hips (T, 3)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n)[:, None] / 20.0
    axes = rng.normal(size=(len(BONE_NAMES), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    amp, freq, phase = rng.uniform(0.2, 1.2, len(BONE_NAMES)), rng.uniform(0.3, 1.5, len(BONE_NAMES)), \
        rng.uniform(0, 6.3, len(BONE_NAMES))
    ang = amp * np.sin(2 * np.pi * freq * t + phase)  # (T, B)
    ang[:, 0] = 1.5 * t[:, 0]  # the hips turn about y
    axes[0] = [0.0, 1.0, 0.0]
    q = np.concatenate([np.sin(ang / 2)[..., None] * axes, np.cos(ang / 2)[..., None]], axis=-1)
    root = np.c_[0.3 * np.sin(t[:, 0]), 0.95 + 0.03 * np.sin(6 * t[:, 0]), 0.2 * t[:, 0]]
    return q, root


def canonical_dance(n: int = 60, seed: int = 0) -> np.ndarray:
    """Joint positions (T, 21, 3) as a canonical library holds them: plausible rotations posed on the canonical
    rig, projected onto what the rotation solver reads (random shoulder bones move the shoulder centre off the
    neck, which the solver takes as the same point)."""
    q, root = plausible_motion(n, seed)
    return project_to_rig(CANONICAL_RIG, forward_kinematics(CANONICAL_RIG, q, root)[0])[0]


def scene_of(doc: dict, binary: bytes, frame: int | None = None) -> dict[int, np.ndarray]:
    """World 4x4 matrix of every node of the default scene (rest, or the animation's ``frame``)."""
    rot: dict[int, np.ndarray] = {}
    trans: dict[int, np.ndarray] = {}
    if frame is not None:
        an = doc["animations"][0]
        for ch in an["channels"]:
            out = accessor_array(doc, binary, an["samplers"][ch["sampler"]]["output"])
            (rot if ch["target"]["path"] == "rotation" else trans)[ch["target"]["node"]] = out[frame]
    world: dict[int, np.ndarray] = {}

    def walk(i: int, parent: np.ndarray) -> None:
        node = doc["nodes"][i]
        local = np.eye(4)
        local[:3, 3] = trans.get(i, node.get("translation", [0.0, 0.0, 0.0]))
        local[:3, :3] = quat_matrix(rot.get(i, node.get("rotation", [0.0, 0.0, 0.0, 1.0])))
        world[i] = parent @ local
        for c in node.get("children", []):
            walk(c, world[i])

    for r in doc["scenes"][doc.get("scene", 0)]["nodes"]:
        walk(r, np.eye(4))
    return world


def humanoid_nodes(doc: dict, ext: str) -> list[int]:
    bones = doc["extensions"][ext]["humanoid"]["humanBones"]
    assert set(bones) == set(BONE_NAMES)
    return [bones[n]["node"] for n in BONE_NAMES]


def animation_arrays(doc: dict, binary: bytes, nodes: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times (T,), rotations (T, B, 4) in bone order, hips translation (T, 3)) of the first animation."""
    an = doc["animations"][0]
    rot: dict[int, np.ndarray] = {}
    hips = None
    inputs = set()
    for ch in an["channels"]:
        s = an["samplers"][ch["sampler"]]
        assert s["interpolation"] == "LINEAR"
        inputs.add(s["input"])
        out = accessor_array(doc, binary, s["output"])
        if ch["target"]["path"] == "rotation":
            rot[ch["target"]["node"]] = out
        else:
            assert ch["target"] == {"node": nodes[0], "path": "translation"}  # only the hips translate
            hips = out
    assert len(inputs) == 1 and hips is not None and set(rot) == set(nodes)
    return accessor_array(doc, binary, inputs.pop()), np.stack([rot[n] for n in nodes], axis=1), hips


def fk_of_file(data: bytes, ext: str) -> tuple[np.ndarray, float]:
    """Joints (T, 21, 3) from the file alone: its rest nodes as the rig, its rotations and hips; and its fps."""
    doc, binary = read_glb(data)
    nodes = humanoid_nodes(doc, ext)
    rest = scene_of(doc, binary)
    for n in nodes:
        assert np.allclose(rest[n][:3, :3], np.eye(3)), "rest nodes must be unrotated (VRM 1.0 normalised)"
    rig = dataclasses.replace(CANONICAL_RIG, rest_heads=np.stack([rest[n][:3, 3] for n in nodes]))
    times, q, hips = animation_arrays(doc, binary, nodes)
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-6)
    fps = (len(times) - 1) / float(times[-1])
    return forward_kinematics(rig, q, hips)[0], fps


# ------------------------------------------------------------------------------------------ the GLB writer
def test_glb_layout_is_aligned_and_reads_back():
    b = GltfBuilder()
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0]], np.float32)
    j = b.accessor(np.array([1, 2, 3], np.uint8))  # 3 bytes: the next view must still start aligned
    p = b.accessor(pos, ARRAY_BUFFER, bounds=True)
    b.add("meshes", {"primitives": [{"attributes": {"POSITION": p}}]})
    data = b.glb()
    magic, version, length = struct.unpack("<4sII", data[:12])
    assert (magic, version, length) == (b"glTF", 2, len(data)) and len(data) % 4 == 0
    json_len = struct.unpack("<I", data[12:16])[0]
    assert json_len % 4 == 0
    doc, binary = read_glb(data)
    assert all(v["byteOffset"] % 4 == 0 for v in doc["bufferViews"])
    assert doc["bufferViews"][doc["accessors"][p]["bufferView"]]["byteStride"] == 12
    assert doc["accessors"][p]["min"] == [0.0, 0.0, 0.0] and doc["accessors"][p]["max"] == [1.0, 2.0, 0.0]
    assert np.array_equal(accessor_array(doc, binary, p), pos)
    assert list(accessor_array(doc, binary, j)) == [1, 2, 3]
    assert doc["buffers"][0]["byteLength"] <= len(binary)


def test_glb_writer_refuses_what_gltf_cannot_hold():
    b = GltfBuilder()
    with pytest.raises(InputError, match="float32"):
        b.accessor(np.zeros((2, 3)))
    with pytest.raises(InputError, match="NaN"):
        b.accessor(np.array([[0.0, np.nan, 0.0]], np.float32))
    with pytest.raises(InputError, match="multiple of 4"):
        b.accessor(np.zeros((4, 3), np.uint8), ARRAY_BUFFER)
    with pytest.raises(InputError, match="GLB"):
        read_glb(b"glTF" + b"\0" * 30)


# ------------------------------------------------------------------------------------------- the mannequin
def test_mannequin_is_a_deterministic_small_vrm_1_0():
    data = mannequin_vrm()
    assert data == mannequin_vrm() and len(data) < 1_000_000
    doc, binary = read_glb(data)
    vrm = doc["extensions"]["VRMC_vrm"]
    assert vrm["specVersion"] == "1.0" and doc["extensionsUsed"] == ["VRMC_vrm"]
    meta = vrm["meta"]
    assert meta["authors"] == ["ChoreoGraph Live"] and meta["licenseUrl"].startswith("https://vrm.dev/licenses/1.0")
    for key in ("name", "avatarPermission", "commercialUsage", "creditNotation", "modification"):
        assert isinstance(meta[key], str) and meta[key]
    nodes = humanoid_nodes(doc, "VRMC_vrm")
    assert [doc["nodes"][n]["name"] for n in nodes] == list(BONE_NAMES)
    for b, p in enumerate(BONE_PARENTS):  # the node tree is the humanoid's
        if p >= 0:
            assert nodes[b] in doc["nodes"][nodes[p]]["children"]
    world = scene_of(doc, binary)
    heads = np.stack([world[n][:3, 3] for n in nodes])
    assert np.allclose(heads, CANONICAL_RIG.rest_heads, atol=1e-6)
    skin = doc["skins"][0]
    ibm = accessor_array(doc, binary, skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
    for k, n in enumerate(skin["joints"]):  # bind pose == rest pose: world @ inverse bind = identity
        assert np.allclose(world[n] @ ibm[k], np.eye(4), atol=1e-6)
    lo = np.full(3, np.inf)
    hi = -lo
    bones_used = set()
    for prim in doc["meshes"][0]["primitives"]:
        pos = accessor_array(doc, binary, prim["attributes"]["POSITION"])
        acc = doc["accessors"][prim["attributes"]["POSITION"]]
        assert np.allclose(acc["min"], pos.min(axis=0)) and np.allclose(acc["max"], pos.max(axis=0))
        w = accessor_array(doc, binary, prim["attributes"]["WEIGHTS_0"])
        jnt = accessor_array(doc, binary, prim["attributes"]["JOINTS_0"])
        assert np.allclose(w.sum(axis=1), 1.0) and jnt.max() < len(skin["joints"])
        nrm = accessor_array(doc, binary, prim["attributes"]["NORMAL"])
        assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
        idx = accessor_array(doc, binary, prim["indices"])
        assert idx.size % 3 == 0 and idx.max() < len(pos)
        lo, hi = np.minimum(lo, pos.min(axis=0)), np.maximum(hi, pos.max(axis=0))
        bones_used |= set(jnt[:, 0].tolist())
    assert bones_used == set(range(len(BONE_NAMES)))  # every bone carries a segment
    assert abs(lo[1]) < 0.01 and 1.66 < hi[1] < 1.75  # feet on the floor, 1.70 m tall
    assert np.allclose(lo[0], -hi[0], atol=1e-4)  # left-right symmetric
    assert hi[2] > 0.15 and lo[2] > -0.15  # the feet point forward (+z)


def test_mannequin_and_dance_files_pass_the_official_validator(tmp_path):
    q, root = plausible_motion(40)
    files = {"mannequin.vrm": mannequin_vrm(), "dance.glb": mannequin_glb(q, root, 20),
             "dance.vrma": vrma_bytes(q, root, 20, CANONICAL_RIG.rest_heads)}
    for name, data in files.items():
        report = gltf_validator.validate(data, tmp_path / name)
        codes = gltf_validator.assert_valid(report)
        assert set(codes) <= {"UNSUPPORTED_EXTENSION", "NODE_EMPTY"}, f"{name}: {codes}"
        assert report["info"]["animationCount"] == (0 if name.endswith(".vrm") else 1)


# --------------------------------------------------------------------------------------- motion files
@pytest.mark.parametrize("ext", [".vrma", ".glb"])
def test_forward_kinematics_of_the_file_gives_the_dance(ext):
    world = canonical_dance(80, seed=3)
    q, root = rig_motion(world, CANONICAL_SKELETON)
    data = rig_bytes(ext, q, root, 20)
    assert data == rig_bytes(ext, q, root, 20)
    back, fps = fk_of_file(data, "VRMC_vrm_animation" if ext == ".vrma" else "VRMC_vrm")
    assert fps == pytest.approx(20.0)
    err = np.linalg.norm(back - world, axis=-1)
    assert back.shape == world.shape and err.max() < 0.01, f"max {err.max() * 100:.3f} cm"
    doc, _ = read_glb(data)
    t_acc = doc["accessors"][doc["animations"][0]["samplers"][0]["input"]]
    assert t_acc["count"] == 80 and t_acc["min"] == [0.0] and t_acc["max"][0] == pytest.approx(79 / 20)


def test_vrma_holds_only_the_humanoid():
    q, root = plausible_motion(10)
    doc, _ = read_glb(vrma_bytes(q, root, 20, CANONICAL_RIG.rest_heads))
    ext = doc["extensions"]["VRMC_vrm_animation"]
    assert doc["extensionsUsed"] == ["VRMC_vrm_animation"] and ext["specVersion"] == "1.0"
    assert len(doc["nodes"]) == len(BONE_NAMES) and "meshes" not in doc and "skins" not in doc
    assert len(doc["animations"]) == 1 and len(doc["animations"][0]["channels"]) == len(BONE_NAMES) + 1


def test_a_glb_from_another_rest_pose_is_rescaled_to_the_mannequin():
    q, root = plausible_motion(10)
    rest = CANONICAL_RIG.rest_heads * 0.5  # a half-size dancer standing on a floor at y = 0.2
    doc, binary = read_glb(rig_bytes(".glb", q, root * 0.5 + [0.0, 0.2, 0.0], 20, rest, floor_y=0.2))
    _, _, hips = animation_arrays(doc, binary, humanoid_nodes(doc, "VRMC_vrm"))
    assert np.allclose(hips, root, atol=1e-5)


def test_bad_motion_and_unknown_formats_are_refused():
    q, root = plausible_motion(5)
    with pytest.raises(InputError, match="rotations have shape"):
        vrma_bytes(q[:, :5], root, 20, CANONICAL_RIG.rest_heads)
    with pytest.raises(InputError, match="NaN"):
        vrma_bytes(np.where(q == q[0, 0, 0], np.nan, q), root, 20, CANONICAL_RIG.rest_heads)
    with pytest.raises(InputError, match="fps"):
        mannequin_glb(q, root, 0)
    with pytest.raises(ConfigError) as e:
        output_format("out/dance.fbx")
    assert "dance.fbx" in str(e.value) and all(k in str(e.value) for k in FORMATS)
    assert output_format("A.VRMA") == ".vrma"
    with pytest.raises(ConfigError, match="no extension"):
        output_format("dance.d/out", (".bvh", ".npz"))


def test_three_vrm_loads_the_mannequin_and_plays_the_vrma_on_it(tmp_path):
    """The viewer's own packages (web/node_modules: @pixiv/three-vrm, @pixiv/three-vrm-animation) load the shipped
    mannequin and apply a .vrma to it: its bones land where forward kinematics puts them."""
    import json
    import shutil
    import subprocess

    modules = gltf_validator.REPO / "web" / "node_modules"
    node = shutil.which("node")
    if node is None or not (modules / "@pixiv" / "three-vrm-animation" / "package.json").is_file():
        pytest.skip("needs node and the viewer's packages (cd web && npm ci)")
    world = canonical_dance(40, seed=11)
    q, root = rig_motion(world, CANONICAL_SKELETON)
    (tmp_path / "dance.vrma").write_bytes(vrma_bytes(q, root, 20, CANONICAL_RIG.rest_heads))
    (tmp_path / "mannequin.vrm").write_bytes(mannequin_vrm())
    frames = [0, 13, 39]
    run = subprocess.run([node, str(Path(__file__).with_name("three_vrm_check.mjs")), str(modules),
                          str(tmp_path / "mannequin.vrm"), str(tmp_path / "dance.vrma"), "20", *map(str, frames)],
                         capture_output=True, text=True, timeout=6 * gltf_validator.TIMEOUT, check=False)
    assert run.returncode == 0, run.stderr[-2000:]
    got = json.loads(run.stdout)
    assert got["meta"] == {"name": "ChoreoGraph mannequin", "metaVersion": "1"}
    assert sorted(got["names"]) == sorted(BONE_NAMES)
    _, heads = forward_kinematics(CANONICAL_RIG, q, root)
    order = [BONE_NAMES.index(n) for n in got["names"]]
    for f in frames:
        err = np.linalg.norm(np.array(got["frames"][str(f)]) - heads[f, order], axis=-1)
        assert err.max() < 0.01, f"frame {f}: three-vrm puts a bone {err.max() * 100:.2f} cm off"
