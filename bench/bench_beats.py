"""Streamed music beats against the two charted beat grids, beside librosa's offline tracker (JSON lines).

    .venv/bin/python bench/bench_beats.py                 # both songs, latency 0 and full
    .venv/bin/python bench/bench_beats.py --k 64 --cost-hops 200

The beats are the stream's own: ``stream.live.engine_thread.dance_live`` (the server's hops -> LiveDancer -> the
engine, no sockets; the node for second t taken ``--lead-s`` before it is due, as the server does), each
node's ``music_beats`` (what sets a pose's ``music_beat`` flag) put at their
music time. The grids are the rhythm-game charts' (../shared/data/README.md): B-Happy 134 BPM from
0.000 s, The Second Comeback 116.052 BPM from 8.283 s, beat i at first + i * 60 / bpm.

Score (the issue's wording: "F-measure, 70 ms, the grid's level or half of it, so an off-beat counts as
wrong"): beats from 70 ms before the grid's first beat to the end of the song are matched one to one with
grid beats within 70 ms; F = 2PR / (P + R). The same is done against the grid at half its tempo (every
other beat, either phase) and the best of the three is the score. Beats half a beat off match nothing at
any of these levels. ``on`` / ``off`` count the beats within 15 % of a beat of a grid beat / of a half-beat.

Baselines in the same run: librosa's offline tracker over the whole file, on the project's onset envelope
(``engine.music.features.music_beats``, what the library stores) and as ``librosa.beat.beat_track(y=...)``
with its defaults. The music beats do not depend on the dance, so a small K is the default (the step still
runs). The last line times one hop of beat tracking: the tracker (60 frames fed and one window's cue) against
what each node ran before (librosa's tempo estimate on the last 8 s and its beat tracker on 9 s), medians
over the same hops of B-Happy, with their ratio.

With --dance-seconds S, the first S seconds of each song are also danced offline (``choreograph dance``'s
``dance_offline``) with each tempo target (EngineConfig.tempo_target: "tm", T_m alone as in the paper,
"fused" and "tracker"), and the dance's motion beats (speed minima of the warped source motion) are put
against the charted grid: RMS distance to the nearest grid beat over what beats at random phase give
(P / sqrt(12)), and the F-measure above (grid level or half of it).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from engine.choreography.dance import dance_offline  # noqa: E402
from engine.choreography.live import dance_live  # noqa: E402
from engine.config import FULL_LATENCY_S, EngineConfig  # noqa: E402
from engine.music.features import LogMel, music_beats, onset_strength  # noqa: E402
from engine.music.streaming import MelWindows, MusicTracker, beat_period_frames  # noqa: E402
from stream.storage.audio_io import load_audio  # noqa: E402
from stream.storage.loader import load_all  # noqa: E402

MUSIC = REPO.parent / "shared" / "data" / "music"
GRIDS = {  # file: (bpm, first beat s)
    "Ace_of_Beat_-_B-Happy.ogg": (134.0, 0.0),
    "Juan_Linietsky_-_The_Second_Comeback.ogg": (116.052, 8.283),
}
TOL = 0.07


def grid(bpm: float, first: float, duration: float) -> np.ndarray:
    n = int(np.floor((duration - first) * bpm / 60.0)) + 1
    g = first + np.arange(n) * 60.0 / bpm
    return g[g < duration]


def f_measure(est: np.ndarray, ref: np.ndarray, tol: float = TOL) -> float:
    """One-to-one matches within ``tol`` (each reference beat taken by its nearest free estimate, in order;
    optimal here since the tolerance is far below half a beat), F = 2PR / (P + R)."""
    est, ref = np.sort(est), np.sort(ref)
    if est.size == 0 or ref.size == 0:
        return 0.0
    used = np.zeros(ref.size, bool)
    hits = 0
    for e in est:
        i = int(np.searchsorted(ref, e))
        cands = [j for j in (i - 1, i) if 0 <= j < ref.size and not used[j] and abs(ref[j] - e) <= tol]
        if cands:
            j = min(cands, key=lambda c: abs(ref[c] - e))
            used[j] = True
            hits += 1
    if hits == 0:
        return 0.0
    p, r = hits / est.size, hits / ref.size
    return 2 * p * r / (p + r)


def score(est: np.ndarray, bpm: float, first: float, duration: float) -> dict[str, float | int]:
    """The grid's level or half of it (either phase): the best F; with on / off-beat counts."""
    ref = grid(bpm, first, duration)
    est = np.asarray(est, np.float64)
    est = est[(est >= first - TOL) & (est < duration)]
    levels = {"grid": f_measure(est, ref), "half_a": f_measure(est, ref[0::2]), "half_b": f_measure(est, ref[1::2])}
    best = max(levels, key=lambda k: levels[k])
    ph = ((est - first) * bpm / 60.0) % 1.0
    return {"f": round(levels[best], 3), "level": best, "f_grid_level": round(levels["grid"], 3),
            "on": int(((ph < 0.15) | (ph > 0.85)).sum()), "off": int(((ph > 0.35) & (ph < 0.65)).sum()),
            "beats": int(est.size), "grid_beats": int(ref.size)}


def streamed_beats(nodes: list) -> np.ndarray:
    b = [n.t + np.asarray(n.music_beats, np.float64) for n in nodes]
    return np.concatenate(b) if b else np.zeros(0)


def hop_cost(mel: np.ndarray, hops: int) -> dict[str, float]:
    """Per-hop beat tracking cost (ms): the tracker against what each node ran before, same hops."""
    from engine.config import RATES

    fps = RATES.mel_fps
    hops = min(hops, mel.shape[0] // fps - 5)
    wins = MelWindows(RATES)
    music = MusicTracker(RATES)
    new, old = [], []
    for t in range(hops):
        wins.extend(mel[t * fps:(t + 1) * fps])
        t0 = time.perf_counter()
        music.cue(wins, max(0, t - 3))  # latency 0: everything heard feeds the tracker
        new.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        heard = wins.mel
        period = beat_period_frames(heard, RATES)
        tail = heard[-9 * fps:]
        if tail.shape[0] >= 2 * fps:
            music_beats(onset_strength(tail, RATES), RATES, bpm=60.0 * fps / period)
        old.append(time.perf_counter() - t0)
    a, b = float(np.median(new)) * 1e3, float(np.median(old)) * 1e3
    return {"tracker_ms_p50": round(a, 4), "librosa_per_node_ms_p50": round(b, 3),
            "tracker_ms_max": round(float(np.max(new)) * 1e3, 3), "ratio": round(b / a, 1), "hops": hops}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--music", type=Path, default=MUSIC)
    ap.add_argument("--latencies", nargs="*", type=float, default=[0.0, FULL_LATENCY_S])
    ap.add_argument("--k", type=int, default=16)
    ap.add_argument("--lead-s", type=float, default=0.3,
                    help="the engine takes each node this long before it is due (the server's lead_s, 0.3 s)")
    ap.add_argument("--library", default=None)
    ap.add_argument("--models", default=None)
    ap.add_argument("--cost-hops", type=int, default=120, help="hops timed for the cost line (0: none)")
    ap.add_argument("--dance-seconds", type=float, default=0.0, help="also dance S s per tempo target (0: no)")
    ap.add_argument("--dance-k", type=int, default=64)
    args = ap.parse_args(argv)
    import librosa

    loaded = load_all(args.library, args.models)
    rates = loaded.library.rates
    sr = rates.sample_rate
    logmel = LogMel(rates)
    mels = {}
    for name, (bpm, first) in GRIDS.items():
        audio = load_audio(args.music / name, sr)
        dur = audio.shape[0] / sr
        mel = logmel.offline(audio)
        mels[name] = mel
        t0 = time.monotonic()
        _, lb = music_beats(onset_strength(mel, rates), rates)
        print(json.dumps({"bench": "beats", "song": name,
                          "tracker": "librosa offline (engine.music.features.music_beats)",
                          **score(lb, bpm, first, dur), "seconds": round(time.monotonic() - t0, 1)}), flush=True)
        _, frames = librosa.beat.beat_track(y=audio, sr=sr)
        lb2 = librosa.frames_to_time(frames, sr=sr)
        print(json.dumps({"bench": "beats", "song": name, "tracker": "librosa offline (beat_track(y) defaults)",
                          **score(lb2, bpm, first, dur)}), flush=True)
        for lat in args.latencies:
            t0 = time.monotonic()
            _, nodes = dance_live(loaded.engine(EngineConfig(k=args.k)), audio, lat, rates, lead_s=args.lead_s)
            print(json.dumps({"bench": "beats", "song": name, "tracker": "stream (LiveDancer)", "latency_s": lat,
                              "lead_s": args.lead_s,
                              **score(streamed_beats(nodes), bpm, first, dur), "k": args.k,
                              "seconds": round(time.monotonic() - t0, 1)}), flush=True)
    if args.dance_seconds > 0:
        for name, (bpm, first) in GRIDS.items():
            n = int(args.dance_seconds * rates.mel_fps)
            mel = mels[name][:n]
            dur = mel.shape[0] / rates.mel_fps
            period = 60.0 / bpm
            for target in ("tm", "fused", "tracker"):
                res = dance_offline(loaded.engine(EngineConfig(k=args.dance_k, tempo_target=target)), mel, dur)
                mb = res.motion_beats_s()
                mb = mb[mb >= first]
                g = grid(bpm, first, dur + period)
                d = np.abs(mb[:, None] - g[None, :]).min(axis=1) if mb.size else np.zeros(0)
                rms = float(np.sqrt(np.mean(d**2))) if d.size else float("nan")
                print(json.dumps({"bench": "beats_dance", "song": name, "tempo_target": target, "seconds": dur,
                                  "k": args.dance_k, "motion_beats": int(mb.size),
                                  "rms_over_random_phase": round(rms / (period / np.sqrt(12.0)), 3),
                                  "f_vs_grid": score(mb, bpm, first, dur)["f"]}), flush=True)
    if args.cost_hops > 0:
        print(json.dumps({"bench": "beats_hop_cost", "song": "Ace_of_Beat_-_B-Happy.ogg",
                          **hop_cost(mels["Ace_of_Beat_-_B-Happy.ogg"], args.cost_hops)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
