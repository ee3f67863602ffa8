"""Streamed music beats per shared song, against the charts or a stated reference, with their off-beat share;
the synthetic trap; a DJ's song change (cut, 4-s crossfade); the tracker's cost per hop (JSON lines).

    .venv/bin/python bench/bench_beats.py --baseline 1e9504b            # every shared song, before and after
    .venv/bin/python bench/bench_beats.py --dwm --baseline 1e9504b      # and the 37 Dance with Melody songs
    .venv/bin/python bench/bench_beats.py --songs charted --no-change   # the two charted songs only

The beats are the stream's own: ``engine.choreography.live.dance_live`` (the server's hops -> LiveDancer -> the
engine, no sockets; the node for second t taken ``--lead-s`` before it is due, as the server does), each
node's ``music_beats`` (what sets a pose's ``music_beat`` flag) put at their music time, at latency 0 and full.
``--baseline REV`` runs the same streams a second time with ``engine/music/beattrack.py`` as it was at git
revision REV (loaded beside the current one and put in MusicTracker's place): before and after in one run.

References. The charted songs (../shared/data/README.md): B-Happy 134 BPM from 0.000 s, The Second Comeback
116.052 BPM from 8.283 s, beat i at first + i * 60 / bpm. Every other song has no ground truth: its reference is
librosa's offline tracker over the whole file (``librosa.beat.beat_track(y=...)``, defaults), whose known limit
is its phase (on the charted songs it scores F 0.28 on B-Happy, most of its beats on the off-beat, and 0.997 on
The Second Comeback); the row also gives the agreement with the library's own beats (``music_beats``: librosa on
the project's onset envelope, F 0.25 / 0.39 on the charts). So on those songs a low F or a high off-beat share
can be the reference's error as well as the tracker's: read them with both references.

Score: beats from 70 ms before the reference's first beat to the end are matched one to one with reference beats
within 70 ms; F = 2PR / (P + R), the best of the reference's level and half of it (either phase), so an off-beat
counts as wrong. ``off_share``: the share of beats nearer the half-beat than the beat (phase in (0.25, 0.75) of
the reference's beat interval that holds them).

Trap: kick on the beat, a louder hi-hat on the off-beat (tests/engine/music/test_beatphase.py's ``trap``), 40 s
at 100, 120, 128 BPM, through dance_live at latency 0. Song change: 40 s of one charted song (from 30 s in) then
the other (from 30 s in), cut or crossfaded over 4 s centred on the change c, both directions; F at latency 0 on
the new song's grid over [c + 4, c + 24]; and the pop check: the largest per-frame joint displacement of the
dance (m, 20 fps) over [c - 2, c + 6] against its largest and its 99th percentile elsewhere.

Cost: one hop of beat tracking (60 frames fed and one window's cue, latency 0) over the same hops of B-Happy,
the median for the tracker now, the baseline's (with --baseline) and librosa's per-node estimate, with ratios.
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
from engine.config import FULL_LATENCY_S, RATES, EngineConfig  # noqa: E402
from engine.music.features import LogMel, music_beats, onset_strength  # noqa: E402
from engine.music.streaming import MelWindows, MusicTracker, beat_period_frames  # noqa: E402
from stream.storage.audio_io import load_audio  # noqa: E402
from stream.storage.loader import load_all  # noqa: E402

MUSIC = REPO.parent / "shared" / "data" / "music"
DWM = REPO.parent / "shared" / "data" / "dance-with-melody"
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


def score(est: np.ndarray, ref: np.ndarray, duration: float) -> dict[str, float | int | str]:
    """The reference's level or half of it (either phase): the best F; the off-beat share and counts."""
    est = np.sort(np.asarray(est, np.float64))
    ref = np.sort(np.asarray(ref, np.float64))
    if ref.size < 2:
        return {"f": float("nan"), "off_share": float("nan"), "beats": int(est.size), "ref_beats": int(ref.size)}
    est = est[(est >= ref[0] - TOL) & (est < duration)]
    levels = {"ref": f_measure(est, ref), "half_a": f_measure(est, ref[0::2]), "half_b": f_measure(est, ref[1::2])}
    best = max(levels, key=lambda k: levels[k])
    i = np.clip(np.searchsorted(ref, est, side="right") - 1, 0, ref.size - 2)
    ph = (est - ref[i]) / (ref[i + 1] - ref[i])
    inside = (ph >= -0.5) & (ph <= 1.5)
    off = (ph > 0.25) & (ph < 0.75) & inside
    return {"f": round(levels[best], 3), "level": best, "f_ref_level": round(levels["ref"], 3),
            "off_share": round(float(off.sum()) / max(1, int(inside.sum())), 3), "beats": int(est.size),
            "ref_beats": int(ref.size)}


def streamed_beats(nodes: list) -> np.ndarray:
    b = [n.t + np.asarray(n.music_beats, np.float64) for n in nodes]
    return np.concatenate(b) if b else np.zeros(0)


def load_baseline(rev: str):  # noqa: ANN201 (a module)
    """engine/music/beattrack.py as it was at git revision ``rev``, as module engine.music.beattrack_baseline."""
    import importlib.util
    import subprocess
    import tempfile

    src = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:engine/music/beattrack.py"], check=True,
                         capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp(prefix="beattrack_baseline_")) / "beattrack_baseline.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("engine.music.beattrack_baseline", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


class use_tracker:  # noqa: N801 (a context manager)
    """Put a tracker module's BeatTracker / BeatTrackConfig in MusicTracker's place (None: the current one)."""

    def __init__(self, mod) -> None:  # noqa: ANN001
        self.mod = mod

    def __enter__(self) -> None:
        import engine.music.streaming as st

        self.saved = (st.BeatTracker, st.BeatTrackConfig)
        if self.mod is not None:
            st.BeatTracker, st.BeatTrackConfig = self.mod.BeatTracker, self.mod.BeatTrackConfig

    def __exit__(self, *exc: object) -> None:
        import engine.music.streaming as st

        st.BeatTracker, st.BeatTrackConfig = self.saved


def trap(seconds: float, bpm: float, hat_gain: float = 2.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The test's trap: a kick (150 -> 50 Hz) on every beat, a hi-hat (noise above 4 kHz, twice the kick's peak)
    on every off-beat, over faint noise. Returns (audio float32, beat times s)."""
    from scipy.signal import butter, sosfilt

    sr = RATES.sample_rate
    rng = np.random.default_rng(seed)
    n = int(seconds * sr)
    y = rng.normal(0, 0.003, n)
    tk = np.arange(int(0.25 * sr)) / sr
    kick = np.sin(2 * np.pi * np.cumsum(50 + 100 * np.exp(-tk / 0.03)) / sr) * np.exp(-tk / 0.12)
    sos = butter(4, 4000, "highpass", fs=sr, output="sos")
    th = np.arange(int(0.06 * sr)) / sr
    beat = 60.0 / bpm
    times = np.arange(0.5, seconds - 0.3, beat)
    for t in times:
        i = int(t * sr)
        y[i: i + kick.size] += 0.4 * kick[: n - i]
        j = int((t + beat / 2) * sr)
        hat = sosfilt(sos, rng.normal(0, 1, th.size)) * np.exp(-th / 0.015)
        y[j: j + th.size] += (hat / np.abs(hat).max() * 0.4 * hat_gain)[: max(0, n - j)]
    return y.astype(np.float32), times


def splice(ya: np.ndarray, yb: np.ndarray, grid_b: tuple[float, float], fade: float, a0: float = 30.0,
           b0: float = 30.0, before: float = 40.0, after: float = 30.0) -> tuple[np.ndarray, float, np.ndarray]:
    """``before`` s of A from a0, then B from b0; the change c = ``before`` (a crossfade of ``fade`` s centred
    on it, equal power). Returns (audio, c, B's grid in the spliced time)."""
    sr = RATES.sample_rate
    c, h = int(before * sr), int(fade * sr / 2)
    out = np.zeros(c + int(after * sr))
    out[: c - h] = ya[int(a0 * sr): int(a0 * sr) + c - h]
    out[c + h:] = yb[int(b0 * sr) + h: int(b0 * sr) + h + out.size - c - h]
    if h:
        w = np.linspace(0.0, 1.0, 2 * h)
        out[c - h: c + h] = (ya[int(a0 * sr) + c - h: int(a0 * sr) + c + h] * np.cos(w * np.pi / 2)
                             + yb[int(b0 * sr) - h: int(b0 * sr) + h] * np.sin(w * np.pi / 2))
    bpm, first = grid_b
    g = first + np.arange(4000) * 60.0 / bpm - b0 + before
    return out.astype(np.float32), before, g[(g >= 0) & (g < out.size / sr)]


def hop_cost(mel: np.ndarray, hops: int, baseline=None) -> dict[str, float]:  # noqa: ANN001
    """Per-hop beat tracking cost (ms): the tracker (and the baseline's) against librosa per node, same hops."""
    fps = RATES.mel_fps
    hops = min(hops, mel.shape[0] // fps - 5)
    wins = MelWindows(RATES)
    trackers = {"tracker": MusicTracker(RATES)}
    if baseline is not None:
        with use_tracker(baseline):
            trackers["baseline"] = MusicTracker(RATES)
    times: dict[str, list[float]] = {k: [] for k in [*trackers, "librosa"]}
    for t in range(hops):
        wins.extend(mel[t * fps:(t + 1) * fps])
        for k, music in trackers.items():
            t0 = time.perf_counter()
            music.cue(wins, max(0, t - 3))  # latency 0: everything heard feeds the tracker
            times[k].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        heard = wins.mel
        period = beat_period_frames(heard, RATES)
        tail = heard[-9 * fps:]
        if tail.shape[0] >= 2 * fps:
            music_beats(onset_strength(tail, RATES), RATES, bpm=60.0 * fps / period)
        times["librosa"].append(time.perf_counter() - t0)
    med = {k: float(np.median(v)) * 1e3 for k, v in times.items()}
    out = {"tracker_ms_p50": round(med["tracker"], 4),
           "tracker_ms_max": round(float(np.max(times["tracker"])) * 1e3, 3),
           "librosa_per_node_ms_p50": round(med["librosa"], 3),
           "librosa_over_tracker": round(med["librosa"] / med["tracker"], 1), "hops": hops}
    if baseline is not None:
        out["baseline_ms_p50"] = round(med["baseline"], 4)
        out["tracker_over_baseline"] = round(med["tracker"] / med["baseline"], 2)
    return out


def pop_check(world: np.ndarray, c: float, fps: int) -> dict[str, float]:
    """Largest per-frame joint displacement (m) over [c - 2, c + 6] s against the rest of the dance."""
    step = np.linalg.norm(np.diff(world.astype(np.float64), axis=0), axis=2).max(axis=1)
    t = (np.arange(step.size) + 1) / fps
    near = (t >= c - 2) & (t < c + 6)
    return {"max_step_m_near_change": round(float(step[near].max()), 4),
            "max_step_m_elsewhere": round(float(step[~near].max()), 4),
            "p99_step_m_elsewhere": round(float(np.percentile(step[~near], 99)), 4)}


def shared_songs(which: str, dwm: bool) -> list[Path]:
    songs = sorted(p for p in MUSIC.iterdir() if p.suffix in (".ogg", ".mp3"))
    if which == "charted":
        songs = [p for p in songs if p.name in GRIDS]
    if dwm:
        songs += sorted(DWM.glob("*/audio.ogg"))
    return songs


def song_name(p: Path) -> str:
    return p.parent.name if p.name == "audio.ogg" else p.name


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--songs", choices=["all", "charted"], default="all")
    ap.add_argument("--dwm", action="store_true", help="the Dance with Melody songs too (reference: librosa)")
    ap.add_argument("--latencies", nargs="*", type=float, default=[0.0, FULL_LATENCY_S])
    ap.add_argument("--k", type=int, default=16)
    ap.add_argument("--lead-s", type=float, default=0.3,
                    help="the engine takes each node this long before it is due (the server's lead_s, 0.3 s)")
    ap.add_argument("--library", default=None)
    ap.add_argument("--models", default=None)
    ap.add_argument("--baseline", default=None, help="git revision whose beattrack.py is the 'before'")
    ap.add_argument("--no-change", action="store_true", help="skip the song-change rows")
    ap.add_argument("--no-trap", action="store_true", help="skip the trap rows")
    ap.add_argument("--cost-hops", type=int, default=120, help="hops timed for the cost line (0: none)")
    ap.add_argument("--dance-seconds", type=float, default=0.0, help="also dance S s per tempo target (0: no)")
    ap.add_argument("--dance-k", type=int, default=64)
    args = ap.parse_args(argv)
    import librosa

    loaded = load_all(args.library, args.models)
    rates = loaded.library.rates
    sr = rates.sample_rate
    logmel = LogMel(rates)
    baseline = load_baseline(args.baseline) if args.baseline else None
    variants = [("after", None)] + ([("before", baseline)] if baseline is not None else [])

    def stream(audio: np.ndarray, lat: float, mod) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
        with use_tracker(mod):
            world, nodes = dance_live(loaded.engine(EngineConfig(k=args.k)), audio, lat, rates, lead_s=args.lead_s)
        return world, streamed_beats(nodes)

    mels = {}
    for path in shared_songs(args.songs, args.dwm):
        name = song_name(path)
        audio = load_audio(path, sr)
        dur = audio.shape[0] / sr
        mel = logmel.offline(audio)
        mels[name] = mel
        _, frames = librosa.beat.beat_track(y=audio, sr=sr)
        lib_y = librosa.frames_to_time(frames, sr=sr)
        lib_proj = music_beats(onset_strength(mel, rates), rates)[1]
        if name in GRIDS:
            refs = {"chart": grid(*GRIDS[name], dur)}
            refs["librosa beat_track(y)"], refs["library music_beats"] = lib_y, lib_proj
        else:
            refs = {"librosa beat_track(y)": lib_y, "library music_beats": lib_proj}
        main_ref = next(iter(refs))
        for lbl, ref in list(refs.items())[1:]:
            print(json.dumps({"bench": "beats_reference", "song": name, "reference": lbl, "against": main_ref,
                              **score(ref, refs[main_ref], dur)}), flush=True)
        for lat in args.latencies:
            for variant, mod in variants:
                t0 = time.monotonic()
                _, est = stream(audio, lat, mod)
                row = {"bench": "beats", "song": name, "tracker": variant, "latency_s": lat, "reference": main_ref,
                       **score(est, refs[main_ref], dur)}
                if main_ref != "library music_beats":
                    row["f_vs_library_music_beats"] = score(est, lib_proj, dur)["f"]
                row["seconds"] = round(time.monotonic() - t0, 1)
                print(json.dumps(row), flush=True)
    if not args.no_trap:
        for bpm in (100.0, 120.0, 128.0):
            y, times = trap(40.0, bpm)
            for variant, mod in variants:
                _, est = stream(y, 0.0, mod)
                print(json.dumps({"bench": "beats_trap", "bpm": bpm, "tracker": variant, "latency_s": 0.0,
                                  **score(est, times, 40.0)}), flush=True)
    if not args.no_change:
        names = list(GRIDS)
        songs = {n: load_audio(MUSIC / n, sr) for n in names}
        for a, b in ((names[0], names[1]), (names[1], names[0])):
            for fade in (0.0, 4.0):
                y, c, g = splice(songs[a], songs[b], GRIDS[b], fade)
                for variant, mod in variants:
                    world, est = stream(y, 0.0, mod)
                    sel, gs = est[(est >= c + 4) & (est < c + 24)], g[(g >= c + 4) & (g < c + 24)]
                    print(json.dumps({"bench": "beats_song_change", "from": a, "to": b, "crossfade_s": fade,
                                      "tracker": variant, "latency_s": 0.0, "f_new_grid_c+4_c+24": round(
                                          f_measure(sel, gs), 3),
                                      **pop_check(world, c, rates.motion_fps), "k": args.k}), flush=True)
    if args.dance_seconds > 0:
        for name, (bpm, first) in GRIDS.items():
            n = int(args.dance_seconds * rates.mel_fps)
            mel = logmel.offline(load_audio(MUSIC / name, sr))[:n]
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
                                  "f_vs_grid": score(mb, grid(bpm, first, dur), dur)["f"]}), flush=True)
    if args.cost_hops > 0:
        mel = mels.get("Ace_of_Beat_-_B-Happy.ogg")
        if mel is None:
            mel = logmel.offline(load_audio(MUSIC / "Ace_of_Beat_-_B-Happy.ogg", sr))
        print(json.dumps({"bench": "beats_hop_cost", "song": "Ace_of_Beat_-_B-Happy.ogg",
                          **hop_cost(mel, args.cost_hops, baseline)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
