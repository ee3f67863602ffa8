"""Choose the listener HMM's costs by leave-one-out: the classifier's frames replayed through the HMM on a grid.

    .venv/bin/python bench/calibrate_listener.py                     # the 3x3x3 grid the shipped costs came from
    .venv/bin/python bench/calibrate_listener.py --weights 0.3 --on 1 --off 5 --report   # one point, and the
                                                                     # reported mixes (--offset 2) beside it

The classifier's log-probabilities do not depend on the HMM, so they are computed once per piece (each by a
listener refitted without it, as in bench_listen.py: the songs of `--part songs --all` and every 4th mix,
``--offset``, with the half of the speech the listener did not train on; cached in ~/.cache/choreograph, about
30 minutes to build on 2 cores with hidden-layer heads) and replayed through ``Listener.filter`` and ``span``
with the stream's timing (a node is decided once audio up to t + latency - lead has arrived, as in
``LiveDancer``; the features come from the offline log-mel, so the figures differ a little from bench_listen's,
which runs the stream itself and is what reports).

For every grid point (evidence_weight x music_on_cost x music_off_cost, and any other ListenConfig field given
with ``--set FIELD=V1,V2``): the pieces idle in at most 10 % of 4-s windows after their first 8 s, at latency 0
and at full latency, and on the calibration mixes the starts, the stops and what danced between the songs. A
point is admissible when every calibration mix stops dancing within 2 s and no second dances between the songs
after the stop's 2 s (the speech; in the mixes with a room, the room and the speech that starts after it, where a
danced second is a false start), at both latencies. Each piece's costs are chosen without it: the admissible
point with the most other pieces within 10 %, then the fewest seconds of starts and stops on the calibration
mixes (a second idled in the first song's last 4, a stop before the music's end, counts as one), then the least
idle share over the other pieces. One JSON line per grid point, then the choice for every piece.
"""

from __future__ import annotations

import argparse
import collections
import functools
import hashlib
import itertools
import json
import math
import multiprocessing
import sys
from typing import Any, NamedTuple

import numpy as np
from bench_listen import LEAD_S, SR, bank_for, idle_window_share, load_sources, loo_model, make_mix, node_timing
from common import REPO, emit, logger

sys.path.insert(0, str(REPO))

from engine.choreography.live import nodes_due, nodes_in  # noqa: E402
from engine.config import FULL_LATENCY_S, RATES  # noqa: E402
from engine.music.listen_features import FEATURE_NAMES, ListenFeatureConfig  # noqa: E402
from engine.music.listener import ListenConfig, Listener  # noqa: E402
from engine.training.listen import ListenTrainConfig, features_of  # noqa: E402

log = logger("calibrate_listener")
LATENCIES = (0.0, FULL_LATENCY_S)


def _cached(name: str, key: object, build: Any) -> dict[str, np.ndarray]:
    """``build()``'s arrays, kept in ~/.cache/choreograph under a hash of ``key``."""
    from stream.storage.fileio import cache_dir

    path = cache_dir() / f"listen-calibration-{name}-{hashlib.sha256(repr(key).encode()).hexdigest()[:16]}.npz"
    if not path.is_file():
        arrays = build()
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **arrays)
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def log_probas(offset: int | None, song_seconds: float) -> dict[str, Any]:
    """{"songs": {name: (n, 3)}, "mixes": {key: ((n, 3), bounds, names)}}, every piece judged leave-one-out: the
    songs (none when ``offset`` is given) or every 4th mix from song ``offset``, with and without the room."""
    cfg = ListenTrainConfig()
    music, speech = load_sources()
    half = speech.shape[0] // 2
    halves = [speech[:half], speech[half:]]
    names = sorted(music)
    banks: list[Any] = []

    def bank() -> tuple[Any, Any]:
        if not banks:
            banks.extend([bank_for(music, {}, cfg), bank_for({}, {"half0": halves[0], "half1": halves[1]}, cfg)])
        return banks[0], banks[1]

    def songs() -> dict[str, np.ndarray]:
        out = {}
        for i, s in enumerate(names):
            out[s] = loo_model(bank(), [s], i % 2, cfg).log_proba(features_of(music[s][: int(song_seconds * SR)]))
            log(f"song {i + 1}/{len(names)} {s}")
        return out

    def mixes() -> dict[str, np.ndarray]:
        out = {}
        for i, s in enumerate(names[offset::4]):  # the mixes of bench_listen --part mixes --every 4 --offset
            t = names[(names.index(s) + 7) % len(names)]
            model = loo_model(bank(), [s, t], 1 - i % 2, cfg)  # one fit for both mixes (the fit is deterministic)
            for room in (True, False):
                mix = make_mix(music[s], music[t], halves[i % 2], i, room=room)
                k = f"{s}|{t}|{int(room)}"
                out[k] = model.log_proba(features_of(mix.audio))
                out[k + "/bounds"] = mix.bounds
                out[k + "/names"] = np.array(mix.names)
            log(f"mix {i + 1} {s} + {t}")
        return out

    key = (cfg, ListenFeatureConfig(), FEATURE_NAMES, names, song_seconds)  # what the cached arrays depend on
    if offset is None:
        return {"songs": _cached("songs", key, songs), "mixes": {}}
    z = _cached(f"mixes{offset}", (key, offset), mixes)
    return {"songs": {}, "mixes": {k: (z[k], z[k + "/bounds"], [str(n) for n in z[k + "/names"]])
                                   for k in z if "/" not in k}}


def decide(lp: np.ndarray, cfg: ListenConfig, latency_s: float, seconds: float) -> np.ndarray:
    """(nodes,) bool: whether each second dances, its decision taken when the stream takes it (a hop of 1 s at a
    time, on LiveDancer's schedule, engine.choreography.live.nodes_due; the rest at the end)."""
    lis = Listener(None, RATES, cfg)  # type: ignore[arg-type]  # replayed frames need no model
    per_s = int(round(lis.fps))
    n_nodes = nodes_in(seconds, RATES)
    flags: list[bool] = []
    fed = 0
    for a in [*range(1, int(math.floor(seconds)) + 1), None]:
        upto = lp.shape[0] if a is None else min(per_s * a, lp.shape[0])
        lis.filter(lp[fed: upto])
        fed = upto
        due = n_nodes if a is None else min(nodes_due(float(a), latency_s, LEAD_S, RATES), n_nodes)
        while len(flags) < due:
            t = len(flags)
            flags.append(lis.span(float(t), float(t + 1)).is_music)
    return np.array(flags)


class MixTiming(NamedTuple):
    """One mix's replay: bench_listen's node_timing, a stop or start that never came as 30 s."""

    stop: float  # seconds to the first idle node after the first song ends
    start: float  # seconds to the first dancing node after song T starts
    speech: float  # share of the speech's nodes danced after its first 2 s
    between: int  # nodes danced from 2 s after the first song ends until T starts
    early: int = 0  # idle nodes among the first song's last 4: a stop before the music's end


def mix_timing(dancing: np.ndarray, bounds: np.ndarray, names: list[str]) -> MixTiming:
    t = node_timing(dancing, bounds, names)
    return MixTiming(30.0 if t["stop_after_s"] is None else t["stop_after_s"],
                     30.0 if t["start_after_s"] is None else t["start_after_s"], t["dancing_in_speech"],
                     t["danced_between"], t["idle_before_stop"])


def evaluate(point: dict[str, float], data: dict[str, Any]) -> dict[str, Any]:
    cfg = ListenConfig(**point)
    row: dict[str, Any] = {"point": point, "shares": {}, "mixes": {}}
    for lat in LATENCIES:
        row["shares"][lat] = {s: idle_window_share(~decide(lp, cfg, lat, lp.shape[0] / 10.0))
                              for s, lp in data["songs"].items()}
        row["mixes"][lat] = [mix_timing(decide(lp, cfg, lat, float(b[-1, 1])), b, n)
                             for lp, b, n in data["mixes"].values()]
    return row


def summary(row: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for lat in LATENCIES:
        m = row["mixes"][lat]
        target = 2.0 if lat == 0 else 1.0
        songs = {"songs_within_010": sum(v <= 0.10 for v in row["shares"][lat].values())} if row["shares"][lat] else {}
        out[f"latency_{lat:g}"] = {
            **songs, "mixes": len(m), "stops_within_2s": sum(x.stop <= 2.0 for x in m),
            "starts_within_target": sum(x.start <= target for x in m), "stop_max_s": max(x.stop for x in m),
            "start_max_s": max(x.start for x in m), "speech_danced_max": round(max(x.speech for x in m), 3),
            "mixes_danced_between": sum(x.between > 0 for x in m), "danced_between_s": sum(x.between for x in m),
            "mixes_idle_before_stop": sum(x.early > 0 for x in m), "idle_before_stop_s": sum(x.early for x in m)}
    return out


def choose(table: list[dict[str, Any]], leave: str | None) -> int:
    """The index of the point chosen without piece ``leave`` (see the module's docstring)."""
    best: tuple[Any, ...] | None = None
    pick = -1
    for i, row in enumerate(table):
        if any(x.stop > 2.0 or x.speech > 0.0 or x.between > 0 for lat in LATENCIES for x in row["mixes"][lat]):
            continue
        ok = sum(v <= 0.10 for lat in LATENCIES for s, v in row["shares"][lat].items() if s != leave)
        # a second idled before the music's end counts as a second of a late stop would
        secs = sum(x.stop + x.start + x.early for lat in LATENCIES for x in row["mixes"][lat])
        idle = sum(v for lat in LATENCIES for s, v in row["shares"][lat].items() if s != leave)
        key = (ok, -secs, -idle)
        if best is None or key > best:
            best, pick = key, i
    if pick < 0:
        raise SystemExit("no grid point stops every calibration mix within 2 s without dancing between the songs")
    return pick


def floats(s: str) -> list[float]:
    return [float(v) for v in s.split(",")]


def field_values(s: str) -> tuple[str, list[float]]:
    """``FIELD=V1,V2`` -> (FIELD, [V1, V2]) for a numeric field of ListenConfig."""
    import dataclasses

    name, _, vals = s.partition("=")
    if name not in {f.name for f in dataclasses.fields(ListenConfig)} or not vals:
        raise argparse.ArgumentTypeError(f"{s!r}: expected FIELD=V1,V2 with FIELD a field of ListenConfig")
    return name, floats(vals)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", type=floats, default=[0.2, 0.3, 0.5], help="evidence_weight values (comma list)")
    p.add_argument("--on", type=floats, default=[0.5, 1.0, 1.5], help="music_on_cost values")
    p.add_argument("--off", type=floats, default=[4.0, 5.0, 6.0], help="music_off_cost values")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=V1,V2", type=field_values,
                   help="another ListenConfig field on the grid, with its values (repeatable; e.g. bridge_s=2,3,4)")
    p.add_argument("--offset", type=int, default=0, help="the calibration mixes: every 4th from this song (default "
                   "0; bench_listen reports on --offset 2)")
    p.add_argument("--report", action="store_true", help="also replay the reported mixes (--offset 2) per point")
    p.add_argument("--song-seconds", type=float, default=120.0)
    p.add_argument("--jobs", type=int, default=2, help="grid points replayed at once (processes; default 2)")
    args = p.parse_args()
    data = {"songs": log_probas(None, args.song_seconds)["songs"],
            "mixes": log_probas(args.offset, args.song_seconds)["mixes"]}
    rep = log_probas(2, args.song_seconds) if args.report else None
    axes = {"evidence_weight": args.weights, "music_on_cost": args.on, "music_off_cost": args.off, **dict(args.set)}
    points = [dict(zip(axes, vals, strict=True)) for vals in itertools.product(*axes.values())]
    table = []
    with multiprocessing.get_context("fork").Pool(args.jobs) as pool:  # the replays share the arrays by fork
        rows = pool.imap(functools.partial(evaluate, data=data), points)
        reps = pool.imap(functools.partial(evaluate, data={"songs": {}, "mixes": rep["mixes"]}), points) if rep \
            else itertools.repeat(None)
        for pt, row, rrow in zip(points, rows, reps, strict=False):  # reps may be an endless repeat
            table.append(row)
            extra = {"reported_mixes": summary(rrow)} if rrow is not None else {}
            emit(bench="calibrate_listener", part="point", **pt, **summary(row), **extra)
    chosen = {s: choose(table, s) for s in data["songs"]}
    g = choose(table, None)
    counts = collections.Counter(json.dumps(table[i]["point"], sort_keys=True) for i in chosen.values())
    emit(bench="calibrate_listener", part="choice", chosen=table[g]["point"], leave_one_out_choices=dict(counts))
    for lat in LATENCIES:
        shares = {s: table[i]["shares"][lat][s] for s, i in chosen.items()}
        emit(bench="calibrate_listener", part="leave_one_out", latency=lat, songs=len(shares),
             within_010=sum(v <= 0.10 for v in shares.values()),
             over=sorted(((round(v, 3), s) for s, v in shares.items() if v > 0.10), reverse=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
