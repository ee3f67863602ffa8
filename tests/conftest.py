"""Shared fixtures: where the real data lives, one timeout unit, and a small library built once.

The real data is the read-only ``shared/`` folder beside the repository (``../shared/data``).
Tests that need it skip, with the reason, when it is absent; nothing here writes into it.

Timeouts: use ``TIMEOUT`` (or the ``timeout`` fixture) and multiples of it, never bare numbers,
so a slow machine can scale every timeout at once with ``CHOREO_TEST_TIMEOUT_SCALE=3``.
Tests never assert on how long something took.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DATA = SHARED / "data"
DWM_ROOT = DATA / "dance-with-melody"
MUSIC_DIR = DATA / "music"
BVH_DIR = DATA / "bvh"

# one waltz, one rumba, one cha-cha (about 3.7 minutes of dance, 203 clips)
SMALL_LIBRARY_PERFORMANCES = ("DANCE_W_1", "DANCE_R_2", "DANCE_C_2")

TIMEOUT_BASE_S = 10.0
TIMEOUT = float(os.environ.get("CHOREO_TEST_TIMEOUT_SCALE", "1")) * TIMEOUT_BASE_S
"""One timeout unit in seconds (10 s times CHOREO_TEST_TIMEOUT_SCALE)."""


def require_path(path: Path, what: str) -> Path:
    """``path`` if it exists, else skip the calling test with a reason that says what is missing."""
    if not path.exists():
        pytest.skip(f"{what} not found at {path} (the shared data folder belongs beside the repository, "
                    f"as ../shared)")
    return path


@pytest.fixture(scope="session")
def timeout() -> float:
    """One timeout unit in seconds; use multiples of it."""
    return TIMEOUT


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (skips when absent)."""
    return require_path(DATA, "shared data")


@pytest.fixture(scope="session")
def dwm_root() -> Path:
    """The Dance with Melody folder (40 performance folders, read-only)."""
    return require_path(DWM_ROOT, "Dance with Melody data")


@pytest.fixture(scope="session")
def dwm_dir(dwm_root: Path) -> Callable[[str], Path]:
    """``dwm_dir("DANCE_W_1")``: one performance folder (skips when absent)."""

    def get(name: str) -> Path:
        return require_path(dwm_root / name, f"Dance with Melody performance {name}")

    return get


@pytest.fixture(scope="session")
def music_dir() -> Path:
    """Music without dance (two CC-licensed Kevin MacLeod tracks)."""
    return require_path(MUSIC_DIR, "shared music")


@pytest.fixture(scope="session")
def bvh_dir() -> Path:
    """Two CMU motion-capture BVH files (subject 131)."""
    return require_path(BVH_DIR, "shared BVH files")


@pytest.fixture(scope="session")
def small_library_performances(dwm_dir: Callable[[str], Path]) -> list:
    """The three imported Performances of the small library (with their audio). Do not modify."""
    from stream.importers.dwm import read_performance

    return [read_performance(dwm_dir(n)) for n in SMALL_LIBRARY_PERFORMANCES]


@pytest.fixture(scope="session")
def _small_library_built(small_library_performances: list, tmp_path_factory: pytest.TempPathFactory):
    from engine.library import build_library
    from stream.libfile import save_library

    lib = build_library(small_library_performances)
    path = save_library(lib, tmp_path_factory.mktemp("small_library") / "small_library.npz")
    return lib, path


@pytest.fixture(scope="session")
def small_library(_small_library_built):
    """The Library built in memory from DANCE_W_1, DANCE_R_2 and DANCE_C_2, once per session.

    Shared by every test that asks for it: read it, never modify it.
    """
    return _small_library_built[0]


@pytest.fixture(scope="session")
def small_library_path(_small_library_built) -> Path:
    """The same library saved once per session as an .npz library file in a temp folder."""
    return _small_library_built[1]
