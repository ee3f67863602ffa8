"""`choreograph avatar` (the shipped mannequin is what the generator makes) and `choreograph dance -o OUT.vrma /
OUT.glb`: files the official glTF validator accepts, whose rotations pose the dance, and bad extensions."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from conftest import cut_song

from engine.choreography.dance import n_output_frames
from engine.export.formats import FORMATS, rig_motion
from engine.motion.bones import forward_kinematics
from engine.motion.canonical import CANONICAL_RIG
from stream.cli.avatar import SHIPPED
from stream.cli.main import main

HERE = Path(__file__).resolve().parent
CUT_S = 4.0


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


gltf_validator = _load("gltf_validator", HERE.parents[1] / "engine" / "export" / "gltf_validator.py")
gltf_tests = _load("gltf_export_tests", HERE.parents[1] / "engine" / "export" / "test_gltf_export.py")


@pytest.fixture(scope="module")
def music4(music_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return cut_song(music_dir / "Kevin_MacLeod_-_Vibe_Ace.hq.ogg", 40.0, CUT_S,
                    tmp_path_factory.mktemp("music") / "vibe_ace_4s.wav")


@pytest.fixture(scope="module")
def danced(music4: Path, tiny_library_path: Path, random_models_dir: Path,
           tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One dance (same music and seed) written as .npz, .vrma and .glb by the command."""
    d = tmp_path_factory.mktemp("export")
    args = ["--library", str(tiny_library_path), "--models", str(random_models_dir), "--k", "16", "--seed", "3"]
    out = {ext: d / f"dance{ext}" for ext in (".npz", ".vrma", ".glb")}
    for path in out.values():
        assert main(["dance", str(music4), "-o", str(path), *args]) == 0
    return out


def test_the_shipped_mannequin_is_what_the_generator_writes(tmp_path, capsys):
    out = tmp_path / "mannequin.vrm"
    assert main(["avatar", "-o", str(out)]) == 0
    assert out.read_bytes() == SHIPPED.read_bytes(), \
        "stream/assets/avatar/mannequin.vrm is stale: run choreograph avatar -o stream/assets/avatar/mannequin.vrm"
    assert SHIPPED.stat().st_size < 1_000_000
    assert main(["avatar", "-o", str(tmp_path / "mannequin.fbx")]) == 2
    assert "mannequin.fbx" in capsys.readouterr().err and not (tmp_path / "mannequin.fbx").exists()


def test_dance_files_pass_the_validator_and_pose_the_dance(danced, tiny_library, tmp_path):
    with np.load(danced[".npz"]) as z:
        world = z["positions"]
    n = n_output_frames(CUT_S, 20)
    assert world.shape[0] == n
    rot, root = rig_motion(world, tiny_library.skeleton)  # solved (canonical library) or retargeted
    expect = forward_kinematics(CANONICAL_RIG, rot, root)[0]  # the dance on the canonical rig
    for ext, vrm in ((".vrma", "VRMC_vrm_animation"), (".glb", "VRMC_vrm")):
        data = danced[ext].read_bytes()
        codes = gltf_validator.assert_valid(gltf_validator.validate(data, tmp_path / f"check{ext}"))
        assert set(codes) <= {"UNSUPPORTED_EXTENSION", "NODE_EMPTY"}, f"{ext}: {codes}"
        back, fps = gltf_tests.fk_of_file(data, vrm)
        err = np.linalg.norm(back - expect, axis=-1)
        assert fps == pytest.approx(20.0) and back.shape == (n, 21, 3)
        assert err.max() < 0.01, f"{ext}: the file's pose is up to {err.max() * 100:.2f} cm off the dance's"


def test_unknown_extensions_list_the_formats(music4, tiny_library_path, random_models_dir, tmp_path, capsys):
    out = tmp_path / "dance.fbx"
    assert main(["dance", str(music4), "-o", str(out), "--library", str(tiny_library_path)]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("choreograph: error:")]
    assert len(err) == 1 and "dance.fbx" in err[0] and all(k in err[0] for k in FORMATS)
    assert not out.exists()
