"""The style follows the music: the genres and families `auto` dances per song, and S_d against pose statistics.

    .venv/bin/python bench/bench_styles.py                          # every song, then the descriptors
    .venv/bin/python bench/bench_styles.py --part songs --every 2   # every 2nd song
    .venv/bin/python bench/bench_styles.py --part songs --songs DANCE_W_7 Vibe_Ace
    .venv/bin/python bench/bench_styles.py --part descriptors
    .venv/bin/python bench/bench_styles.py --part songs --songs DANCE --style ballroom  # the genre within the family
    .venv/bin/python bench/bench_styles.py --part songs --keep-own  # own performances kept in: the leak, to compare

One JSON line per measurement on stdout (progress on stderr). Issue 21's measurements:

- songs: every shared Dance with Melody song (``../shared/data/dance-with-melody/*/audio.ogg``, waltz, rumba,
  cha-cha, tango; the default library holds their performances) and every shared song without dance
  (``../shared/data/music/*``), danced offline under ``--style auto`` on `choreograph dance`'s engine path
  (``engine.choreography.session.dance_audio``, a LiveDancer at full latency; ``mode="dance"`` so the listener's
  idle does not interfere, no listener and no bone rig: neither changes which clips are chosen). Leave one
  performance out: the song's own performance is taken out of the clip index the choreographer selects from
  (``engine.choreography.holdout.without_performances``: its clips, its music windows) and out of the ``auto``
  family decision's references (``EngineConfig.style_ref_exclude``, and the reference is re-calibrated without
  it). **The learned models (S_m, S_d, B_m, T_*) are not retrained per song** (24 minutes a run on this
  machine): 34 of the 40 Dance with Melody songs were in their training. Per song: the share of dance nodes per
  genre and per family, the own-genre share (Dance with Melody), the solo (street family) share (songs without
  dance), the share of the most used performance (issue 21 item 4) and the medians of the family score's three
  terms over the hops (``auto_distance``, ``auto_tempo``, ``auto_meter``: what sends a song where). Summary
  lines: the median own-genre share per ballroom genre and the solo share of each song without dance against the
  issue's targets
  (waltz >= 0.7, rumba / cha-cha / tango >= 0.5, solo >= 0.8 each), the confusion table (mean genre shares
  per true genre) and the most used performance's share.
- descriptors: genre precision@k of the AIST++ clips in the default library, retrieving same-genre clips of
  *other* performances, for (a) S_d as stored in the clip index (the middle 4 s of each clip) and (b) a pose-
  statistics descriptor of the same 4 s (per joint: mean and std of each root-relative coordinate, mean and std
  of the speed; z-scored per dimension over the AIST++ clips), Euclidean nearest neighbours, macro over the 10
  genres. Three protocols: ``held_out``: queries are the clips of the AIST++ performances S_d never trained on
  (split.json), candidates every other performance's clips; ``held_out_vs_train``: the same queries, candidates
  the training performances' clips only (as ``choreograph eval models`` in MODEL_CARD.md); ``all_loo``: every
  AIST++ clip a query, its own performance left out (S_d's genre term trained on most of these: flatters S_d).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from common import REPO, emit, logger  # bench/common.py (bench/ is the script's folder)

sys.path.insert(0, str(REPO))

from engine.choreography.holdout import without_performances  # noqa: E402
from engine.choreography.live import LiveDancer  # noqa: E402
from engine.choreography.session import dance_audio  # noqa: E402
from engine.choreography.styles import FAMILIES, AutoFamily, knn_distance, octave_deviation  # noqa: E402
from engine.config import FULL_LATENCY_S, RATES, EngineConfig  # noqa: E402

log = logger("bench_styles")
DATA = REPO.parent / "shared" / "data"
SR = RATES.sample_rate
LEAD_S = 0.3  # the server's default lead (stream.net.config.DEFAULT_LEAD_S)
TARGETS = {"waltz": 0.7, "rumba": 0.5, "cha-cha": 0.5, "tango": 0.5}
SOLO_TARGET = 0.8
TOP_PERF_TARGET = 0.5
AUDIO = (".ogg", ".mp3", ".wav", ".flac")


def song_list() -> list[tuple[str, Path, bool]]:
    """(name, audio file, has its own performance in the library) of every shared song, Dance with Melody first."""
    out = [(d.name, d / "audio.ogg", True) for d in sorted((DATA / "dance-with-melody").iterdir())
           if (d / "audio.ogg").is_file()]
    out += [(f.stem, f, False) for f in sorted((DATA / "music").iterdir()) if f.suffix.lower() in AUDIO]
    return out


def shares(items: list[Any]) -> dict[str, float]:
    """Share of each value, largest first."""
    n = max(len(items), 1)
    return {str(k): round(v / n, 3) for k, v in Counter(items).most_common()}


def dance_song(loaded: Any, name: str, audio: np.ndarray, own: bool, k: int, seed: int, leave_out: bool = True,
               style: str = "auto", heads: Any = None, cfg_extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """One song under ``style`` (auto) with its own performance left out of the index and the auto references
    (``leave_out`` False: kept in, for comparison)."""
    left_out = (name,) if leave_out and own and name in loaded.index.names else ()
    index = without_performances(loaded.index, left_out)
    from engine.choreography.choreographer import Choreographer

    cfg = EngineConfig(k=k, seed=seed, style=style, mode="dance", style_ref_exclude=left_out, **(cfg_extra or {}))
    chor = Choreographer(index, loaded.models, cfg, loaded.library.rates, heads=heads)
    heard = record_auto(chor.auto)
    res = dance_audio(LiveDancer(chor, FULL_LATENCY_S, RATES, lead_s=LEAD_S, keep_nodes=True), audio)
    clips = [n.clip for n in res.nodes if n.mode == "dance" and n.clip >= 0]
    genres = [index.genre[c] for c in clips]
    fams = [index.family[c] for c in clips]
    perfs = [index.names[int(index.clip_perf[c])] for c in clips]
    top = Counter(perfs).most_common(1)
    row: dict[str, Any] = {"song": name, "kind": "dance-with-melody" if own else "no-dance",
                           "seconds": round(audio.shape[0] / SR, 1), "dance_nodes": len(clips),
                           "left_out": list(left_out), "genre_shares": shares(genres), "family_shares": shares(fams),
                           "solo_share": round(float(np.mean([f == "street" for f in fams])) if fams else 0.0, 3),
                           "top_performance": top[0][0] if top else None,
                           "top_performance_share": round(top[0][1] / len(clips), 3) if top else 0.0,
                           "performances_used": len(set(perfs)), **auto_terms(chor.auto, heard)}
    if own:
        g = loaded.library.genres[loaded.library.names.index(name)] if name in loaded.library.names else None
        row["genre"] = g
        row["own_genre_share"] = round(float(np.mean([x == g for x in genres])) if genres else 0.0, 3)
    return row


def record_auto(auto: AutoFamily) -> list[tuple[np.ndarray, float, float]]:
    """Record every (s_m, music bpm, triple) the family decision scores (its ``score`` wrapped, nothing changed)."""
    seen: list[tuple[np.ndarray, float, float]] = []
    score = auto.score

    def recorded(s_m: np.ndarray, music_bpm: float = 0.0, triple: float = 0.0, feats: Any = None) -> float:
        seen.append((np.array(s_m, np.float64), float(music_bpm), float(triple)))
        return score(s_m, music_bpm, triple, feats)

    auto.score = recorded  # type: ignore[method-assign]
    return seen


def auto_terms(auto: AutoFamily, seen: list[tuple[np.ndarray, float, float]]) -> dict[str, Any]:
    """The medians over the scored hops of the family score's three terms (docs/styles.md "How auto decides"):
    distance log(d / d*), tempo w * octave deviation, meter -w * triple; and the share of hops scored street (> 0)."""
    if not seen or auto.ref.shape[0] == 0 or not np.isfinite(auto.threshold) or auto.heads is not None:
        return {}
    dist, tempo, meter = [], [], []
    for s_m, bpm, triple in seen:
        d, idx = knn_distance(s_m[None], auto.ref, auto.cfg.k)
        dist.append(float(np.log(max(float(d[0]), 1e-9) / auto.threshold)))
        known = auto.ref_tempo[idx[0]] > 0
        dev = octave_deviation(bpm, auto.ref_tempo[idx[0]])
        tempo.append(auto.cfg.tempo_weight * float(dev[known].min()) if bpm > 0 and known.any() else 0.0)
        meter.append(-auto.cfg.meter_weight * triple)
    total = np.array(dist) + np.array(tempo) + np.array(meter)
    return {"auto_distance": round(float(np.median(dist)), 3), "auto_tempo": round(float(np.median(tempo)), 3),
            "auto_meter": round(float(np.median(meter)), 3), "auto_score": round(float(np.median(total)), 3),
            "auto_street_hops": round(float(np.mean(total > 0)), 3), "auto_threshold": round(auto.threshold, 4)}


def part_songs(args: argparse.Namespace, loaded: Any) -> list[dict[str, Any]]:
    from stream.storage.audio_io import load_audio

    songs = song_list()
    if args.songs:
        songs = [s for s in songs if any(w.lower() in s[0].lower() for w in args.songs)]
    songs = songs[:: args.every]
    heads = style_heads(args, loaded, [s[0] for s in songs])
    rows = []
    for i, (name, path, own) in enumerate(songs):
        t0 = time.process_time()
        audio = load_audio(path, SR)
        if args.max_seconds:
            audio = audio[: int(args.max_seconds * SR)]
        row = dance_song(loaded, name, audio, own, args.k, args.seed, not args.keep_own, args.style, heads.get(name),
                         {"max_per_performance": args.cap, "lambda_repeat": args.repeat,
                          "max_recent_share": args.max_share})
        row["cpu_s"] = round(time.process_time() - t0, 1)
        emit(bench="styles", part="song", k=args.k, style=args.style, leave_one_out=not args.keep_own, heads=args.heads,
             cap=args.cap, repeat=args.repeat, max_share=args.max_share, **row)
        rows.append(row)
        log(f"song {i + 1}/{len(songs)} {name}: {row['cpu_s']} s CPU")
    summarize(rows, args.k, not args.keep_own, args.style)
    return rows


def style_heads(args: argparse.Namespace, loaded: Any, names: list[str]) -> dict[str, Any]:
    """The style heads each song is danced with: ``loo`` fit on every other shared song (its inputs computed as
    `choreograph train-style` does), ``shipped`` the model folder's (fit on every song: the leak), ``none``."""
    if args.heads == "none":
        return {}
    if args.heads == "shipped" or args.keep_own:
        return dict.fromkeys(names, loaded.heads)
    from engine.training.style_heads import leave_one_out
    from stream.cli.train_style import DEFAULT_BALLROOM, DEFAULT_STREET, collect

    t0 = time.monotonic()
    ballroom = [str(REPO / p) for p in DEFAULT_BALLROOM]
    street = [str(REPO / p) for p in DEFAULT_STREET]
    songs = collect(ballroom, street, loaded.models)
    out = leave_one_out(songs, [n for n in names if n in songs], loaded.models)
    log(f"style heads fit without each of {len(out)} songs in {time.monotonic() - t0:.0f} s")
    return out


def summarize(rows: list[dict[str, Any]], k: int, loo: bool = True, style: str = "auto") -> None:
    dwm = [r for r in rows if r["kind"] == "dance-with-melody"]
    per: dict[str, list[dict[str, Any]]] = {}
    for r in dwm:
        per.setdefault(str(r["genre"]), []).append(r)
    genres = [*FAMILIES["ballroom"], *FAMILIES["street"]]
    for g in [g for g in FAMILIES["ballroom"] if g in per]:
        own = [r["own_genre_share"] for r in per[g]]
        med = float(np.median(own))
        confusion = {h: round(float(np.mean([r["genre_shares"].get(h, 0.0) for r in per[g]])), 3) for h in genres}
        emit(bench="styles", part="genre_summary", k=k, style=style, leave_one_out=loo, genre=g, songs=len(own),
             own_genre_median=round(med, 3), own_genre_min=min(own), target=TARGETS[g], meets=med >= TARGETS[g],
             street_share_mean=round(float(np.mean([r["solo_share"] for r in per[g]])), 3),
             confusion={h: v for h, v in confusion.items() if v > 0})
    nod = [r for r in rows if r["kind"] == "no-dance"]
    if nod:
        emit(bench="styles", part="solo_summary", k=k, style=style, leave_one_out=loo, songs=len(nod),
             target=SOLO_TARGET,
             meets=sum(r["solo_share"] >= SOLO_TARGET for r in nod),
             solo_share={r["song"]: r["solo_share"] for r in nod},
             solo_median=round(float(np.median([r["solo_share"] for r in nod])), 3))
    if rows:
        tops = [r["top_performance_share"] for r in rows]
        emit(bench="styles", part="performance_summary", k=k, style=style, leave_one_out=loo, songs=len(rows),
             target=TOP_PERF_TARGET,
             top_share_median=round(float(np.median(tops)), 3), top_share_max=max(tops),
             within_target=sum(t <= TOP_PERF_TARGET for t in tops),
             no_dance_top={r["song"]: r["top_performance_share"] for r in nod})


# ------------------------------------------------------------------ descriptors: S_d against pose statistics
def pose_statistics(joints: np.ndarray, fps: int) -> np.ndarray:
    """(N, J*8) per joint: mean and std of the root-relative x, y, z, mean and std of the speed (m/s), of
    windows (N, T, J, 3)."""
    j = np.asarray(joints, np.float64)
    speed = np.linalg.norm(np.diff(j, axis=1), axis=-1) * fps  # (N, T-1, J)
    n = j.shape[0]
    return np.concatenate([j.mean(axis=1).reshape(n, -1), j.std(axis=1).reshape(n, -1),
                           speed.mean(axis=1), speed.std(axis=1)], axis=1)


def genre_precision(x: np.ndarray, genre: np.ndarray, perf: np.ndarray, queries: np.ndarray, k: int,
                    candidates: np.ndarray | None = None) -> dict[str, float]:
    """Per genre (and macro) the mean share of same-genre clips among each query's k nearest clips (Euclidean)
    of other performances (among ``candidates``, a (N,) bool mask; None: all)."""
    hits: dict[str, list[float]] = {}
    x = np.asarray(x, np.float64)
    sq = (x * x).sum(axis=1)
    for a in range(0, queries.size, 512):
        q = queries[a: a + 512]
        d = sq[q, None] + sq[None] - 2.0 * x[q] @ x.T
        d[perf[q, None] == perf[None]] = np.inf
        if candidates is not None:
            d[:, ~candidates] = np.inf
        nn = np.argpartition(d, k - 1, axis=1)[:, :k]
        for qi, row in zip(q, nn, strict=True):
            hits.setdefault(str(genre[qi]), []).append(float(np.mean(genre[row] == genre[qi])))
    out = {g: round(float(np.mean(v)), 3) for g, v in sorted(hits.items())}
    out["macro"] = round(float(np.mean(list(out.values()))), 3) if out else 0.0
    return out


def part_descriptors(args: argparse.Namespace, loaded: Any) -> None:
    ix, lib = loaded.index, loaded.library
    fam = np.array([f == "street" for f in ix.family])
    cs = np.flatnonzero(fam)
    genre = np.array([ix.genre[c] for c in cs])
    perf = ix.clip_perf[cs]
    w = lib.rates.window_frames
    q0 = w // 2
    pose = pose_statistics(ix.joints_at(cs[:, None], np.arange(q0, q0 + w)[None]), lib.rates.motion_fps)
    pose = (pose - pose.mean(axis=0)) / np.maximum(pose.std(axis=0), 1e-9)
    desc = {"S_d": ix.style[cs], "pose_statistics": pose}
    split = json.loads((Path(loaded.models_path) / "split.json").read_text()) \
        if (Path(loaded.models_path) / "split.json").is_file() else {}
    held = set(split.get("held_out", []))
    held_q = np.flatnonzero(np.isin([ix.names[p] for p in perf], list(held)))
    base = {str(g): round(float(np.mean(genre == g)), 3) for g in sorted(set(genre))}
    train = ~np.isin(np.arange(cs.size), held_q)
    for proto, queries, cand in (("held_out", held_q, None), ("held_out_vs_train", held_q, train),
                                 ("all_loo", np.arange(cs.size), None)):
        if queries.size == 0:
            continue
        for name, x in desc.items():
            p = genre_precision(x, genre, perf, queries, args.top_k, cand)
            emit(bench="styles", part="descriptor", protocol=proto, descriptor=name, k=args.top_k,
                 queries=int(queries.size), clips=int(cs.size), performances=int(np.unique(perf).size),
                 macro=p.pop("macro"), per_genre=p)
    emit(bench="styles", part="descriptor", protocol="base_rate", descriptor="chance", k=args.top_k,
         macro=round(float(np.mean(list(base.values()))), 3), per_genre=base)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--part", choices=("songs", "descriptors", "all"), default="all")
    p.add_argument("--songs", nargs="*", default=[], help="only songs whose name contains one of these")
    p.add_argument("--every", type=int, default=1, help="every N-th song (default 1: all)")
    p.add_argument("--k", type=int, default=64, help="the engine's K, clips per second (default 64)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-seconds", type=float, default=0.0, help="dance only the first seconds of each song")
    p.add_argument("--style", default="auto",
                   help="the style setting (default auto; ballroom isolates the genre choice within the family)")
    p.add_argument("--keep-own", action="store_true",
                   help="keep each song's own performance in the index and the references (the leak, for comparison)")
    p.add_argument("--top-k", type=int, default=32, help="neighbours for the descriptors' genre precision")
    p.add_argument("--heads", choices=("loo", "shipped", "none"), default="loo",
                   help="style heads: fit without each song (default), the shipped ones, or none (S_m distance)")
    p.add_argument("--cap", type=float, default=EngineConfig.max_per_performance,
                   help="max_per_performance: share of the K candidates one performance may take (1: no cap)")
    p.add_argument("--repeat", type=float, default=EngineConfig.lambda_repeat,
                   help="lambda_repeat: node cost per unit of a performance's recent share (0: off)")
    p.add_argument("--max-share", type=float, default=EngineConfig.max_recent_share,
                   help="max_recent_share: a performance above this recent share rests (1: off)")
    args = p.parse_args()
    from stream.storage.loader import load_all

    loaded = load_all(with_listener=False)
    if args.part in ("descriptors", "all"):
        part_descriptors(args, loaded)
    if args.part in ("songs", "all"):
        part_songs(args, loaded)
    return 0


if __name__ == "__main__":
    sys.exit(main())
