"""Streamed music beats per shared song, against the charts or stated references, with their off-beat share;
the synthetic trap and trance; a DJ's song change (cut, 4-s crossfade); the tracker's cost per hop (JSON lines).

    .venv/bin/python bench/bench_beats.py --baseline 1e9504b            # every shared song, before and after
    .venv/bin/python bench/bench_beats.py --dwm --baseline 1e9504b REV  # and the 37 Dance with Melody songs
    .venv/bin/python bench/bench_beats.py --songs charted --no-change   # the two charted songs only

The beats are the stream's own: ``engine.choreography.session.dance_live`` (the server's hops -> LiveDancer -> the
engine, no sockets; the node for second t taken ``--lead-s`` before it is due, as the server does), each
node's ``music_beats`` (what sets a pose's ``music_beat`` flag) put at their music time, at latency 0 and full.
``--baseline REV [REV ...]`` runs the same streams again with the beat tracker (``engine/music/beattrack.py``
and, where the revision has it, ``engine/music/beatcore.py``) as it was at each git revision, loaded beside the
current one and put in MusicTracker's place: before and after in one run. Every row is printed as it is done.

References. The charted songs (../shared/data/README.md): B-Happy 134 BPM from 0.000 s, The Second Comeback
116.052 BPM from 8.283 s, beat i at first + i * 60 / bpm. Every other song has no ground truth; each row gives:

- ``f``: against librosa's offline tracker over the whole file (``librosa.beat.beat_track(y=...)``, defaults),
  whose known limit is its phase (F 0.28 on B-Happy, most of its beats on the off-beat; 0.997 on The Second
  Comeback) and, as a dynamic programme, local jumps to the off-beat and back;
- ``f_vs_straight_grid``: against the constant-tempo grid that most of librosa's beats lie on (``straight_grid``;
  its row in ``beats_reference`` gives its tempo and the share of librosa's beats on it): librosa's majority phase
  without its local jumps, meaningful for music at a fixed tempo (sequenced electronic music), not for a band
  that drifts;
- ``f_vs_<first baseline>``: agreement with the 'before' tracker, in the same run;
- ``f_vs_library_music_beats``: the library's own beats (librosa on the project's onset envelope).

So on those songs a low F or a high off-beat share can be the reference's error as well as the tracker's: a change
that disagrees with all of them is flagged, one that disagrees with librosa alone is read with the others.

Score: beats from 70 ms before the reference's first beat to the end are matched one to one with reference beats
within 70 ms; F = 2PR / (P + R), the best of the reference's level and half of it (either phase), so an off-beat
counts as wrong. ``off_share``: the share of beats nearer the half-beat than the beat (phase in (0.25, 0.75) of
the reference's beat interval that holds them).

Trap: kick on the beat, a louder hi-hat on the off-beat (tests/engine/music/test_beatphase.py's ``trap``), 40 s
at 100, 120, 128 BPM, through dance_live at latency 0. Trance (the test's ``trance``): the kick with its click on
the beat, a sustained saw bass (up to twice the kick) and the hi-hat on the off-beat. Song change: 40 s of one
charted song (from 30 s in) then the other (from 30 s in), cut or crossfaded over 4 s centred on the change c,
both directions; F at latency 0 on the new song's grid over [c + 4, c + 24]; and the pop check: the largest
per-frame joint displacement of the dance (m, 20 fps) over [c - 2, c + 6] against its largest and its 99th
percentile elsewhere.

Cost (the first line): one hop of beat tracking (60 frames fed and one window's cue, latency 0) over the same
hops of B-Happy, the median for the tracker now, each baseline's and librosa's per-node estimate, with ratios.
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

from engine.choreography.live import LiveDancer  # noqa: E402
from engine.choreography.session import dance_audio, dance_live  # noqa: E402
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
SHORT = {"librosa beat_track(y)": "librosa", "librosa straight grid": "straight_grid",
         "library music_beats": "library_music_beats"}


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
    """engine/music/beattrack.py as it was at git revision ``rev`` (with its engine/music/beatcore.py, where that
    revision has one), as module engine.music.beattrack_<rev>: loaded beside the current one."""
    import importlib.util
    import re
    import subprocess
    import tempfile

    def show(path: str) -> str | None:
        r = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:{path}"], capture_output=True, text=True)
        return r.stdout if r.returncode == 0 else None

    tag = re.sub(r"\W", "_", rev)
    folder = Path(tempfile.mkdtemp(prefix=f"beattrack_{tag}_"))

    def load(name: str, src: str):  # noqa: ANN202
        path = folder / f"{name}_{tag}.py"
        path.write_text(src)
        spec = importlib.util.spec_from_file_location(f"engine.music.{name}_{tag}", path)
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod
        spec.loader.exec_module(mod)
        return mod

    src = show("engine/music/beattrack.py")
    if src is None:
        raise SystemExit(f"no engine/music/beattrack.py at {rev}")
    core = show("engine/music/beatcore.py")
    if core is not None:
        load("beatcore", core)
        src = src.replace("from .beatcore import", f"from .beatcore_{tag} import")
    return load("beattrack", src)


def straight_grid(beats: np.ndarray, duration: float, tol: float = TOL) -> tuple[np.ndarray, float, float]:
    """The constant-tempo grid most of ``beats`` fall on: the tempo within 2 % of the median interval's (0.005
    BPM steps) and the phase (1/96 beat) with the most beats within ``tol``, refined by least squares on those.
    Returns (grid s, bpm, share of the beats on it). A second reference for music at a fixed tempo: it keeps
    librosa's phase where most of its beats are, but not its local jumps to the off-beat and back."""
    b = np.sort(np.asarray(beats, np.float64))
    if b.size < 8:
        return b, float("nan"), float("nan")
    bpm0 = 60.0 / float(np.median(np.diff(b)))
    cand = (np.arange(96) + 0.5) / 96
    best = (-1, bpm0, 0.0)
    for bpm in np.arange(bpm0 * 0.98, bpm0 * 1.02, 0.005):
        period = 60.0 / bpm
        ph = (b / period) % 1.0
        d = np.abs((ph[None, :] - cand[:, None] + 0.5) % 1.0 - 0.5) * period
        cnt = (d <= tol).sum(axis=1)
        k = int(np.argmax(cnt))
        if cnt[k] > best[0]:
            best = (int(cnt[k]), float(bpm), float(cand[k]))
    period = 60.0 / best[1]
    a = best[2] * period
    on = np.ones(b.size, bool)
    for _ in range(5):
        idx = np.round((b - a) / period)
        on = np.abs(b - a - idx * period) <= tol
        period, a = np.polyfit(idx[on], b[on], 1)
    a %= period
    g = a + period * np.arange(int(duration / period) + 2)
    return g[(g >= b[0] - period / 2) & (g < duration)], 60.0 / float(period), float(on.mean())


class use_tracker:  # noqa: N801 (a context manager)
    """Put a tracker module's BeatTracker / BeatTrackConfig in MusicTracker's place (None: the current one)."""

    def __init__(self, mod) -> None:  # noqa: ANN001
        self.mod = mod

    def __enter__(self) -> None:
        import engine.music.streaming as st

        self.saved = (st.BeatTracker, st.BeatTrackConfig)
        if self.mod is not None:
            st.BeatTracker, st.BeatTrackConfig = self.mod.BeatTracker, self.mod.BeatTrackConfig  # type: ignore[misc]

    def __exit__(self, *exc: object) -> None:
        import engine.music.streaming as st

        st.BeatTracker, st.BeatTrackConfig = self.saved  # type: ignore[misc]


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


def trance(seconds: float, bpm: float, bass_gain: float = 2.0, note: float = 0.4, hat_gain: float = 2.0,
           seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The test's trance: a kick (150 -> 50 Hz with a 1-4 kHz click) on every beat; on every off-beat a sustained saw
    bass (55 Hz, low-passed at 250 Hz, ``note`` beats long, ``bass_gain`` x the kick) and a hi-hat. Returns (audio
    float32, beat times s)."""
    from scipy.signal import butter, sosfilt

    sr = RATES.sample_rate
    rng = np.random.default_rng(seed)
    n = int(seconds * sr)
    y = rng.normal(0, 0.003, n)
    tk = np.arange(int(0.25 * sr)) / sr
    kick = np.sin(2 * np.pi * np.cumsum(50 + 100 * np.exp(-tk / 0.03)) / sr) * np.exp(-tk / 0.12)
    click = sosfilt(butter(2, [1000, 4000], "bandpass", fs=sr, output="sos"), rng.normal(0, 1, tk.size))
    kick = kick + 0.3 * click * np.exp(-tk / 0.004) / np.abs(click * np.exp(-tk / 0.004)).max()
    hp = butter(4, 4000, "highpass", fs=sr, output="sos")
    beat = 60.0 / bpm
    tb = np.arange(int(note * beat * sr)) / sr
    env = np.minimum(1, tb / 0.005) * np.minimum(1, (tb[-1] - tb) / 0.01)
    bass = sosfilt(butter(4, 250, "lowpass", fs=sr, output="sos"), (2 * ((55.0 * tb) % 1.0) - 1) * env)
    bass /= np.abs(bass).max()
    th = np.arange(int(0.06 * sr)) / sr
    times = np.arange(0.5, seconds - 0.3, beat)
    for t in times:
        i = int(t * sr)
        y[i: i + kick.size] += (0.4 * kick)[: n - i]
        j = int((t + beat / 2) * sr)
        hat = sosfilt(hp, rng.normal(0, 1, th.size)) * np.exp(-th / 0.015)
        y[j: j + th.size] += (hat / np.abs(hat).max() * 0.4 * hat_gain)[: max(0, n - j)]
        y[j: j + bass.size] += (0.4 * bass_gain * bass)[: max(0, n - j)]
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


def hop_cost(mel: np.ndarray, hops: int, baselines: list | None = None) -> dict[str, float]:
    """Per-hop beat tracking cost (ms): the tracker (and each baseline's, (label, module)) against librosa per node,
    the same hops, interleaved."""
    fps = RATES.mel_fps
    hops = min(hops, mel.shape[0] // fps - 5)
    wins = MelWindows(RATES)
    trackers = {"tracker": MusicTracker(RATES)}
    for label, mod in baselines or []:
        with use_tracker(mod):
            trackers[label] = MusicTracker(RATES)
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
    for label, _ in baselines or []:
        out[f"{label}_ms_p50"] = round(med[label], 4)
        out[f"tracker_over_{label}"] = round(med["tracker"] / med[label], 2)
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
    ap.add_argument("--baseline", nargs="*", default=[],
                    help="git revisions whose beat tracker runs beside the current one (the first: the 'before')")
    ap.add_argument("--match", default=None, help="only the songs whose file or folder name holds this")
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
    baselines = [(rev, load_baseline(rev)) for rev in args.baseline]
    variants = [*baselines, ("after", None)]
    if args.cost_hops > 0:
        mel = logmel.offline(load_audio(MUSIC / "Ace_of_Beat_-_B-Happy.ogg", sr))
        print(json.dumps({"bench": "beats_hop_cost", "song": "Ace_of_Beat_-_B-Happy.ogg",
                          **hop_cost(mel, args.cost_hops, baselines)}), flush=True)

    def stream(audio: np.ndarray, lat: float, mod) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
        with use_tracker(mod):
            chor = loaded.choreographer(EngineConfig(k=args.k))
            world, nodes = dance_live(LiveDancer(chor, lat, rates, lead_s=args.lead_s),
                                      audio)
        return world, streamed_beats(nodes)

    for path in shared_songs(args.songs, args.dwm):
        name = song_name(path)
        if args.match and args.match not in name:
            continue
        audio = load_audio(path, sr)
        dur = audio.shape[0] / sr
        mel = logmel.offline(audio)
        _, frames = librosa.beat.beat_track(y=audio, sr=sr)
        lib_y = librosa.frames_to_time(frames, sr=sr)
        lib_proj = music_beats(onset_strength(mel, rates), rates)[1]
        straight, bpm, share = straight_grid(lib_y, dur)
        refs = {"chart": grid(*GRIDS[name], dur)} if name in GRIDS else {}
        refs.update({"librosa beat_track(y)": lib_y, "librosa straight grid": straight,
                     "library music_beats": lib_proj})
        main_ref = next(iter(refs))
        for lbl, ref in list(refs.items())[1:]:
            extra = {"grid_bpm": round(bpm, 3), "librosa_share_on_it": round(share, 3)} if "straight" in lbl else {}
            print(json.dumps({"bench": "beats_reference", "song": name, "reference": lbl, "against": main_ref,
                              **score(ref, refs[main_ref], dur), **extra}), flush=True)
        for lat in args.latencies:
            beats: dict[str, np.ndarray] = {}
            for variant, mod in variants:
                t0 = time.monotonic()
                _, est = stream(audio, lat, mod)
                beats[variant] = est
                row = {"bench": "beats", "song": name, "tracker": variant, "latency_s": lat, "reference": main_ref,
                       **score(est, refs[main_ref], dur)}
                for lbl, ref in list(refs.items())[1:]:
                    row["f_vs_" + SHORT[lbl]] = score(est, ref, dur)["f"]
                if baselines and variant != baselines[0][0]:  # agreement with the 'before' tracker
                    row[f"f_vs_{baselines[0][0]}"] = score(est, beats[baselines[0][0]], dur)["f"]
                row["seconds"] = round(time.monotonic() - t0, 1)
                print(json.dumps(row), flush=True)
    if not args.no_trap:
        for bpm in (100.0, 120.0, 128.0):
            y, times = trap(40.0, bpm)
            for variant, mod in variants:
                _, est = stream(y, 0.0, mod)
                print(json.dumps({"bench": "beats_trap", "bpm": bpm, "tracker": variant, "latency_s": 0.0,
                                  **score(est, times, 40.0)}), flush=True)
        for bpm, gain, note in ((120.0, 2.0, 0.4), (138.0, 2.0, 0.4), (120.0, 1.0, 0.4), (128.0, 2.0, 0.25)):
            y, times = trance(40.0, bpm, gain, note)
            for variant, mod in variants:
                _, est = stream(y, 0.0, mod)
                print(json.dumps({"bench": "beats_trance", "bpm": bpm, "bass_gain": gain, "bass_note_beats": note,
                                  "tracker": variant, "latency_s": 0.0, **score(est, times, 40.0)}), flush=True)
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
            audio = load_audio(MUSIC / name, sr)[: n * rates.mel_hop]
            dur = audio.shape[0] / sr
            period = 60.0 / bpm
            for target in ("tm", "fused", "tracker"):
                chor = loaded.choreographer(EngineConfig(k=args.dance_k, tempo_target=target))
                res = dance_audio(LiveDancer(chor, FULL_LATENCY_S, rates, keep_nodes=True), audio)
                mb = res.motion_beats_s()
                mb = mb[mb >= first]
                g = grid(bpm, first, dur + period)
                d = np.abs(mb[:, None] - g[None, :]).min(axis=1) if mb.size else np.zeros(0)
                rms = float(np.sqrt(np.mean(d**2))) if d.size else float("nan")
                print(json.dumps({"bench": "beats_dance", "song": name, "tempo_target": target, "seconds": dur,
                                  "k": args.dance_k, "motion_beats": int(mb.size),
                                  "rms_over_random_phase": round(rms / (period / np.sqrt(12.0)), 3),
                                  "f_vs_grid": score(mb, grid(bpm, first, dur), dur)["f"]}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
