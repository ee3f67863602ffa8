"""Calibrate how the dance joins its nodes on Dance with Melody songs nobody reports on.

    .venv/bin/python bench/calibrate_joins.py [--param inertia_s] [--values 0.3 0.4 0.5] [--seconds 60] [--every 2]
                                              [--style auto] [--set FIELD=VALUE ...]

A join (a node that does not continue the last one) is inertialized: the old motion's pose and velocity offset
decays into the new one's over EngineConfig.inertia_s. The decaying offset adds its own velocity: the joints
move 10-20 % faster than either motion for the 0.1-0.2 s after a join, and the frames either side of that
bump read as speed minima: motion beats nobody danced, off the music's beat (1.7 beats per second within 0.35 s
after a join, 1.3 elsewhere). --param names the EngineConfig field to try (inertia_s: a slower decay, a
smaller bump; any float field of EngineConfig).

For every Dance with Melody performance the models' split trains on (never the held-out pairs that
bench/bench_retiming.py reports, nor the shared songs), its own performance out of the clip index
(engine.choreography.holdout): its first --seconds danced in forced dance mode (auto style, K 512) with each --value
of --param. Per value one JSON line, pooled over the songs: the beat RMS against the music's beats (s) and within
0.35 s after a join and elsewhere, motion beats per second there, joins per minute, the largest per-frame joint
jump's p99.9, mean joint speed and its CV, and the same of the real dances. The last line names the value with the
lowest beat RMS among those whose jump p99.9 is at most 1.1x the real dances' (issue 22's bound), whose mean speed is
within 3 % of the first value's and whose speed CV is at most 3 % above it. About 10 s per
song and value on the shared 2-core machine (--every N: every N-th song; --every 4: 9 songs, 3 values in 4 min).

Every line also gives the genre switches per minute of the dance and its median genre run (s): the real dances
keep one genre (a performance has one). --style street (or a street genre) dances the same songs with street clips
only: real music nobody reports on, danced the way the shared songs mostly are. The jump bound is then against the
real AIST++ dancers (the street family's recordings; printed as the "real_aistpp" line) instead of the songs'
ballroom dances.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from typing import Any, cast

import numpy as np

# bench/common.py (bench/ is the script's folder)
from common import DWM, REPO, calibration_set, float_fields, float_settings, logger, real_street_reference

sys.path.insert(0, str(REPO))

from engine.choreography.holdout import without_performances  # noqa: E402
from engine.config import EngineConfig  # noqa: E402
from engine.evaluation.character import beat_distances, speed_stats  # noqa: E402
from engine.music.features import motion_beats  # noqa: E402
from stream.cli.dance import choreograph_audio  # noqa: E402
from stream.cli.evaluate import load_pairs  # noqa: E402

log = logger("calibrate_joins")
AFTER_S = 0.35  # a beat this soon after a join is the join's (the blend lasts 0.3 s)
JUMP_VS_REAL = 1.1  # a value may raise the jump p99.9 up to this times the real dances' (issue 22's bound) ...
KEEP = 0.03  # ... and move the mean speed and its CV by at most this share of the first value's


def join_frames(nodes: list) -> np.ndarray:
    """(S,) first frames of the nodes that do not continue the node before (a new clip, segment or place in it)."""
    n = nodes[0].world.shape[0] if nodes else 0  # frames per node
    return np.array([b.t * n for a, b in zip(nodes[:-1], nodes[1:], strict=True) if not b.continues(a)], np.int64)


def beat_split(beats_s: np.ndarray, music_s: np.ndarray, joins_s: np.ndarray, duration_s: float) -> dict[str, float]:
    """Squared distances of the motion beats to the nearest music beat, summed after joins and elsewhere, with the
    counts and the time each part covers (for pooling over songs)."""
    d, dist, _ = beat_distances(beats_s, music_s)
    dist2 = dist ** 2
    def since(t: np.ndarray) -> np.ndarray:
        if joins_s.size == 0:
            return np.full(t.shape, np.inf)
        j = np.searchsorted(joins_s, t, side="right") - 1
        return np.where(j >= 0, t - joins_s[np.maximum(j, 0)], np.inf)
    near = since(d) < AFTER_S
    grid = np.arange(int(duration_s * 100)) / 100.0
    t_near = float((since(grid) < AFTER_S).mean() * duration_s)
    return {"sq_near": float(dist2[near].sum()), "n_near": int(near.sum()), "sq_far": float(dist2[~near].sum()),
            "n_far": int((~near).sum()), "t_near": t_near, "t_far": duration_s - t_near}


def genre_runs(genres: list[str | None]) -> np.ndarray:
    """(R,) seconds of each run of consecutive nodes of one genre."""
    if not genres:
        return np.zeros(0)
    cuts = [i for i in range(1, len(genres)) if genres[i] != genres[i - 1]]
    return np.diff(np.array([0, *cuts, len(genres)], np.float64))


def street_style(style: str) -> bool:
    """Whether style setting ``style`` picks street clips only (the family, or a genre of it)."""
    from engine.choreography.styles import STREET, family_of

    s = style.strip().lower()
    return s == STREET or (s not in ("auto", "ballroom") and family_of(s) == STREET)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="the first seconds of every song (default 60)")
    floats = float_fields()
    ap.add_argument("--param", default="inertia_s", choices=floats, metavar="FIELD",
                    help="the EngineConfig float field to try (default inertia_s)")
    ap.add_argument("--values", type=float, nargs="+", default=[0.3, 0.4, 0.5],
                    help="its values, the first the reference (default 0.3 0.4 0.5)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="another EngineConfig float field held at VALUE for every value tried (repeatable)")
    ap.add_argument("--every", type=int, default=2, help="every N-th training song (default 2)")
    ap.add_argument("--k", type=int, default=512)
    ap.add_argument("--style", default="auto", help="the style setting of every dance (default auto; street: street "
                                                    "clips only, the jump bound against real AIST++ dancers)")
    args = ap.parse_args(argv)
    fixed: dict[str, Any] = float_settings(args.set, ap.error, exclude=(args.param,))  # EngineConfig fields (floats)
    loaded, split, names = calibration_set(args.every)
    lib = loaded.library
    fps, root = lib.rates.motion_fps, lib.skeleton.root
    rows: list[float | str] = ["real", *args.values]
    acc: dict[float | str, dict[str, list]] = {v: {} for v in rows}

    def add(v: float | str, world: np.ndarray, joins: np.ndarray, music_s: np.ndarray,
            genres: list[str | None] | None = None) -> None:
        part = beat_split(motion_beats(world, fps, lib.beat_config) / fps, music_s, joins / fps,
                          world.shape[0] / fps)
        speed, cv = speed_stats(world, root, fps)
        a = acc[v]
        for k, x in part.items():
            a.setdefault(k, []).append(x)
        a.setdefault("joins", []).append(joins.size)
        a.setdefault("minutes", []).append(world.shape[0] / fps / 60)
        a.setdefault("steps", []).append(np.linalg.norm(np.diff(world, axis=0), axis=-1).max(axis=1))
        a.setdefault("speed", []).append(speed)
        a.setdefault("cv", []).append(cv)
        runs = genre_runs(genres or [])
        a.setdefault("genre_switches", []).append(max(runs.size - 1, 0))
        a.setdefault("genre_runs", []).append(runs)

    def last_rms(a: dict[str, list]) -> float:
        return float(np.sqrt((a["sq_near"][-1] + a["sq_far"][-1]) / max(a["n_near"][-1] + a["n_far"][-1], 1)))

    for i, name in enumerate(names):
        music, real = load_pairs(DWM, loaded, [name], args.seconds)
        run = dataclasses.replace(loaded, index=without_performances(loaded.index, [name]))
        _, audio, beats = music[0]
        music_s = np.asarray(beats, np.float64)
        add("real", np.asarray(real[0].world, np.float64), np.zeros(0, np.int64), music_s)
        for v in args.values:
            cfg = dataclasses.replace(EngineConfig(k=args.k, style=args.style, style_ref_exclude=tuple(split.held_out),
                                                   mode="dance"), **fixed, **cast(dict[str, Any], {args.param: v}))
            res = choreograph_audio(run, audio, cfg, name, progress=False)
            add(v, res.world, join_frames(list(res.nodes)), music_s,
                [run.index.genre[nd.clip] if nd.clip >= 0 else None for nd in res.nodes])
        log(f"{i + 1}/{len(names)} {name}: " + ", ".join(f"{v:g}: rms {last_rms(acc[v]):.4f}" for v in args.values)
            + f", real {last_rms(acc['real']):.4f}")
    lines = []
    for v in rows:
        a = {k: (np.concatenate(x) if k in ("steps", "genre_runs") else np.asarray(x, np.float64))
             for k, x in acc[v].items()}
        n_near, n_far = a["n_near"].sum(), a["n_far"].sum()
        line = {"bench": "joins_calibration", "param": args.param, "value": v, "set": fixed, "songs": len(names),
                "seconds": args.seconds,
                "beat_rms_s": round(float(np.sqrt((a["sq_near"].sum() + a["sq_far"].sum()) / (n_near + n_far))), 4),
                "beat_rms_after_join_s": round(float(np.sqrt(a["sq_near"].sum() / max(n_near, 1))), 4),
                "beat_rms_elsewhere_s": round(float(np.sqrt(a["sq_far"].sum() / max(n_far, 1))), 4),
                "beats_per_s_after_join": round(float(n_near / max(a["t_near"].sum(), 1e-9)), 3),
                "beats_per_s_elsewhere": round(float(n_far / a["t_far"].sum()), 3),
                "joins_per_min": round(float(a["joins"].sum() / a["minutes"].sum()), 2),
                "jump_p999_m": round(float(np.percentile(a["steps"], 99.9)), 4),
                "speed_ms": round(float(a["speed"].mean()), 4), "speed_cv": round(float(a["cv"].mean()), 4),
                "genre_switches_per_min": round(float(a["genre_switches"].sum() / a["minutes"].sum()), 2),
                "genre_run_median_s": float(np.median(a["genre_runs"])) if a["genre_runs"].size else None}
        lines.append(line)
        print(json.dumps(line), flush=True)
    real_line, base = lines[0], lines[1]
    real_jump = real_line["jump_p999_m"]
    if street_style(args.style):
        ref = real_street_reference(lib)
        real_jump = ref["jump_p999_m"]
        print(json.dumps({"bench": "joins_calibration", "param": args.param, "value": "real_aistpp", **ref}),
              flush=True)
    ok = [ln for ln in lines[1:] if ln["jump_p999_m"] <= JUMP_VS_REAL * real_jump
          and abs(ln["speed_ms"] / base["speed_ms"] - 1) <= KEEP and ln["speed_cv"] <= base["speed_cv"] * (1 + KEEP)]
    best = min(ok or [base], key=lambda ln: ln["beat_rms_s"])
    print(json.dumps({"bench": "joins_calibration_choice", "param": args.param, "value": best["value"],
                      "beat_rms_s": best["beat_rms_s"], "first_value_beat_rms_s": base["beat_rms_s"],
                      "real_beat_rms_s": real_line["beat_rms_s"]}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
