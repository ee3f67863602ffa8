"""The versioned library file (.npz with a JSON header): atomic save, fast compact load."""

from __future__ import annotations

import hashlib
import io
import json
import logging
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from engine.choreography.idle import DEFAULT_IDLE
from engine.choreography.library import FORMAT_VERSION, Library, QuantizedMel, library_idle_spans
from engine.config import Rates
from engine.errors import ChoreoError, ConfigError, LibraryFormatError
from engine.motion.cleaning import CleanReport
from engine.motion.skeleton import Skeleton
from engine.music.features import DB_MAX, DB_MIN, MotionBeatConfig

from .fileio import NPZ_ERRORS, atomic_path, atomic_write_bytes, cache_dir
from .paths import DEFAULT_LIBRARY

log = logging.getLogger(__name__)

MAGIC = "choreograph-library"
READABLE_VERSIONS = (2, 3, FORMAT_VERSION)
"""2 and 3 have the same arrays (2: motion on each source's own skeleton); before 4 the idle stretches are found
when the file is read."""


def _offsets(lengths: list[int]) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)


def _quantize_mel(mel: np.ndarray) -> np.ndarray:
    q = np.round((mel - DB_MIN) / (DB_MAX - DB_MIN) * 255.0)
    return np.clip(q, 0, 255).astype(np.uint8)


def _dequantize_mel(q: np.ndarray) -> np.ndarray:
    return (q.astype(np.float32) * np.float32((DB_MAX - DB_MIN) / 255.0) + np.float32(DB_MIN)).astype(np.float32)


def library_to_bytes(lib: Library) -> bytes:
    """Serialise a library: joints float16 (sub-millimetre at dance scale), root float32,
    mel uint8 (0.55 dB steps over [DB_MIN, DB_MAX]), onsets float16, beats exact."""
    has_music = [m is not None for m in lib.mel]
    header: dict[str, Any] = {
        "format": MAGIC,
        "version": FORMAT_VERSION,
        "skeleton": lib.skeleton.to_json(),
        "rates": lib.rates.to_dict(),
        "beat_config": asdict(lib.beat_config),
        "units": {"positions": "metres", "up": "y", "handedness": "right"},
        "mel_quantization": {"dtype": "uint8", "db_min": DB_MIN, "db_max": DB_MAX},
        "performances": [
            {"name": n, "genre": g, "source": s, "credit": c, "frames": int(j.shape[0]),
             "tempo_bpm": t, "has_music": h,
             "cleaning": lib.cleaning[n].to_dict() if n in lib.cleaning else None}
            for n, g, s, c, j, t, h in zip(lib.names, lib.genres, lib.sources, lib.credits, lib.joints,
                                           lib.tempo, has_music, strict=True)
        ],
        "credits": sorted(set(lib.credits)),
        "fingerprint": lib.fingerprint(),
    }
    mels = [m for m in lib.mel if m is not None]
    onsets = [o for o in lib.onset if o is not None]
    arrays = {
        "header": np.frombuffer(json.dumps(header).encode(), dtype=np.uint8),
        "joints": np.concatenate(lib.joints).astype(np.float16),
        "root": np.concatenate(lib.root).astype(np.float32),
        "mel": _quantize_mel(np.concatenate(mels)) if mels else np.zeros((0, lib.rates.n_mels), np.uint8),
        "onset": np.concatenate(onsets).astype(np.float16) if onsets else np.zeros(0, np.float16),
        "music_beats": np.concatenate(lib.music_beats).astype(np.float64),
        "music_beat_offsets": _offsets([b.shape[0] for b in lib.music_beats]),
        "motion_beats": np.concatenate(lib.motion_beats).astype(np.int32),
        "motion_beat_offsets": _offsets([b.shape[0] for b in lib.motion_beats]),
        "clip_perf": lib.clip_perf.astype(np.int32),
        "clip_start": lib.clip_start.astype(np.int32),
        "clip_mid_beats": lib.clip_mid_beats.astype(np.int16),
        "idle_spans": lib.idle_spans.astype(np.int32).reshape(-1, 3),
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def save_library(lib: Library, path: str | Path) -> Path:
    """Write atomically: a temporary file in the same folder, then rename over ``path``."""
    return atomic_write_bytes(path, library_to_bytes(lib))


def read_header(path: str | Path) -> dict[str, Any]:
    """Only the JSON header of a library file (cheap)."""
    with np.load(str(path), allow_pickle=False) as z:
        return json.loads(bytes(z["header"]).decode())


def load_library(path: str | Path | None = None) -> Library:
    """Load a library file (the embedded default when path is None). LibraryFormatError if bad."""
    p = Path(path) if path is not None else DEFAULT_LIBRARY
    if not p.is_file():
        raise LibraryFormatError(f"{p}: no such library file")
    try:
        with np.load(str(p), allow_pickle=False) as z:
            header = json.loads(bytes(z["header"]).decode())
            if not isinstance(header, dict) or header.get("format") != MAGIC:
                raise LibraryFormatError(f"{p}: not a ChoreoGraph library")
            if header.get("version") not in READABLE_VERSIONS:
                readable = ", ".join(map(str, READABLE_VERSIONS))
                raise LibraryFormatError(f"{p}: library format version {header.get('version')}, this build "
                                         f"reads {readable}; rebuild it with `choreograph library build`")
            a = {k: z[k] for k in z.files if k != "header"}
    except ChoreoError:
        raise
    except NPZ_ERRORS + (KeyError, json.JSONDecodeError) as exc:
        raise LibraryFormatError(f"{p}: corrupt library file ({exc.__class__.__name__}: {exc})") from exc
    return library_from_arrays(header, a, str(p), consume=True, find_idle=lambda lib: _cached_idle_spans(lib, p))


def _cached_idle_spans(lib: Library, path: Path) -> np.ndarray:
    """The idle stretches of a library file older than format 4: found once (0.4 s for the default library) and
    kept in the cache folder by the file's contents and the idle settings."""
    from .inference_io import file_sha256

    setting = hashlib.sha256(repr(DEFAULT_IDLE).encode()).hexdigest()[:8]
    cached = cache_dir() / f"idlespans-v1-{setting}-{file_sha256(path)[:20]}.npy"
    try:
        spans = np.load(cached, allow_pickle=False)
        if spans.dtype == np.int64 and spans.ndim == 2 and spans.shape[1] == 3:
            return spans
    except (OSError, ValueError):
        pass
    log.info("%s: library format older than 4 has no idle stretches: finding them now (once; rebuild the library "
             "to store them)", path)
    spans = library_idle_spans(lib)
    try:
        with atomic_path(cached) as tmp, open(tmp, "wb") as f:
            np.save(f, spans.astype(np.int64))
    except OSError as exc:
        log.warning("could not cache the idle stretches in %s (%s)", cached, exc)
    return spans


def library_from_arrays(header: dict[str, Any], a: dict[str, np.ndarray], where: str, consume: bool = False,
                        find_idle: Callable[[Library], np.ndarray] = library_idle_spans) -> Library:
    """The library of a file's header and arrays; ``consume``: take the big stored arrays out of ``a`` as they are
    converted (each stored copy freed at once, not when the load ends); ``find_idle``: the idle stretches of a file
    that has none (before format 4)."""
    take = a.pop if consume else a.__getitem__
    try:
        skel = Skeleton.from_json(header["skeleton"])
        rates = Rates.from_dict(header["rates"])
        perfs = header["performances"]
        fo = _offsets([int(q["frames"]) for q in perfs])
        joints_all = take("joints").astype(np.float32)
        root_all = a["root"]
        if joints_all.shape != (fo[-1], skel.n_joints, 3) or root_all.shape != (fo[-1], 3):
            raise LibraryFormatError(f"{where}: motion arrays do not match the header")
        mel_q = take("mel")
        onset_all = take("onset").astype(np.float32)
        mel_spans: list[tuple[int, int] | None] = []
        onset: list[np.ndarray | None] = []
        m0 = 0
        for q in perfs:
            if q["has_music"]:
                n = int(q["frames"]) * rates.mel_per_motion
                mel_spans.append((m0, m0 + n))
                onset.append(onset_all[m0: m0 + n])
                m0 += n
            else:
                mel_spans.append(None)
                onset.append(None)
        if m0 != mel_q.shape[0] or (m0 and mel_q.shape[1:] != (rates.n_mels,)):
            raise LibraryFormatError(f"{where}: mel array does not match the header")
        mel = QuantizedMel(mel_q, mel_spans, _dequantize_mel)
        mbo, dbo = a["music_beat_offsets"], a["motion_beat_offsets"]
        lib = Library(
            skeleton=skel, rates=rates,
            names=[q["name"] for q in perfs], genres=[q["genre"] for q in perfs],
            sources=[q["source"] for q in perfs], credits=[q["credit"] for q in perfs],
            joints=[joints_all[fo[i]: fo[i + 1]] for i in range(len(perfs))],
            root=[root_all[fo[i]: fo[i + 1]] for i in range(len(perfs))],
            mel=mel, onset=onset, tempo=[float(q["tempo_bpm"]) for q in perfs],
            music_beats=[a["music_beats"][mbo[i]: mbo[i + 1]] for i in range(len(perfs))],
            motion_beats=[a["motion_beats"][dbo[i]: dbo[i + 1]].astype(np.int64) for i in range(len(perfs))],
            clip_perf=a["clip_perf"].astype(np.int64), clip_start=a["clip_start"].astype(np.int64),
            clip_mid_beats=a["clip_mid_beats"].astype(np.int64),
            beat_config=MotionBeatConfig(**header["beat_config"]),
            cleaning={q["name"]: CleanReport.from_dict(q["cleaning"]) for q in perfs if q.get("cleaning")},
        )
    except LibraryFormatError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, ConfigError) as exc:
        raise LibraryFormatError(f"{where}: inconsistent library file ({exc})") from exc
    if lib.clip_perf.size and (lib.clip_perf.max() >= len(perfs) or lib.clip_perf.min() < 0):
        raise LibraryFormatError(f"{where}: clip index points past the performances")
    spans = a["idle_spans"].astype(np.int64).reshape(-1, 3) if "idle_spans" in a else find_idle(lib)
    frames = fo[1:] - fo[:-1]
    if spans.size and (spans[:, 0].min() < 0 or spans[:, 0].max() >= len(perfs) or spans[:, 1].min() < 0
                       or (spans[:, 2] > frames[spans[:, 0]]).any() or (spans[:, 2] <= spans[:, 1]).any()):
        raise LibraryFormatError(f"{where}: idle stretches point past the performances")
    lib.idle_spans = spans
    return lib


def library_summary(lib: Library, header: dict[str, Any] | None = None) -> dict[str, Any]:
    """Counts and settings for `choreograph library info`."""
    genres: dict[str, int] = {}
    for g in lib.clip_genre():
        genres[g or "unlabelled"] = genres.get(g or "unlabelled", 0) + 1
    sources: dict[str, dict[str, Any]] = {}
    for p, src in enumerate(lib.sources):
        e = sources.setdefault(src, {"performances": 0, "minutes": 0.0, "clips": 0, "with_music": 0})
        e["performances"] += 1
        e["minutes"] += lib.joints[p].shape[0] / lib.rates.motion_fps / 60.0
        e["with_music"] += lib.has_music(p)
    for p in lib.clip_perf:
        sources[lib.sources[int(p)]]["clips"] += 1
    for e in sources.values():
        e["minutes"] = round(e["minutes"], 2)
    return {
        "performances": len(lib.names),
        "sources": sources,
        "clips": lib.n_clips,
        "clips_with_music": int(lib.clip_has_music.sum()),
        "minutes": round(lib.minutes(), 2),
        "genres": genres,
        "skeleton": {"name": lib.skeleton.name, "joints": lib.skeleton.n_joints,
                     "joint_names": list(lib.skeleton.joint_names)},
        "rates": lib.rates.to_dict(),
        "motion_beats": asdict(lib.beat_config),
        "credits": sorted(set(lib.credits)),
        "fingerprint": lib.fingerprint(),
        "cleaning": cleaning_summary(lib),
    }


def cleaning_summary(lib: Library) -> dict[str, Any]:
    """What import cleaning did, per performance (floor offset, frames repaired, impossible frames left
    as recorded, clips left out) and in total; performances without a report are listed as not cleaned."""
    per: dict[str, Any] = {}
    for n in lib.names:
        r = lib.cleaning.get(n)
        per[n] = None if r is None else {
            "floor_offset_m": round(r.floor_offset_m, 4), "floor_min_m": round(r.floor_min_m, 4),
            "floor_max_m": round(r.floor_max_m, 4), "frames_repaired": r.frames_repaired,
            "bad_frames": r.bad_frames, "clips_left_out": r.clips_left_out}
    done = [r for r in per.values() if r is not None]
    return {
        "performances_cleaned": len(done),
        "frames_repaired": sum(r["frames_repaired"] for r in done),
        "bad_frames": sum(r["bad_frames"] for r in done),
        "clips_left_out": sum(r["clips_left_out"] for r in done),
        "per_performance": per,
    }
