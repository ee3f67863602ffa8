"""Importers that turn recorded dance on disk into Performances; the format is detected per source."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from engine.choreography.library import Performance
from engine.errors import InputError

from . import dwm


def detect_format(src: Path) -> str:
    """'dwm' (a Dance with Melody folder or a folder of them), 'bvh' (a .bvh file or a folder of
    them) or 'aist' (an AIST++ root with keypoints3d/ or motions/ and music/)."""
    if src.is_file():
        if src.suffix.lower() == ".bvh":
            return "bvh"
        raise InputError(f"{src}: not a recognised motion source (expected a .bvh file or a dataset folder)")
    if not src.is_dir():
        raise InputError(f"{src}: no such file or folder")
    if dwm.is_performance_dir(src) or any(dwm.is_performance_dir(d) for d in src.iterdir() if d.is_dir()):
        return "dwm"
    if (src / "keypoints3d").is_dir() or (src / "motions").is_dir():
        return "aist"
    if any(src.glob("*.bvh")):
        return "bvh"
    raise InputError(f"{src}: no Dance with Melody, AIST++ or BVH data found")


def import_source(src: str | Path) -> Iterator[Performance]:
    """Yield every Performance of one source (file or folder), format detected."""
    path = Path(src)
    fmt = detect_format(path)
    if fmt == "dwm":
        yield from dwm.import_dwm(path)
    elif fmt == "bvh":
        from . import bvh_import

        yield from bvh_import.import_bvh_source(path)
    else:
        from . import aist

        yield from aist.import_aist(path)
