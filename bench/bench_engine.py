"""Engine benchmarks: per-step time at K=512, batched DTW vs a librosa loop (the paper's kernel, then the
engine's warper with its step weights and time-map fit), and `choreograph dance` wall time.

Prints one JSON line per measurement. Machines here are shared and noisy: medians and ratios
measured in the same run are what to compare.

    python bench/bench_engine.py [--library LIB] [--models DIR] [--k 512] [--steps 60]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import librosa
import numpy as np
import soundfile as sf

from engine.choreography.choreographer import EngineConfig
from engine.choreography.dtw import MAX_RATE, MIN_RATE, STEPS, smoother_matrix, step_weights, subsequence_dtw_batch
from engine.music.features import LogMel
from engine.music.streaming import MelWindows
from stream.storage.audio_io import load_audio
from stream.storage.loader import load_all

MUSIC = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "music"
SONGS = ["Kevin_MacLeod_-_P_I_Tchaikovsky_Dance_of_the_Sugar_Plum_Fairy.hq.ogg", "Kevin_MacLeod_-_Vibe_Ace.hq.ogg"]


def emit(**kw: object) -> None:
    print(json.dumps(kw), flush=True)


def bench_steps(args: argparse.Namespace) -> None:
    loaded = load_all(args.library, args.models)
    audio = load_audio(MUSIC / SONGS[1], loaded.library.rates.sample_rate)
    wins = MelWindows(loaded.library.rates)
    wins.extend(LogMel(loaded.library.rates).offline(audio))
    wins.close()
    chor = loaded.choreographer(EngineConfig(k=args.k))
    key, _, value = args.baseline.partition("=")
    if key not in {f.name for f in dataclasses.fields(EngineConfig)}:
        raise SystemExit(f"bench_engine: --baseline {args.baseline!r}: EngineConfig has no field {key!r}")
    over: dict[str, Any] = {key: float(value)}
    base = loaded.choreographer(dataclasses.replace(EngineConfig(k=args.k), **over))  # the same run's baseline
    for c in (chor, base):
        for t in range(3):  # warm-up (JIT, first inference)
            c.step(wins.window(t))
        c.reset()
    times: list[float] = []
    base_times: list[float] = []
    for t in range(args.steps):  # interleaved, so that a busy moment of the machine falls on both
        for c, out in ((chor, times), (base, base_times)):
            t0 = time.perf_counter()
            c.step(wins.window(t))
            out.append(time.perf_counter() - t0)
    ms, base_ms = np.array(times) * 1000, np.array(base_times) * 1000
    emit(
        bench="engine_step",
        k=chor.k,
        steps=len(ms),
        median_ms=round(float(np.median(ms)), 2),
        p99_ms=round(float(np.percentile(ms, 99)), 2),
        max_ms=round(float(ms.max()), 2),
        target_median_ms=40,
        target_p99_ms=120,
        baseline=f"{args.baseline}, interleaved",
        baseline_median_ms=round(float(np.median(base_ms)), 2),
        median_ratio=round(float(np.median(ms) / np.median(base_ms)), 3),
    )
    # DTW: the batched kernel against looping librosa over the same K candidates
    rng = np.random.default_rng(0)
    q = chor.models.music_density(wins.window(5)[None])[0].astype(np.float64)
    idx = rng.choice(chor.index.n_clips, size=chor.k, replace=False)
    src = chor.index.density[idx].astype(np.float64)
    subsequence_dtw_batch(q, src)
    bt = []
    for _ in range(7):
        t0 = time.perf_counter()
        subsequence_dtw_batch(q, src)
        bt.append(time.perf_counter() - t0)
    lt = []
    for _ in range(3):
        t0 = time.perf_counter()
        for k in range(src.shape[0]):
            librosa.sequence.dtw(C=np.abs(q[:, None] - src[k][None, :]), subseq=True, step_sizes_sigma=STEPS)
        lt.append(time.perf_counter() - t0)
    emit(
        bench="dtw_batch_vs_librosa",
        k=int(src.shape[0]),
        batched_median_ms=round(1000 * float(np.median(bt)), 2),
        librosa_loop_median_ms=round(1000 * float(np.median(lt)), 1),
        speedup=round(float(np.median(lt) / np.median(bt)), 1),
        target_speedup=20,
    )
    bench_warp(chor.cfg, q, src)


def bench_warp(cfg: EngineConfig, q: np.ndarray, src: np.ndarray) -> None:
    """The engine's warper (weighted steps and the fitted time map) against the fairest baseline: a
    librosa loop with the same step weights, then the same fit (one matrix product for all K, the
    rate bounds and shifts vectorised in numpy)."""
    kw = dict(step_penalty=cfg.warp_step_penalty, equal_frames=cfg.warp_equal_frames, smooth=cfg.warp_smooth,
              peak_weight=cfg.warp_peak_weight, steady=cfg.warp_steady, taper=cfg.warp_taper)
    _, _, _, ours = subsequence_dtw_batch(q, src, **kw)  # type: ignore[arg-type]
    bt = []
    for _ in range(7):
        t0 = time.perf_counter()
        subsequence_dtw_batch(q, src, **kw)  # type: ignore[arg-type]
        bt.append(time.perf_counter() - t0)
    mul, add = step_weights(cfg.warp_step_penalty, cfg.warp_equal_frames)
    fit = smoother_matrix(q, cfg.warp_smooth, cfg.warp_peak_weight, cfg.warp_steady, cfg.warp_taper)
    lt, pos = [], np.empty_like(ours)
    for _ in range(3):
        t0 = time.perf_counter()
        for k in range(src.shape[0]):
            _, wp = librosa.sequence.dtw(C=np.abs(q[:, None] - src[k][None, :]), subseq=True, step_sizes_sigma=STEPS,
                                         weights_mul=mul, weights_add=add)
            path = np.full(q.shape[0], np.nan)
            path[wp[:, 0]] = wp[:, 1]
            gap = np.isnan(path)
            path[gap] = np.interp(np.flatnonzero(gap), np.flatnonzero(~gap), path[~gap])
            pos[k] = path
        if fit.shape[0]:
            sm = pos @ fit.T
            rate = np.clip(np.diff(sm, axis=1), MIN_RATE, MAX_RATE)
            p = np.concatenate([np.zeros((sm.shape[0], 1)), np.cumsum(rate, axis=1)], axis=1)
            p += np.maximum(sm.mean(1) - p.mean(1), 0)[:, None]
            p -= np.maximum(p[:, -1] - (src.shape[1] - 1), 0)[:, None]
            pos = np.where((p[:, :1] >= 0), p, pos)
        lt.append(time.perf_counter() - t0)
    emit(
        bench="warp_batch_vs_librosa",
        k=int(src.shape[0]),
        settings=kw,
        batched_median_ms=round(1000 * float(np.median(bt)), 2),
        baseline_median_ms=round(1000 * float(np.median(lt)), 1),
        speedup=round(float(np.median(lt) / np.median(bt)), 1),
        same_maps=bool(np.allclose(pos, ours, atol=1e-6)),
        target_speedup=20,
    )


def bench_dance(args: argparse.Namespace) -> None:
    rate = 44100
    parts = [librosa.load(str(MUSIC / s), sr=rate, mono=True)[0] for s in SONGS]
    song = np.concatenate(parts)[: 180 * rate]
    with tempfile.TemporaryDirectory() as d:
        wav = Path(d) / "three_minutes.wav"
        sf.write(wav, song, rate)
        cmd = [
            sys.executable,
            "-m",
            "stream.cli",
            "dance",
            str(wav),
            "-o",
            str(Path(d) / "out.npz"),
            "--k",
            str(args.k),
        ]
        if args.library:
            cmd += ["--library", args.library]
        if args.models:
            cmd += ["--models", args.models]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        wall = time.perf_counter() - t0
    emit(bench="dance_3min", seconds_of_music=round(len(song) / rate, 1), wall_s=round(wall, 2), target_wall_s=15)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--library")
    p.add_argument("--models")
    p.add_argument("--k", type=int, default=512)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--skip-dance", action="store_true")
    p.add_argument("--baseline", default="lambda_still=0", metavar="FIELD=NUMBER",
                   help="the step's same-run baseline: the engine with this EngineConfig number changed (default "
                        "lambda_still=0, no stillness term; warp_peak_weight=1: the time map's fit as before)")
    args = p.parse_args()
    bench_steps(args)
    if not args.skip_dance:
        bench_dance(args)


if __name__ == "__main__":
    main()
