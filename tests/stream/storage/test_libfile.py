"""The library file: round trip, atomic save, and clear errors for anything that is not one."""

from __future__ import annotations

import io
import json
import os
import stat
import zipfile
from pathlib import Path

import numpy as np
import pytest

import stream.storage.fileio as fileio
import stream.storage.libfile as libfile
from engine.choreography.library import FORMAT_VERSION, Library, Performance, build_library
from engine.config import RATES
from engine.errors import LibraryFormatError
from engine.motion.skeleton import Skeleton
from engine.music.features import DB_MAX, DB_MIN
from stream.storage.importers.dwm import DWM_CREDIT
from stream.storage.libfile import MAGIC, library_summary, library_to_bytes, load_library, read_header, save_library

MEL_STEP = (DB_MAX - DB_MIN) / 255.0


@pytest.fixture(scope="module")
def loaded(small_library_path: Path) -> Library:
    return load_library(small_library_path)


@pytest.fixture(scope="module")
def tiny_library() -> Library:
    """Two synthetic performances, one without music: quick to save again and again."""
    rng = np.random.default_rng(0)
    skel = Skeleton("tiny-2", ("root", "tip"), (-1, 0))
    perfs = []
    for name, seconds, music in (("a", 9, True), ("b", 8, False)):
        n = seconds * RATES.motion_fps
        walk = np.cumsum(rng.normal(0, 0.01, (n, 2, 3)), axis=0)
        audio = (0.1 * rng.standard_normal(seconds * RATES.sample_rate)).astype(np.float32) if music else None
        perfs.append(Performance(name, skel, walk, walk[:, 0] * 0.5, audio, "waltz" if music else None,
                                 "synthetic", f"credit {name}"))
    return build_library(perfs)


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp") or p.name.startswith("."))


# ------------------------------------------------------------------ round trip


def test_round_trip_keeps_the_clip_index(small_library: Library, loaded: Library):
    assert loaded.n_clips == small_library.n_clips > 0
    for name in ("clip_perf", "clip_start", "clip_mid_beats"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(small_library, name))
        assert getattr(loaded, name).dtype == np.int64
    assert loaded.names == small_library.names
    assert loaded.genres == small_library.genres == ["waltz", "rumba", "cha-cha"]
    assert loaded.sources == small_library.sources and loaded.credits == small_library.credits
    assert loaded.skeleton == small_library.skeleton and loaded.rates == small_library.rates
    assert loaded.beat_config == small_library.beat_config
    assert loaded.tempo == small_library.tempo
    assert loaded.fingerprint() == small_library.fingerprint()


def test_round_trip_motion_within_float16(small_library: Library, loaded: Library):
    for a, b, ra, rb in zip(small_library.joints, loaded.joints, small_library.root, loaded.root, strict=True):
        assert b.dtype == np.float32 and b.shape == a.shape
        # float16: 11 significant bits, so half a unit in the last place is 2^-11 relative
        assert (np.abs(b - a) <= np.abs(a) * 2.0 ** -11 + 1e-7).all()
        assert np.abs(b - a).max() < 1e-3  # under a millimetre at dance scale
        np.testing.assert_array_equal(rb, ra)  # the root trajectory is kept in float32


def test_round_trip_mel_within_the_quantisation_step(small_library: Library, loaded: Library):
    for a, b, oa, ob in zip(small_library.mel, loaded.mel, small_library.onset, loaded.onset, strict=True):
        assert a is not None and b is not None and oa is not None and ob is not None
        assert b.shape == a.shape and b.dtype == np.float32
        assert np.abs(b - a).max() <= MEL_STEP / 2 + 1e-4
        np.testing.assert_allclose(ob, oa, rtol=2.0 ** -10, atol=1e-3)


def test_round_trip_beats_exact(small_library: Library, loaded: Library):
    for a, b in zip(small_library.music_beats, loaded.music_beats, strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(small_library.motion_beats, loaded.motion_beats, strict=True):
        np.testing.assert_array_equal(a, b)
        assert b.dtype == np.int64


def test_round_trip_without_music(tiny_library: Library, tmp_path: Path):
    back = load_library(save_library(tiny_library, tmp_path / "tiny.npz"))
    assert back.mel[1] is None and back.onset[1] is None
    assert back.clip_has_music.tolist() == tiny_library.clip_has_music.tolist()
    assert back.genres == ["waltz", None]


def test_header_states_skeleton_rates_and_credits(small_library: Library, small_library_path: Path):
    h = read_header(small_library_path)
    assert h["format"] == MAGIC and h["version"] == FORMAT_VERSION
    assert h["skeleton"] == small_library.skeleton.to_json()
    assert h["skeleton"]["name"] == "choreograph-humanoid-21" and len(h["skeleton"]["joint_names"]) == 21
    assert h["rates"] == RATES.to_dict()
    assert h["credits"] == [DWM_CREDIT]
    assert h["units"] == {"positions": "metres", "up": "y", "handedness": "right"}
    assert [p["name"] for p in h["performances"]] == small_library.names
    assert all(p["credit"] == DWM_CREDIT and p["has_music"] for p in h["performances"])
    assert h["fingerprint"] == small_library.fingerprint()


def test_summary(small_library: Library):
    s = library_summary(small_library)
    assert s["performances"] == 3 and s["clips"] == small_library.n_clips == s["clips_with_music"]
    assert set(s["genres"]) == {"waltz", "rumba", "cha-cha"} and sum(s["genres"].values()) == s["clips"]
    json.dumps(s)  # plain JSON


def test_round_trip_keeps_the_cleaning_reports(small_library: Library, loaded: Library):
    """The importer cleaned every performance (floor, repairs); the file keeps each report."""
    assert set(small_library.cleaning) == set(small_library.names)
    assert loaded.cleaning == small_library.cleaning
    for name in small_library.names:
        r = small_library.cleaning[name]
        assert 0.0 < r.floor_offset_m < 0.5 and r.floor_min_m <= r.floor_offset_m <= r.floor_max_m
        assert r.clips_left_out == 0  # these three take no clip out


def test_summary_reports_the_cleaning(small_library: Library):
    c = library_summary(small_library)["cleaning"]
    assert c["performances_cleaned"] == 3 and set(c["per_performance"]) == set(small_library.names)
    for name, r in c["per_performance"].items():
        assert r["floor_offset_m"] == round(small_library.cleaning[name].floor_offset_m, 4)
        assert r["frames_repaired"] == small_library.cleaning[name].frames_repaired
    assert c["clips_left_out"] == sum(r["clips_left_out"] for r in c["per_performance"].values())


# ------------------------------------------------------------------ atomic save


def test_save_creates_folders_and_a_readable_file(tiny_library: Library, tmp_path: Path):
    out = save_library(tiny_library, tmp_path / "a" / "b" / "lib.npz")
    assert out == tmp_path / "a" / "b" / "lib.npz" and out.is_file()
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o644 & ~umask
    assert leftovers(out.parent) == []


def test_failed_serialisation_leaves_no_file(tiny_library: Library, tmp_path: Path, monkeypatch):
    def boom(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(libfile.np, "savez_compressed", boom)
    with pytest.raises(RuntimeError, match="disk on fire"):
        save_library(tiny_library, tmp_path / "lib.npz")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("failing", ["write", "fsync", "replace"])
def test_failed_write_keeps_the_old_file_and_leaves_no_tmp(tiny_library: Library, small_library: Library,
                                                          tmp_path: Path, monkeypatch, failing: str):
    out = save_library(tiny_library, tmp_path / "lib.npz")
    before = out.read_bytes()

    def boom(*args, **kwargs):
        raise OSError(28, "No space left on device")

    if failing == "write":
        real_fdopen = os.fdopen

        class Half:
            def __init__(self, f):
                self.f = f

            def __enter__(self):
                return self

            def __exit__(self, *exc):
                self.f.close()

            def write(self, data):
                self.f.write(data[: len(data) // 2])
                raise OSError(28, "No space left on device")

        monkeypatch.setattr(fileio.os, "fdopen", lambda fd, mode: Half(real_fdopen(fd, mode)))
    else:
        monkeypatch.setattr(fileio.os, failing, boom)
    with pytest.raises(OSError, match="No space"):
        save_library(small_library, out)
    assert out.read_bytes() == before
    assert leftovers(tmp_path) == []
    assert load_library(out).names == ["a", "b"]


# ------------------------------------------------------------------ what is not a library


def arrays_of(lib: Library) -> tuple[dict, dict[str, np.ndarray]]:
    with np.load(io.BytesIO(library_to_bytes(lib)), allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    return json.loads(bytes(a.pop("header")).decode()), a


def write_npz(path: Path, header: dict | None, arrays: dict[str, np.ndarray]) -> Path:
    extra = {} if header is None else {"header": np.frombuffer(json.dumps(header).encode(), np.uint8)}
    np.savez(path, **extra, **arrays)
    return path


def test_missing_file(tmp_path: Path):
    with pytest.raises(LibraryFormatError, match="no such library file"):
        load_library(tmp_path / "nope.npz")


@pytest.mark.parametrize("content", [b"", b"not a library at all", b"PK\x03\x04" + bytes(100),
                                     np.random.default_rng(0).bytes(5000)], ids=["empty", "text", "zipstart", "noise"])
def test_garbage_is_a_format_error(tmp_path: Path, content: bytes):
    p = tmp_path / "bad.npz"
    p.write_bytes(content)
    with pytest.raises(LibraryFormatError, match="bad.npz"):
        load_library(p)


def test_truncated_and_bit_flipped_files_are_format_errors(tiny_library: Library, tmp_path: Path):
    data = library_to_bytes(tiny_library)
    p = tmp_path / "hurt.npz"
    for cut in (10, len(data) // 3, len(data) - 10):
        p.write_bytes(data[:cut])
        with pytest.raises(LibraryFormatError):
            load_library(p)
    # damage inside a compressed member (the CRC or the deflate stream notices, never numpy garbage)
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        info = z.getinfo("joints.npy")
        start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    for offset in (50, info.compress_size // 2):
        hurt = bytearray(data)
        hurt[start + offset: start + offset + 8] = bytes(8)
        p.write_bytes(bytes(hurt))
        with pytest.raises(LibraryFormatError, match="corrupt"):
            load_library(p)


def test_other_npz_files_are_format_errors(tiny_library: Library, tmp_path: Path):
    header, arrays = arrays_of(tiny_library)
    with pytest.raises(LibraryFormatError, match="corrupt"):
        load_library(write_npz(tmp_path / "noheader.npz", None, arrays))
    p = tmp_path / "notjson.npz"
    np.savez(p, header=np.frombuffer(b"{not json", np.uint8), **arrays)
    with pytest.raises(LibraryFormatError, match="corrupt"):
        load_library(p)


def test_wrong_magic(tiny_library: Library, tmp_path: Path):
    header, arrays = arrays_of(tiny_library)
    with pytest.raises(LibraryFormatError, match="not a ChoreoGraph library"):
        load_library(write_npz(tmp_path / "other.npz", {**header, "format": "someone-elses"}, arrays))
    with pytest.raises(LibraryFormatError, match="not a ChoreoGraph library"):
        load_library(write_npz(tmp_path / "list.npz", [MAGIC, FORMAT_VERSION], arrays))  # type: ignore[arg-type]


def test_wrong_version(tiny_library: Library, tmp_path: Path):
    header, arrays = arrays_of(tiny_library)
    p = write_npz(tmp_path / "future.npz", {**header, "version": FORMAT_VERSION + 1}, arrays)
    with pytest.raises(LibraryFormatError,
                       match=rf"version {FORMAT_VERSION + 1}.*reads 2, 3, {FORMAT_VERSION}.*rebuild"):
        load_library(p)


def test_version_1_files_are_refused_and_versions_2_to_4_read(tiny_library: Library, tmp_path: Path):
    """Version 2 put the floor at y = 0 and left impossible motion out: a version-1 file (the
    library before that) must be rebuilt, not read as if it were clean. Version 3 retargets every source
    onto the canonical rig; a version-2 file has the same arrays (its motion on its source's skeleton) and
    is read as it is. Version 4 stores the idle stretches; an older file has them found at load."""
    assert FORMAT_VERSION == 4
    header, arrays = arrays_of(tiny_library)
    old = {**header, "version": 1, "performances": [{k: v for k, v in q.items() if k != "cleaning"}
                                                      for q in header["performances"]]}
    with pytest.raises(LibraryFormatError, match=r"old.npz: library format version 1, this build reads 2, 3, 4; "
                                                 r"rebuild it with `choreograph library build`"):
        load_library(write_npz(tmp_path / "old.npz", old, arrays))
    for version in (2, 3, 4):
        back = load_library(write_npz(tmp_path / f"v{version}.npz", {**header, "version": version}, arrays))
        assert back.names == tiny_library.names and back.n_clips == tiny_library.n_clips


@pytest.mark.parametrize("damage", ["missing_array", "short_joints", "short_mel", "clip_past_end", "bad_skeleton",
                                    "bad_rates"])
def test_inconsistent_contents_are_format_errors(tiny_library: Library, tmp_path: Path, damage: str):
    header, arrays = arrays_of(tiny_library)
    if damage == "missing_array":
        del arrays["clip_perf"]
    elif damage == "short_joints":
        arrays["joints"] = arrays["joints"][:-1]
    elif damage == "short_mel":
        arrays["mel"] = arrays["mel"][:-3]
    elif damage == "clip_past_end":
        arrays["clip_perf"] = arrays["clip_perf"] + 5
    elif damage == "bad_skeleton":
        header["skeleton"] = {"name": "x", "joint_names": ["a"], "parents": [0]}  # no root
    else:
        header["rates"] = {**header["rates"], "sample_rate": 24_001}  # not a whole number of mel hops
    with pytest.raises(LibraryFormatError, match="damaged.npz"):
        load_library(write_npz(tmp_path / "damaged.npz", header, arrays))


def test_errors_are_one_line(tmp_path: Path):
    p = tmp_path / "bad.npz"
    p.write_bytes(b"nope")
    with pytest.raises(LibraryFormatError) as err:
        load_library(p)
    assert "\n" not in str(err.value)
