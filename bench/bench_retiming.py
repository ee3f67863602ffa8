"""Re-timing benchmark (issue 12): does the warped dance keep its character, and does it buy beat alignment?

For the held-out Dance with Melody pairs of the models' split (their own performances out of the clip index, so
no pair dances clips of the dance it is compared with; --keep-own keeps them, as every run before this option
did) and the shared songs, dances every
song with `choreograph` and `no-retempo` (same library, models, K and seed; the pairs' real dances
as a reference) and prints one JSON line per song and variant with the character metrics
(engine.evaluation.dance_eval.piece_character), then one summary line per set with the set's rows and the
issue's "Done when" ratios of choreograph against no-retempo (each with its target and whether it
is met). The ratios of a set are ratios of the set's rows (speed and CV: means over songs; beat RMS:
pooled over all motion beats); the worst song's ratio is printed beside each.

    python bench/bench_retiming.py [--sets pairs songs] [--songs NAME...] [--quick] [--k 512] [--seed 0]
                                   [--baseline OLD.jsonl] [--library LIB] [--models DIR]

--songs keeps the songs whose name contains any of the words given (e.g. DANCE_C_6 Vibe_Ace);
--quick dances only the first 60 s of every song. --baseline: an earlier run's output; its
choreograph FPD / FMD per set are the "no worse than today" reference. The run on main before the
issue-12 changes (commit 1d03f38) is kept in bench/baselines/retiming_1d03f38.jsonl (and
retiming_1d03f38_quick.jsonl for --quick): pass it as --baseline. A full run takes about 2 minutes
of CPU (4 minutes wall on the shared 2-core machine), --quick about 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from common import real_street_reference  # bench/common.py (bench/ is the script's folder)

from engine.choreography.holdout import without_performances
from engine.evaluation.dance_eval import CHARACTER_KEYS, RELATIVE_KEYS
from stream.cli.evaluate import REAL_ROW, UNWARPED, evaluate_variants, load_music, load_pairs, model_split
from stream.storage.loader import load_all

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
MUSIC_EXT = (".ogg", ".mp3", ".wav", ".flac")
WARPED = "choreograph"
QUICK_S = 60.0
GRIDS = {  # (BPM, first beat s): the rhythm-game charts' beat grids (../shared/data/README.md)
    "Ace_of_Beat_-_B-Happy.ogg": (134.0, 0.0),
    "Juan_Linietsky_-_The_Second_Comeback.ogg": (116.052, 8.283),
}
ROW_KEYS = ("motion2audio", "fpd", "fmd", "max_boundary_jump_m", *CHARACTER_KEYS, *RELATIVE_KEYS, "grid_beat_rms_ratio",
            "charted_beat_rms_s", "charted_beat_rms_ratio", "genre_switches_per_min")
PIECE_KEYS = ("seconds", "frames", "steps", "contact_share", "motion2audio", "beat_n", *CHARACTER_KEYS, *RELATIVE_KEYS,
              "grid_beat_rms_s", "grid_beat_rms_ratio", "genre_switches_per_min")

# (name, row key, target, "min" = at least / "max" = at most); checked on the choreograph row
TARGETS = (
    ("speed_ratio", "speed_ratio", 0.9, "min"),
    ("speed_cv_ratio", "cv_ratio", 1.15, "max"),
    ("half_or_double_share", "half_or_double_share", 0.10, "max"),
    ("beat_rms_over_random", "beat_rms_ratio", 0.8, "max"),
    ("beat_rms_vs_unwarped", "beat_rms_vs_unwarped", 0.85, "max"),
    ("floor_spread_m", "floor_spread_m", 0.2, "max"),
    ("jump_p999_m", "jump_p999_m", 0.35, "max"),
)


def _r(v: Any) -> Any:
    """Rounded for printing; non-finite floats become null."""
    if isinstance(v, float):
        return round(v, 4) if math.isfinite(v) else None
    return v


def emit(**kw: Any) -> None:
    print(json.dumps({k: _r(v) for k, v in kw.items()}), flush=True)


def grid_beats(bpm: float, first_s: float, duration_s: float) -> np.ndarray:
    """Beat i at first + i * 60 / bpm, up to the end of the music: (B,) seconds."""
    return first_s + np.arange(int((duration_s - first_s) * bpm / 60.0) + 1) * 60.0 / bpm


def _keep(names: list[str], words: list[str] | None) -> list[str]:
    return names if not words else [n for n in names if any(w.lower() in n.lower() for w in words)]


def _met(value: float, target: float, kind: str) -> bool | None:
    if not math.isfinite(value):
        return None
    return value >= target if kind == "min" else value <= target


def summary(set_name: str, rows: dict[str, dict[str, float]], per_piece: dict[str, list[dict[str, Any]]],
            baseline: dict[str, Any] | None, seconds: float, quick: bool) -> dict[str, Any]:
    """The summary line of one set: its rows and the Done-when checks of the choreograph row."""
    ch = dict(rows.get(WARPED, {}))
    ch["half_or_double_share"] = ch.get("slow_share", math.nan) + ch.get("fast_share", math.nan)
    pieces = per_piece.get(WARPED, [])
    for p in pieces:
        p["half_or_double_share"] = p["slow_share"] + p["fast_share"]
    checks: dict[str, Any] = {}
    for name, key, target, kind in TARGETS:
        value = float(ch.get(key, math.nan))
        vals = [float(p[key]) for p in pieces if key in p and math.isfinite(float(p[key]))]
        worst = (min(vals) if kind == "min" else max(vals)) if vals else math.nan
        checks[name] = {"value": _r(value), "target": target, "kind": kind, "met": _met(value, target, kind),
                        "worst_song": _r(worst)}
    names = [p["music"] for p in pieces]
    same = (baseline is not None and sorted(baseline.get("song_names") or []) == sorted(names)
            and baseline.get("quick") == quick)
    for key in ("fpd", "fmd"):
        old = (baseline or {}).get(key) if same else None
        value = float(ch.get(key, math.nan))
        checks[key] = {"value": _r(value), "baseline": old, "kind": "max",
                       "met": _met(value, float(old), "max") if old is not None else None}
    if baseline is not None and not same:
        checks["fpd"]["note"] = checks["fmd"]["note"] = "baseline has other songs or --quick: not compared"
    return {"bench": "retiming_summary", "set": set_name, "songs": len(pieces), "song_names": names,
            "quick": quick, "seconds": round(seconds, 1),
            "rows": {v: {k: _r(r.get(k, math.nan)) for k in ROW_KEYS} for v, r in rows.items()},
            "done_when": checks}


def read_baseline(path: str | None) -> dict[str, dict[str, Any]]:
    """Set name -> the choreograph row's fpd / fmd in an earlier run's summary lines."""
    out: dict[str, dict[str, Any]] = {}
    if not path:
        return out
    lines = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    for d in lines:
        if d.get("bench") == "retiming_summary":
            row = d["rows"].get(WARPED, {})
            songs = [e for e in lines if e.get("bench") == "retiming" and e.get("set") == d["set"]]
            out[d["set"]] = {"fpd": row.get("fpd"), "fmd": row.get("fmd"),
                             "song_names": d.get("song_names", sorted({e["song"] for e in songs})),
                             "quick": d.get("quick", any(e.get("quick") for e in songs))}
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--library")
    p.add_argument("--models")
    p.add_argument("--k", type=int, default=512)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sets", nargs="+", choices=("pairs", "songs"), default=["pairs", "songs"])
    p.add_argument("--songs", nargs="+", metavar="WORD", help="only songs whose name contains one of these")
    p.add_argument("--quick", action="store_true", help=f"only the first {QUICK_S:.0f} s of every song")
    p.add_argument("--pairs", default=str(DATA / "dance-with-melody"), help="Dance with Melody folder")
    p.add_argument("--music", default=str(DATA / "music"), help="folder of songs")
    p.add_argument("--baseline", help="an earlier run's output (JSON lines): FPD/FMD reference")
    p.add_argument("--keep-own", action="store_true",
                   help="keep the held-out pairs' own performances in the clip index (before this option: the dance "
                        "of a pair could take clips of the very dance it is compared with)")
    p.add_argument("--mode", choices=("auto", "dance", "idle"), default="dance",
                   help="the operator mode of every dance (default dance: the re-timing of the dance itself; auto: as "
                        "served, the listener idling what it does not hear as music)")
    p.add_argument("--style", default="auto", help="the style setting of both variants (a genre, ballroom, street, "
                                                   "auto; default auto): per-source figures with ballroom / street")
    args = p.parse_args()
    seconds = QUICK_S if args.quick else None
    baseline = read_baseline(args.baseline)
    loaded = load_all(args.library, args.models)
    split = model_split(loaded)
    variants = [WARPED, UNWARPED]
    for set_name in args.sets:
        t0 = time.monotonic()
        run = loaded
        if set_name == "pairs":
            held = _keep(sorted(split.held_out), args.songs)
            if not held:
                continue
            music, real = load_pairs(args.pairs, loaded, held, seconds)
            if not args.keep_own:  # each pair's own recorded dance is what it is judged against: not in the index
                run = dataclasses.replace(loaded, index=without_performances(loaded.index, [m[0] for m in music]))
        else:
            files = sorted(f.name for f in Path(args.music).iterdir() if f.suffix.lower() in MUSIC_EXT)
            music, real = load_music([Path(args.music) / f for f in _keep(files, args.songs)], loaded, seconds), []
        if not music:
            continue
        grids = {name: grid_beats(*GRIDS[name], audio.shape[0] / loaded.library.rates.sample_rate)
                 for name, audio, _ in music if name in GRIDS}
        rows, per_piece = evaluate_variants(run, music, real, variants, split, args.k, args.seed, grids,
                                            style=args.style, mode=args.mode)
        for variant in [*variants, REAL_ROW]:
            for d in per_piece.get(variant, []):
                emit(bench="retiming", set=set_name, song=d["music"], variant=variant, k=args.k, seed=args.seed,
                     quick=args.quick, style=args.style, ballroom_share=d.get("ballroom_share", math.nan),
                     solo_share=d.get("solo_share", math.nan), idle_share=d.get("idle_share", math.nan),
                     mode=args.mode, **{k: d.get(k, math.nan) for k in PIECE_KEYS})
        line = summary(set_name, rows, per_piece, baseline.get(set_name), time.monotonic() - t0, args.quick)
        line["style"] = args.style
        if set_name == "songs":  # the songs have no real dance: real AIST++ dancers (solo, street) stand in
            ref = real_street_reference(loaded.library)
            line["real_aistpp"] = ref
            ch = line["rows"].get(WARPED, {}).get("jump_p999_m")
            if ch is not None and ref["jump_p999_m"]:
                line["done_when"]["jump_p999_vs_real"] = {"value": round(ch / ref["jump_p999_m"], 3), "target": 1.1,
                                                         "kind": "max", "met": ch / ref["jump_p999_m"] <= 1.1}
            fs = line["rows"].get(WARPED, {}).get("floor_spread_m")
            if fs is not None and ref.get("floor_spread_m"):  # a reference, not a target
                line["floor_spread_vs_real"] = round(fs / ref["floor_spread_m"], 3)
        print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
