"""What the live-server benchmarks share: the repository, the test song, JSON rows, progress lines, CPU time."""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
SONG = REPO.parent / "shared" / "data" / "music" / "Kevin_MacLeod_-_Vibe_Ace.hq.ogg"
DWM = REPO.parent / "shared" / "data" / "dance-with-melody"


def calibration_set(every: int = 1) -> tuple[Any, Any, list[str]]:
    """(the default library and models loaded, their split, every ``every``-th Dance with Melody performance the
    split trains on): the songs nobody reports on, where the calibration scripts choose their settings."""
    from stream.cli.evaluate import model_split
    from stream.storage.loader import load_all

    loaded = load_all()
    split = model_split(loaded)
    names = sorted(n for n in split.train if n.startswith("DANCE_") and (DWM / n).is_dir())[::every]
    return loaded, split, names


def emit(**row: Any) -> None:
    """One measurement: a JSON line on stdout."""
    print(json.dumps(row), flush=True)


def logger(name: str) -> Callable[[str], None]:
    """``log(msg)`` writing ``[name] msg`` to stderr (progress, not results)."""

    def log(msg: str) -> None:
        print(f"[{name}] {msg}", file=sys.stderr, flush=True)

    return log


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far."""
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
