"""`choreograph eval`: the variants table on music files (and real pairs), and `eval models`."""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from engine.config import VARIANTS
from engine.errors import InputError

from .dance_cli import add_engine_args, engine_config

if TYPE_CHECKING:
    import numpy as np

    from engine.training.data import Split

    from .loader import Loaded

log = logging.getLogger(__name__)
COLUMNS = ("motion2audio", "audio2motion", "beat_align_score", "fpd", "fmd", "fid_k", "diversity",
           "max_boundary_jump_m", "seconds")


def add_parser(sub: Any) -> None:
    e = sub.add_parser("eval", help="evaluate dances (variants table) or the learned models",
                       description="`choreograph eval --music F... [--pairs DWM_DIR]` runs every variant on the "
                                   "same music and prints one table (beat alignment in squared 60-fps frames, BAS, "
                                   "FPD/FMD in m^2 against the library's training dances, FID_k, diversity, the "
                                   "largest joint jump at node boundaries, run time). `choreograph eval models` "
                                   "reports the learned modules on the held-out performances against stand-ins.")
    e.add_argument("what", nargs="?", choices=("dances", "models"), default="dances", help="what to evaluate")
    e.add_argument("--music", nargs="*", default=[], metavar="FILE", help="music files to dance to")
    e.add_argument("--pairs", metavar="DWM_DIR", help="Dance with Melody folder: its held-out performances' music "
                                                      "is danced to and their real dance is a reference row")
    e.add_argument("--variants", nargs="*", choices=VARIANTS, default=list(VARIANTS), help="variants to run")
    e.add_argument("--json", metavar="OUT", help="also write the results as JSON")
    e.add_argument("--top-k", type=int, default=32, help="clips per window for the genre precision (models)")
    add_engine_args(e)
    e.set_defaults(func=run_eval)


def model_split(loaded: Loaded) -> Split:
    from engine.training.data import Split, split_by_performance

    meta = loaded.models.meta or {}
    if "split" in meta:
        return Split.from_json(meta["split"])
    log.warning("models carry no split; using a fresh split of the library")
    return split_by_performance(loaded.library)


def _fmt(v: float) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.4g}" if abs(v) < 1000 else f"{v:.1f}"


def print_table(rows: dict[str, dict[str, float]]) -> None:
    w = max(len(k) for k in rows) + 2
    print("".ljust(w) + "".join(c[:14].rjust(15) for c in COLUMNS))
    for name, row in rows.items():
        print(name.ljust(w) + "".join(_fmt(row.get(c, float("nan"))).rjust(15) for c in COLUMNS))


def _music_beats(audio_mel: np.ndarray) -> np.ndarray:
    from engine.features import music_beats, onset_strength

    return music_beats(onset_strength(audio_mel))[1]


def run_eval(args: argparse.Namespace) -> int:
    from engine.evaluation import evaluate_models

    from .loader import load_all

    loaded = load_all(args.library, args.models)
    if args.what == "models":
        t0 = time.monotonic()
        rep = evaluate_models(loaded.library, loaded.models, model_split(loaded), seed=args.seed, top_k=args.top_k,
                              index=loaded.index)
        rep["seconds"] = round(time.monotonic() - t0, 1)
        print(json.dumps(rep, indent=2))
        if args.json:
            Path(args.json).write_text(json.dumps(rep, indent=2) + "\n")
        return 0
    return run_dance_eval(loaded, args)


def run_dance_eval(loaded: Loaded, args: argparse.Namespace) -> int:
    import numpy as np

    from engine.dance_eval import Piece, variant_row
    from engine.features import LogMel

    from .audio_io import load_audio
    from .dance_cli import choreograph_audio
    from .importers.dwm import import_dwm

    lib = loaded.library
    split = model_split(loaded)
    logmel = LogMel(lib.rates)
    music: list[tuple[str, np.ndarray, np.ndarray]] = []
    for m in args.music:
        audio = load_audio(m, lib.rates.sample_rate)
        music.append((Path(m).name, audio, _music_beats(logmel.offline(audio))))
    real_rows: list[Piece] = []
    if args.pairs:
        held = set(split.held_out)
        for perf in import_dwm(Path(args.pairs)):
            if held and perf.name not in held:
                continue
            assert perf.audio is not None
            dur = perf.n_frames / lib.rates.motion_fps
            audio = perf.audio[: int(round(dur * lib.rates.sample_rate))]
            beats = _music_beats(logmel.offline(audio))
            music.append((perf.name, audio, beats))
            real_rows.append(Piece(perf.name, perf.world().astype(np.float32), beats, np.zeros(0, np.int64)))
    if not music:
        raise InputError("nothing to evaluate: give --music files and/or --pairs DWM_DIR")
    train = {lib.names.index(n) for n in split.train if n in lib.names}
    real_motion = [lib.joints[p] + lib.root[p][:, None] for p in sorted(train)]
    root = lib.skeleton.root
    rows: dict[str, dict[str, float]] = {}
    per_piece: dict[str, list[dict[str, Any]]] = {}
    for variant in args.variants:
        pieces = []
        for name, audio, beats in music:
            t0 = time.monotonic()
            res = choreograph_audio(loaded, audio, engine_config(args, variant), name, progress=False)
            pieces.append(Piece(name, res.world, beats, res.boundaries, time.monotonic() - t0))
        rows[variant] = variant_row(pieces, real_motion, root, lib.rates, lib.beat_config)
        per_piece[variant] = [{"music": p.name, "frames": int(p.world.shape[0])} for p in pieces]
        log.info("%s done", variant)
    if real_rows:
        rows["real (pairs)"] = variant_row(real_rows, real_motion, root, lib.rates, lib.beat_config)
    print_table(rows)
    print("units: motion2audio/audio2motion squared frames at 60 fps; fpd/fmd m^2; jump metres; seconds wall time")
    if args.json:
        doc = {"rows": rows, "music": [m[0] for m in music], "held_out": list(split.held_out), "pieces": per_piece,
               "k": args.k, "seed": args.seed}
        Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
    return 0

