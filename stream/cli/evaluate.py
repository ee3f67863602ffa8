"""`choreograph eval`: the variants table on music files (and real pairs), and `eval models`."""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from engine.config import VARIANTS, EngineConfig
from engine.errors import InputError

from .dance import add_engine_args

if TYPE_CHECKING:
    import numpy as np

    from engine.evaluation.dance_eval import Piece
    from engine.training.data import Split

    from ..storage.loader import Loaded

log = logging.getLogger(__name__)
COLUMNS = ("motion2audio", "audio2motion", "beat_align_score", "fpd", "fmd", "fid_k", "diversity",
           "max_boundary_jump_m", "seconds")
CHARACTER_COLUMNS = ("slow_share", "fast_share", "mean_rate", "speed_ms", "speed_ratio", "speed_cv", "cv_ratio",
                     "floor_spread_m", "skate_ms", "skate_share", "jump_p999_m", "jump_max_m", "beat_rms_ratio",
                     "beat_rms_vs_unwarped", "m2a_vs_unwarped")
CHARACTER_UNITS = ("units: slow/fast_share: share of frames played at <= 0.55x / >= 1.9x source speed (time map; "
                   "none for real dances); mean_rate source frames per output frame; speed_ms mean root-relative "
                   "joint speed m/s, speed_cv its coefficient of variation; *_ratio and *_vs_unwarped against "
                   "no-retempo on the same music; floor_spread_m p95-p5 of the per-second lowest joint height; "
                   "skate_ms horizontal foot speed in contact m/s, skate_share contact frames above 0.5 m/s; "
                   "jump largest per-frame joint displacement m at 20 fps; beat_rms_ratio RMS motion-beat to "
                   "nearest-music-beat distance over the random-phase RMS")
UNWARPED = "no-retempo"
REAL_ROW = "real (pairs)"


def add_parser(sub: Any) -> None:
    e = sub.add_parser("eval", help="evaluate dances (variants table) or the learned models",
                       description="`choreograph eval --music F... [--pairs DWM_DIR]` runs every variant on the "
                                   "same music and prints one table (beat alignment in squared 60-fps frames, BAS, "
                                   "FPD/FMD in m^2 against the library's training dances, FID_k, diversity, the "
                                   "largest joint jump at node boundaries, run time) and a second table of the "
                                   "dances' character (share of frames at half / double source speed, joint speed "
                                   "and its CV against no-retempo, floor spread, foot skating, per-frame jumps, beat "
                                   "RMS over random phase; engine.evaluation.dance_eval). `choreograph eval models` "
                                   "reports the learned modules on the held-out performances against stand-ins.")
    e.add_argument("what", nargs="?", choices=("dances", "models"), default="dances", help="what to evaluate")
    e.add_argument("--music", nargs="*", default=[], metavar="FILE", help="music files to dance to")
    e.add_argument("--pairs", metavar="DWM_DIR", help="Dance with Melody folder: its held-out performances' music "
                                                      "is danced to and their real dance is a reference row")
    e.add_argument("--variants", nargs="*", choices=VARIANTS, default=list(VARIANTS), help="variants to run")
    e.add_argument("--json", metavar="OUT", help="also write the results as JSON")
    e.add_argument("--top-k", type=int, default=32, help="clips per window for the genre precision (models)")
    e.add_argument("--styles", nargs="*", default=[], metavar="STYLE",
                   help="also run the choreograph variant under each of these style settings (rows style=S); every "
                        "row and piece gets its share of ballroom, solo and idle nodes")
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


def print_table(rows: dict[str, dict[str, float]], columns: tuple[str, ...] = COLUMNS) -> None:
    w = max(len(k) for k in rows) + 2
    print("".ljust(w) + "".join(c[:14].rjust(15) for c in columns))
    for name, row in rows.items():
        print(name.ljust(w) + "".join(_fmt(row.get(c, float("nan"))).rjust(15) for c in columns))


def _music_beats(audio_mel: np.ndarray) -> np.ndarray:
    from engine.music.features import music_beats, onset_strength

    return music_beats(onset_strength(audio_mel))[1]


Music = tuple[str, "np.ndarray", "np.ndarray"]
"""(name, mono audio (N,) at the library's sample rate, music beats (B,) seconds)."""


def load_music(paths: list[str] | list[Path], loaded: Loaded, seconds: float | None = None) -> list[Music]:
    """Decode music files and track their beats; ``seconds`` keeps only the first that many seconds."""
    from engine.music.features import LogMel

    from ..storage.audio_io import load_audio

    rates = loaded.library.rates
    logmel = LogMel(rates)
    out: list[Music] = []
    for m in paths:
        audio = load_audio(m, rates.sample_rate)
        if seconds is not None:
            audio = audio[: int(round(seconds * rates.sample_rate))]
        out.append((Path(m).name, audio, _music_beats(logmel.offline(audio))))
    return out


def load_pairs(dwm: str | Path, loaded: Loaded, held_out: list[str] | tuple[str, ...],
               seconds: float | None = None) -> tuple[list[Music], list[Piece]]:
    """The music of a Dance with Melody folder's held-out performances (all of them when the split
    names none, or the one performance when ``dwm`` is a performance folder) and their real dances
    as reference Pieces, both cut to the dance (and to the first ``seconds`` when given)."""
    import numpy as np

    from engine.evaluation.dance_eval import Piece
    from engine.music.features import LogMel

    from ..storage.importers.dwm import import_dwm, is_performance_dir, read_performance

    rates = loaded.library.rates
    logmel = LogMel(rates)
    src = Path(dwm)
    if is_performance_dir(src) or not held_out:
        perfs = iter(import_dwm(src))
    else:
        perfs = (read_performance(src / n) for n in sorted(held_out) if is_performance_dir(src / n))
    music: list[Music] = []
    real: list[Piece] = []
    for perf in perfs:
        assert perf.audio is not None
        frames = perf.n_frames if seconds is None else min(perf.n_frames, int(round(seconds * rates.motion_fps)))
        audio = perf.audio[: int(round(frames / rates.motion_fps * rates.sample_rate))]
        beats = _music_beats(logmel.offline(audio))
        music.append((perf.name, audio, beats))
        bad = perf.cleaning.bad_mask(perf.n_frames)[:frames] if perf.cleaning is not None else None
        real.append(Piece(perf.name, perf.world()[:frames].astype(np.float32), beats, np.zeros(0, np.int64),
                          impossible=bad))
    return music, real


def dance_pieces(loaded: Loaded, music: list[Music], cfg: EngineConfig) -> list[Piece]:
    """Dance every piece of music with one engine configuration (pieces carry their time maps and the
    style family of each node's clip)."""
    from engine.evaluation.dance_eval import IDLE_FAMILY, Piece, result_steps

    from .dance import choreograph_audio

    pieces = []
    for name, audio, beats in music:
        t0 = time.monotonic()
        res = choreograph_audio(loaded, audio, cfg, name, progress=False)
        fams = tuple(loaded.index.family[nd.clip] if nd.clip >= 0 else IDLE_FAMILY for nd in res.nodes)
        genres = tuple(loaded.index.genre[nd.clip] if nd.clip >= 0 else IDLE_FAMILY for nd in res.nodes)
        pieces.append(Piece(name, res.world, beats, res.boundaries, time.monotonic() - t0, result_steps(res), fams,
                            genres))
    return pieces


def train_motion(loaded: Loaded, split: Split) -> list[np.ndarray]:
    """World motion (T, J, 3) of the split's training performances: the reference of FPD / FMD / FID_k."""
    lib = loaded.library
    train = {lib.names.index(n) for n in split.train if n in lib.names}
    return [lib.joints[p] + lib.root[p][:, None] for p in sorted(train)]


Rows = dict[str, dict[str, float]]
"""Variant (or the real dances' row) -> metrics."""


def evaluate_variants(loaded: Loaded, music: list[Music], real: list[Piece], variants: list[str],
                      split: Split, k: int, seed: int, grids: dict[str, np.ndarray] | None = None,
                      style: str = EngineConfig.style, styles: Sequence[str] = (), mode: str = EngineConfig.mode
                      ) -> tuple[Rows, dict[str, list[dict[str, Any]]]]:
    """Rows (variant -> metrics) and per-piece character metrics for every variant on the same music.

    With ``no-retempo`` among the variants every row (and piece) also gets the ratios to it on the
    same music (engine.evaluation.dance_eval.relative_to); the real dances get them too, for reference.
    ``style``: the variants' style setting; ``styles``: more rows ``style=S``, the choreograph variant under S.
    ``mode``: the operator's mode of every run (auto: the listener idles what is not music).
    Every row and piece has ballroom_share, solo_share and idle_share (engine.evaluation.dance_eval.style_shares); the
    held-out performances' music is never an ``auto`` reference (EngineConfig.style_ref_exclude).
    ``grids``: music name -> known beat times (s), e.g. a chart's beat grid; those pieces also get
    grid_beat_rms_s / grid_beat_rms_ratio against it, and each row the ratio pooled over them, and
    charted_beat_rms_s / charted_beat_rms_ratio: beat RMS pooled over all its pieces, each against its chart
    where it has one and against the tracked beats (``music``'s) elsewhere. The tracked beats are an offline
    tracker's guess: on a song whose hi-hats are louder than its kick they lie on the off-beat, and a dance on
    the chart's beat then scores worse than random against them."""
    import numpy as np

    from engine.evaluation.character import BeatRms, beat_rms, foot_joints, pool_beat_rms
    from engine.evaluation.dance_eval import (
        character_row,
        charted_beat_rms,
        genre_shares,
        genre_switches_per_min,
        piece_character,
        relative_to,
        style_shares,
        variant_row,
    )
    from engine.music.features import motion_beats

    lib = loaded.library
    ref_motion = train_motion(loaded, split)
    root, feet = lib.skeleton.root, foot_joints(lib.skeleton)
    rows: dict[str, dict[str, float]] = {}
    per_piece: dict[str, list[dict[str, Any]]] = {}
    def cfg(variant: str, st: str) -> EngineConfig:
        return EngineConfig(k=k, seed=seed, variant=variant, style=st, style_ref_exclude=tuple(split.held_out),
                            mode=mode)

    runs: list[tuple[str, list[Piece]]] = [(v, dance_pieces(loaded, music, cfg(v, style))) for v in variants]
    runs += [(f"style={st}", dance_pieces(loaded, music, cfg("choreograph", st))) for st in styles]
    if real:
        runs.append((REAL_ROW, real))
    for name, pieces in runs:
        rows[name] = variant_row(pieces, ref_motion, root, lib.rates, lib.beat_config, feet=feet)
        per_piece[name] = [{"music": p.name, "seconds": p.seconds, **style_shares(p.families),
                            "genre_shares": genre_shares(p.genres),
                            "genre_switches_per_min": genre_switches_per_min([p.genres], lib.rates.hop_seconds),
                            **piece_character(p, root, feet, lib.rates, lib.beat_config)}
                           for p in pieces]
        rows[name].update(style_shares([f for p in pieces for f in p.families]))
        rows[name]["genre_switches_per_min"] = genre_switches_per_min([p.genres for p in pieces], lib.rates.hop_seconds)
        on_grid: dict[str, BeatRms] = {}
        for p, d in zip(pieces, per_piece[name], strict=True):
            if grids and p.name in grids:
                fps = lib.rates.motion_fps
                br = beat_rms(motion_beats(p.world, fps, lib.beat_config) / fps, grids[p.name])
                d["grid_beat_rms_s"], d["grid_beat_rms_ratio"] = br.rms_s, br.ratio
                on_grid[p.name] = br
        if on_grid:
            rows[name]["grid_beat_rms_ratio"] = pool_beat_rms(list(on_grid.values())).ratio
        pooled = charted_beat_rms(per_piece[name], on_grid)
        rows[name]["charted_beat_rms_s"], rows[name]["charted_beat_rms_ratio"] = pooled.rms_s, pooled.ratio
        log.info("%s done", name)
    if UNWARPED in rows:
        ref_pieces = {d["music"]: d for d in per_piece[UNWARPED]}
        for name, pieces in runs:
            ref = rows[UNWARPED]
            if name == REAL_ROW:  # the unwarped variant on the pairs' music only
                sub = [p for p in dict(runs)[UNWARPED] if p.name in {q.name for q in pieces}]
                ref = character_row(sub, root, feet, lib.rates, lib.beat_config)
                ref["motion2audio"] = float(np.nanmean([ref_pieces[p.name]["motion2audio"] for p in sub]))
            rows[name].update(relative_to(rows[name], ref))
            for d in per_piece[name]:
                if d["music"] in ref_pieces:
                    d.update(relative_to(d, ref_pieces[d["music"]]))
    return rows, per_piece


def print_style_shares(per_piece: dict[str, list[dict[str, Any]]]) -> None:
    """Share of ballroom / solo nodes per song (rows) and style setting or variant (columns)."""
    names = [n for n in per_piece if n != REAL_ROW]
    songs = [d["music"] for d in per_piece[names[0]]] if names else []
    print("ballroom/solo/idle share of nodes per song and row")
    print(f"{'music':34s}" + "".join(f"{n[:22]:>24s}" for n in names))
    for i, song in enumerate(songs):
        cells = [per_piece[n][i] for n in names]
        print(f"{song[:34]:34s}" + "".join(f"{_fmt(c['ballroom_share']):>8s}/{_fmt(c['solo_share'])}/"
                                          f"{_fmt(c.get('idle_share', float('nan'))):<7s}" for c in cells))
    print("the most danced genre per song and row (share of nodes)")
    for i, song in enumerate(songs):
        cells = [per_piece[n][i].get("genre_shares") or {"-": float("nan")} for n in names]
        print(f"{song[:34]:34s}" + "".join(f"{next(iter(g))[:14]:>15s} {_fmt(next(iter(g.values()))):<6s}"
                                          for g in cells))


def run_eval(args: argparse.Namespace) -> int:
    from engine.evaluation.heldout import evaluate_models

    from ..storage.loader import load_all

    loaded = load_all(args.library, args.models)
    if args.what == "models":
        t0 = time.monotonic()
        rep = evaluate_models(loaded.library, loaded.bundle, model_split(loaded), seed=args.seed, top_k=args.top_k,
                              index=loaded.index)
        rep["seconds"] = round(time.monotonic() - t0, 1)
        print(json.dumps(rep, indent=2))
        if args.json:
            Path(args.json).write_text(json.dumps(rep, indent=2) + "\n")
        return 0
    return run_dance_eval(loaded, args)


def run_dance_eval(loaded: Loaded, args: argparse.Namespace) -> int:
    split = model_split(loaded)
    music = load_music(args.music, loaded)
    real: list[Piece] = []
    if args.pairs:
        pair_music, real = load_pairs(args.pairs, loaded, split.held_out)
        music += pair_music
    if not music:
        raise InputError("nothing to evaluate: give --music files and/or --pairs DWM_DIR")
    rows, per_piece = evaluate_variants(loaded, music, real, list(args.variants), split, args.k, args.seed,
                                        style=args.style, styles=args.styles, mode=args.mode)
    print_table(rows)
    print("units: motion2audio/audio2motion squared frames at 60 fps; fpd/fmd m^2; jump metres; seconds wall time")
    print()
    print_table(rows, CHARACTER_COLUMNS)
    print(CHARACTER_UNITS)
    print()
    print_style_shares(per_piece)
    if args.json:
        doc = {"rows": rows, "music": [m[0] for m in music], "held_out": list(split.held_out), "pieces": per_piece,
               "k": args.k, "seed": args.seed}
        Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
    return 0
