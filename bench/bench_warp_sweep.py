"""Sweep of the warper's strengths: beat alignment against speed fidelity, on real music and the default library.

For each setting (step weights, rate-change penalty, time-map fit) and song, the engine dances the
song (K candidates per second, as `choreograph dance`) and this prints one JSON line. The warper's
target is either the engine's own (``engine``: the beat tracker's bumps fused with T_m's density, as
`choreograph dance`) or bumps at librosa's beats of the song (``beats``: an ideal tracker, the beats
the alignment is then measured against, so it shows what the warper itself can do):

- candidates (every warped candidate of every second, what the warper itself does): share of
  frames played at <= 0.55x and >= 1.9x source speed, mean |log rate|, mean rate, total variation
  of log rate per second and rate jumps (|change| > 0.1 between frames) per second, and how well
  the warped clip's motion beats (ClipIndex beats) land on the query density's peaks: RMS distance
  in frames, and its ratio to the same clip unwarped (its middle 4 s, about random phase);
- dance (the chosen nodes, what is seen): the same rate shares over the played time map, mean
  root-relative joint speed and its coefficient of variation relative to the `no-retempo` variant
  (which also chooses other clips) and relative to the chosen clips' own speed at the source frames
  played (the warper's share alone), and the speed-minimum motion beats of the output against
  librosa's beats (where librosa found beats): RMS distance over the RMS at random phase (the
  beats shifted uniformly over one beat period), and over `no-retempo`'s.

A last line per setting and target averages the songs (song "mean"). Baselines (the paper's kernel,
`no-retempo`) run in the same process. The default grid on --songs all (the six held-out pairs and
the eight shared songs, 60 s each, K=512, both targets) takes about 40 minutes on the shared 2-core
machine; --quick about 2.

    python bench/bench_warp_sweep.py [--quick] [--k 512] [--seconds 60] [--songs NAME ... | all]
        [--targets engine beats] [--only NAME ...] [--extra PEN,SMOOTH,STEADY[,TAPER[,PEAK]] ...] [--default]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import librosa
import numpy as np

import engine.choreography.choreographer as choreographer_mod
from engine.choreography.choreographer import EngineConfig, Node
from engine.choreography.dance import n_output_frames
from engine.choreography.dtw import density_peaks, warp_batch
from engine.models.warper import beat_curve
from engine.music.features import LogMel, motion_beats
from engine.music.streaming import MelWindows, MusicTracker
from stream.storage.audio_io import load_audio
from stream.storage.loader import Loaded, load_all

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SONGS = {
    "DANCE_C_6": DATA / "dance-with-melody" / "DANCE_C_6" / "audio.ogg",  # held out (cha-cha)
    "DANCE_W_11": DATA / "dance-with-melody" / "DANCE_W_11" / "audio.ogg",  # held out (waltz)
    "Vibe_Ace": DATA / "music" / "Kevin_MacLeod_-_Vibe_Ace.hq.ogg",
    "B-Happy": DATA / "music" / "Ace_of_Beat_-_B-Happy.ogg",
}
MORE_SONGS = {  # --songs all: every held-out pair of the models' split and every shared song
    **{p: DATA / "dance-with-melody" / p / "audio.ogg" for p in ("DANCE_R_8", "DANCE_W_22", "DANCE_W_7", "DANCE_W_8")},
    "Second_Comeback": DATA / "music" / "Juan_Linietsky_-_The_Second_Comeback.ogg",
    "Its_Simple": DATA / "music" / "Unwritten_Stories_-_Its_Simple.mp3",
    "Electronic_Happy": DATA / "music" / "MadDirtMonkey_-_Electronic_Happy_Song.mp3",
    "Cat_Caffe": DATA / "music" / "TAD_-_Cat_Caffe.mp3",
    "Mad_Bossa": DATA / "music" / "Spring_-_Mad_Bossa.ogg",
    "Sugar_Plum": DATA / "music" / "Kevin_MacLeod_-_P_I_Tchaikovsky_Dance_of_the_Sugar_Plum_Fairy.hq.ogg",
}
ALL_SONGS = {**SONGS, **MORE_SONGS}
QUICK_SONGS = ("DANCE_W_11", "Vibe_Ace")


@dataclass(frozen=True)
class Setting:
    name: str
    equal_frames: bool
    step_penalty: float
    smooth: float
    steady: float = 0.0
    taper: float = 0.0
    peak_weight: float = 1.0

    def config(self, base: EngineConfig) -> EngineConfig:
        return replace(base, warp_equal_frames=self.equal_frames, warp_step_penalty=self.step_penalty,
                       warp_smooth=self.smooth, warp_steady=self.steady, warp_taper=self.taper,
                       warp_peak_weight=self.peak_weight)


GRID = [  # the paper's kernel, then each change on its own, then the fitted time map around the default
    Setting("paper", False, 0.0, 0.0),
    Setting("equal", True, 0.0, 0.0),
    Setting("equal+pen0.2", True, 0.2, 0.0),
    Setting("equal+pen0.2+smooth300", True, 0.2, 300.0),
    Setting("equal+pen0.2+smooth300+steady10+taper10", True, 0.2, 300.0, 10.0, 10.0),
    Setting("equal+pen0.2+smooth1000+steady10+taper10", True, 0.2, 1000.0, 10.0, 10.0),
    Setting("equal+pen0.2+smooth3000+steady0+taper10", True, 0.2, 3000.0, 0.0, 10.0),
    Setting("equal+pen0.2+smooth3000+steady3+taper10", True, 0.2, 3000.0, 3.0, 10.0),  # the engine's default
    Setting("equal+pen0.3+smooth3000+steady3+taper10", True, 0.3, 3000.0, 3.0, 10.0),
    Setting("equal+pen0.2+smooth3000+steady3+taper10+peaks10", True, 0.2, 3000.0, 3.0, 10.0, 10.0),
]


def emit(**kw: object) -> None:
    print(json.dumps(kw), flush=True)


def rate_stats(pos: np.ndarray, fps: int, joins: np.ndarray | None = None) -> dict[str, float]:
    """pos (R, F) played source frames per row -> shares of slow / fast frames and rate smoothness.

    joins (R, F - 1) bool, optional: which consecutive frames belong to one continuous map."""
    rate = np.diff(pos, axis=1)
    ok = np.ones_like(rate, bool) if joins is None else joins
    r = rate[ok]
    lr = np.log(np.clip(rate, 1e-3, None))
    dl = np.abs(np.diff(lr, axis=1))
    dr = np.abs(np.diff(rate, axis=1))
    both = ok[:, 1:] & ok[:, :-1]
    seconds = both.sum() / fps
    return {
        "slow_share": round(float((r <= 0.55).mean()), 4),
        "fast_share": round(float((r >= 1.9).mean()), 4),
        "mean_abs_log_rate": round(float(np.abs(np.log(np.clip(r, 1e-3, None))).mean()), 4),
        "mean_rate": round(float(r.mean()), 4),
        "log_rate_tv_per_s": round(float(dl[both].sum() / seconds), 3),
        "rate_jumps_per_s": round(float((dr[both] > 0.1).sum() / seconds), 3),
        "log_rate_std": round(float(np.mean([lr[i][ok[i]].std() for i in range(lr.shape[0]) if ok[i].any()])), 4),
    }


def warped_beats(pos: np.ndarray, beat_frames: np.ndarray) -> np.ndarray:
    """Output frames (fractional) at which the time map pos (F,) plays the source beat frames."""
    inside = beat_frames[(beat_frames >= pos[0]) & (beat_frames <= pos[-1])]
    return np.interp(inside, pos, np.arange(pos.shape[0], dtype=np.float64))


def nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from each of a to the nearest of b (sorted)."""
    i = np.searchsorted(b, a)
    lo = b[np.clip(i - 1, 0, b.shape[0] - 1)]
    hi = b[np.clip(i, 0, b.shape[0] - 1)]
    return np.minimum(np.abs(a - lo), np.abs(a - hi))


class Recorder:
    """Wraps the choreographer's warper call to keep every query and warped map of a run."""

    def __init__(self) -> None:
        self.calls: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (query, clips' densities, pos)

    def __call__(self, query: np.ndarray, sources: np.ndarray, cfg: EngineConfig) -> Any:
        out = warp_batch(query, sources, cfg)
        self.calls.append((np.asarray(query, np.float64), np.asarray(sources), out[3]))
        return out


def candidate_metrics(loaded: Loaded, rec: Recorder, clips_per_call: list[np.ndarray]) -> dict[str, float]:
    ix = loaded.index
    fps = loaded.library.rates.motion_fps
    pos = np.concatenate([c[2] for c in rec.calls])
    out = {f"cand_{k}": v for k, v in rate_stats(pos, fps).items()}
    d_w, d_u = [], []
    for (q, _, p), clips in zip(rec.calls, clips_per_call, strict=True):
        peaks = density_peaks(q).astype(np.float64)
        if peaks.size == 0:
            continue
        mid = p.shape[1] // 2 + np.arange(p.shape[1], dtype=np.float64)
        for k, c in enumerate(clips):
            beats = np.flatnonzero(np.diff(ix.beat_cum[c])).astype(np.float64)
            d_w.append(nearest(warped_beats(p[k], beats), peaks))
            d_u.append(nearest(warped_beats(mid, beats), peaks))
    w, u = np.concatenate(d_w), np.concatenate(d_u)
    out["cand_peak_rms_frames"] = round(float(np.sqrt((w ** 2).mean())), 3)
    out["cand_peak_rms_unwarped"] = round(float(np.sqrt((u ** 2).mean())), 3)
    out["cand_peak_ratio"] = round(float(np.sqrt((w ** 2).mean() / (u ** 2).mean())), 4)
    return out


def dance_metrics(loaded: Loaded, nodes: list[Any], world: np.ndarray, music_beats: np.ndarray,
                  rng: np.random.Generator) -> dict[str, Any]:
    fps = loaded.library.rates.motion_fps
    sp = np.stack([nd.source_pos for nd in nodes])  # (T, 20)
    # played map over the whole dance: a node continues the previous one when it is the next node of
    # the same warped candidate
    flat = sp.reshape(-1)
    joins = np.ones(flat.shape[0] - 1, bool)
    for i in range(1, len(nodes)):
        joins[i * fps - 1] = nodes[i].continues(nodes[i - 1])
    out = {f"dance_{k}": v for k, v in rate_stats(flat[None], fps, joins[None]).items()}
    local = np.concatenate([nd.local for nd in nodes])[: world.shape[0]]
    speed = np.linalg.norm(np.diff(local, axis=0), axis=-1).mean(-1) * fps  # (T-1,) m/s mean over joints
    out["speed_mean"] = float(speed.mean())
    out["speed_cv"] = float(speed.std() / max(speed.mean(), 1e-9))
    # the same chosen material played at its own speed: the clip's speed at the source frames played
    ix = loaded.index
    own = np.linalg.norm(np.diff(ix.frames, axis=0), axis=-1).mean(-1) * fps  # (N-1,): frame f to f + 1
    last = ix.clip_len - 2  # the last step inside a clip
    src = np.concatenate([own[ix.clip_first[nd.clip] + np.clip(np.floor(nd.source_pos).astype(int), 0, last)]
                          for nd in nodes])[: speed.shape[0]]
    out["speed_vs_source"] = round(float(speed.mean() / max(src.mean(), 1e-9)), 4)
    out["cv_vs_source"] = round(float(out["speed_cv"] / max(src.std() / max(src.mean(), 1e-9), 1e-9)), 4)
    mb = motion_beats(world, fps, loaded.library.beat_config) / fps
    period = float(np.median(np.diff(music_beats)))
    # only where the music has beats (librosa leaves quiet or beat-less stretches out)
    mb = mb[(mb >= music_beats[0] - period / 2) & (mb <= music_beats[-1] + period / 2)]
    d = nearest(mb, music_beats)
    shifts = rng.uniform(0, period, 64)
    rand = np.concatenate([nearest(mb + s, music_beats) for s in shifts])
    out["beat_rms_s"] = float(np.sqrt((d ** 2).mean()))
    out["beat_rms_over_random"] = round(float(np.sqrt((d ** 2).mean() / (rand ** 2).mean())), 4)
    return out


def beat_target(beats_s: np.ndarray, t: int, rates: Any) -> np.ndarray:
    """(80,) bump curve (T_m's convention) of the music beats in window t: what an ideal tracker gives."""
    f = (beats_s - t * rates.hop_seconds) * rates.motion_fps
    return beat_curve(f[(f > -10) & (f < rates.window_frames + 10)], rates.window_frames)


def run(loaded: Loaded, cfg: EngineConfig, mel: np.ndarray, seconds: float,
        beats_target: np.ndarray | None = None) -> tuple[Recorder, list[np.ndarray], list[Node], np.ndarray]:
    """Dance as the full-latency stream does (the beat tracker's cue and T_m's density as the target), or with the
    bump curve of the beats ``beats_target`` (s) as the warper's target. Returns the recorded warper
    calls, the clips of every segment, the nodes and the world."""
    r = loaded.library.rates
    chor = loaded.choreographer(cfg)
    rec = Recorder()
    clips: list[np.ndarray] = []
    orig_insert = chor._insert

    def insert(*a: Any, **kw: Any) -> Any:
        seg = orig_insert(*a, **kw)
        clips.append(seg.clips.copy())
        return seg

    chor._insert = insert  # type: ignore[method-assign]
    wins = MelWindows(r)
    wins.extend(mel)
    wins.close()
    n_frames = n_output_frames(seconds, r.motion_fps)
    tracker = MusicTracker(r)
    choreographer_mod.warp_batch = rec  # type: ignore[assignment]
    try:
        nodes = [chor.step(wins.window(t), tracker.cue(wins, t) if beats_target is None
                           else beat_target(beats_target, t, r))
                 for t in range(-(-n_frames // r.motion_fps))]
    finally:
        choreographer_mod.warp_batch = warp_batch
    return rec, clips, nodes, np.concatenate([nd.world for nd in nodes])[:n_frames]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--library")
    p.add_argument("--models")
    p.add_argument("--k", type=int, default=512)
    p.add_argument("--seconds", type=float, default=60.0, help="dance the first this many seconds of each song")
    p.add_argument("--quick", action="store_true", help=f"two songs ({', '.join(QUICK_SONGS)}), 30 s, K=128")
    p.add_argument("--only", nargs="*", help="setting names to run (default: the whole grid)")
    p.add_argument("--extra", nargs="*", default=[], metavar="PEN,SMOOTH,STEADY[,TAPER[,PEAK]]",
                   help="more settings (equal frames, these strengths)")
    p.add_argument("--default", action="store_true", help="also the engine's default warp settings")
    p.add_argument("--songs", nargs="*", choices=[*ALL_SONGS, "all"],
                   help=f"songs (default: {', '.join(SONGS)}; all: also {', '.join(MORE_SONGS)})")
    p.add_argument("--targets", nargs="*", choices=["engine", "beats"], default=["engine", "beats"],
                   help="the warper's target: the engine's own (fused tracker and T_m), or bumps at librosa's "
                        "beats (an ideal tracker)")
    args = p.parse_args()
    if args.quick:
        args.seconds, args.k = min(args.seconds, 30.0), min(args.k, 128)
    songs = args.songs or (list(QUICK_SONGS) if args.quick else list(SONGS))
    if "all" in songs:
        songs = list(ALL_SONGS)
    grid = [s for s in GRID if args.only is None or s.name in args.only]
    for e in args.extra:
        v = [float(x) for x in e.split(",")] + [0.0, 1.0][len(e.split(",")) - 3:]
        name = f"equal+pen{v[0]:g}+smooth{v[1]:g}+steady{v[2]:g}+taper{v[3]:g}"
        name += f"+peaks{v[4]:g}" if v[4] != 1 else ""
        grid.append(Setting(name, True, *v))
    if args.default:
        c = EngineConfig()
        grid.append(Setting("default", c.warp_equal_frames, c.warp_step_penalty, c.warp_smooth, c.warp_steady,
                            c.warp_taper, c.warp_peak_weight))
    loaded = load_all(args.library, args.models)
    r = loaded.library.rates
    base = EngineConfig(k=args.k)
    music: dict[str, tuple[np.ndarray, float, np.ndarray]] = {}
    for name in songs:
        audio = load_audio(ALL_SONGS[name], r.sample_rate)
        seconds = min(args.seconds, audio.shape[0] / r.sample_rate)
        _, beats = librosa.beat.beat_track(y=audio, sr=r.sample_rate, units="time")
        audio = audio[: int(seconds * r.sample_rate)]
        beats = np.asarray(beats, np.float64)
        music[name] = (LogMel(r).offline(audio), seconds, beats[beats < seconds])
    unwarped: dict[str, dict[str, Any]] = {}
    for name, (mel, seconds, beats) in music.items():
        _, _, nodes, world = run(loaded, replace(base, variant="no-retempo"), mel, seconds)
        unwarped[name] = dance_metrics(loaded, nodes, world, beats, np.random.default_rng(0))
        emit(bench="warp_sweep", setting="no-retempo", song=name, k=args.k, seconds=seconds, **unwarped[name])
    for target in args.targets:
        for s in grid:
            rows = []
            for name, (mel, seconds, beats) in music.items():
                rec, clips, nodes, world = run(loaded, s.config(base), mel, seconds,
                                               beats if target == "beats" else None)
                row = candidate_metrics(loaded, rec, clips)
                row.update(dance_metrics(loaded, nodes, world, beats, np.random.default_rng(0)))
                u = unwarped[name]
                row["speed_ratio"] = round(row["speed_mean"] / u["speed_mean"], 4)
                row["speed_cv_ratio"] = round(row["speed_cv"] / u["speed_cv"], 4)
                row["beat_rms_over_unwarped"] = round(row["beat_rms_s"] / u["beat_rms_s"], 4)
                rows.append(row)
                emit(bench="warp_sweep", setting=s.name, target=target, song=name, k=args.k, seconds=seconds, **row)
            mean = {k: round(float(np.mean([rw[k] for rw in rows])), 4) for k in rows[0]}
            emit(bench="warp_sweep", setting=s.name, target=target, song="mean", k=args.k,
                 equal_frames=s.equal_frames, step_penalty=s.step_penalty, smooth=s.smooth, steady=s.steady,
                 taper=s.taper, peak_weight=s.peak_weight, **mean)

if __name__ == "__main__":
    main()
