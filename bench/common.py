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


def float_fields() -> list[str]:
    """The EngineConfig fields a benchmark's ``--set FIELD=VALUE`` may hold at a number."""
    import dataclasses

    from engine.config import EngineConfig

    return sorted(f.name for f in dataclasses.fields(EngineConfig) if f.type in ("float", float))


def float_settings(items: list[str], error: Callable[[str], Any], exclude: tuple[str, ...] = ()) -> dict[str, Any]:
    """``--set FIELD=VALUE`` items as {field: number}; ``error`` (argparse's ``parser.error``) for a field that is not
    an EngineConfig float field (or is in ``exclude``) or a value that is not a number."""
    floats = float_fields()
    out: dict[str, Any] = {}  # field -> float (Any: EngineConfig(**out) type-checks)
    for item in items:
        field, _, value = item.partition("=")
        if field not in floats or field in exclude:
            error(f"--set {item}: not {'another' if exclude else 'an'} EngineConfig float field")
        try:
            out[field] = float(value)
        except ValueError:
            error(f"--set {item}: {value!r} is not a number")
    return out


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


def real_street_reference(lib: Any) -> dict[str, Any]:
    """The library's real AIST++ performances as recorded (on the canonical rig, at the library's frame rate): the
    songs' reference, like the pairs' real dances. The largest per-frame joint displacement (p99.9 and max, over
    every frame step pooled, without the steps into or out of a frame the cleaning marks impossible) and, as the
    rows give them (means over performances), joint speed, its CV and the
    floor spread."""
    import numpy as np

    from engine.evaluation.character import floor_spread, frame_steps, speed_stats

    worlds, jumps = [], []
    for name, j, r, s in zip(lib.names, lib.joints, lib.root, lib.sources, strict=True):
        if s != "aist++":
            continue
        w = j + r[:, None, :]
        worlds.append(w)
        clean = lib.cleaning.get(name)  # a glitch the cleaning found (the engine never dances it) is no reference
        jumps.append(frame_steps(w, clean.bad_mask(w.shape[0]) if clean is not None else None))
    if not worlds:
        return {"performances": 0, "jump_p999_m": None, "jump_max_m": None}
    x = np.concatenate(jumps)
    fps = lib.rates.motion_fps
    stats = np.array([speed_stats(w, lib.skeleton.root, fps) for w in worlds])
    spread = np.array([floor_spread(w, fps) for w in worlds])
    return {"performances": len(worlds), "jump_p999_m": round(float(np.percentile(x, 99.9)), 4),
            "jump_max_m": round(float(x.max()), 4), "speed_ms": round(float(np.nanmean(stats[:, 0])), 4),
            "speed_cv": round(float(np.nanmean(stats[:, 1])), 4),
            "floor_spread_m": round(float(np.nanmean(spread)), 4)}
