"""Dance to the music, and only to the music: the listener and the idle on mixes of songs, speech and a quiet room.

    .venv/bin/python bench/bench_listen.py                      # every 3rd song's mix, offline and live, and costs
    .venv/bin/python bench/bench_listen.py --part songs --all   # the idle share of every shared song
    .venv/bin/python bench/bench_listen.py --part mixes --all --k 512

One JSON line per measurement on stdout (progress on stderr). Everything is leave-one-out: the listener used
on a piece never heard it in training (``engine.training.listen``: the bank of labelled feature frames is
built once from the shared music, the Dance with Melody songs and the shared speech, cached, and refitted
without the piece's group for every piece); the speech is split in halves, trained on one and heard in the
mixes from the other.

- mixes: per test song S (and another song T, both left out of the listener's training): S for 30 s, 10 s of
  a quiet room (synthetic noise at -60 dBFS), 20 s of speech over that room, T for 30 s. Danced offline
  (`choreograph dance`'s path at full latency) and live (an in-process server at --latency 0 on a --rate
  clock, its 20-fps frames recorded from a WebSocket). Per mix and latency: mean joint speed (m/s) in the
  music (after its first 2 s), the quiet and the speech (after their first 2 s), their ratio to the music's,
  the first dancing node after each music start (s after it) and the first idle node after the first song
  ends. Summary lines: medians, maxima and the share within the issue's targets (ratio <= 0.25; dancing
  within 2 s at latency 0 and 1 s at full latency; idle within 2 s of the music's end).
  --no-room drops the quiet room: the speech starts the moment S stops, as when a streamer stops the music and
  talks (the stop is then the listener telling speech from the music it follows).
- songs: every shared song alone (its first 2 minutes) through the stream's own decisions at latency 0
  and full latency (the engine at K 8: the listener's decisions do not depend on K): the share of 4-s
  windows after the first 8 s holding an idle node (target <= 0.10).
- cost: the listener's feed of one hop (60 mel frames) against the whole hop of the engine (K 512), with and
  without the listener, medians over the same hops of a song.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import hashlib
import math
import sys
import time
from typing import Any

import numpy as np
from common import REPO, emit, logger  # bench/common.py (bench/ is the script's folder)

sys.path.insert(0, str(REPO))

from engine.choreography.idle import joint_speed  # noqa: E402
from engine.choreography.live import LiveDancer  # noqa: E402
from engine.choreography.session import dance_audio, dance_live  # noqa: E402
from engine.config import FULL_LATENCY_S, RATES, EngineConfig  # noqa: E402
from engine.evaluation.soundscape import Part, at_db, build_mix, quiet_sound  # noqa: E402
from engine.models.listen import ListenerModel  # noqa: E402
from engine.training.listen import FeatureBank, ListenTrainConfig, build_bank, fit_listener  # noqa: E402
from stream.net.config import DEFAULT_LEAD_S  # noqa: E402

log = logger("bench_listen")
DATA = REPO.parent / "shared" / "data"
SR = RATES.sample_rate
FPS = RATES.motion_fps
SUNG = "On_the_run"  # the shared song with sung vocals: always among the songs measured
LEAD_S = DEFAULT_LEAD_S  # the server's default lead


def load_sources() -> tuple[dict[str, np.ndarray], np.ndarray]:
    """({name: audio} of every shared song and Dance with Melody song, the shared speech), mono at the engine rate."""
    from stream.cli.train_listener import audio_files, audio_name
    from stream.storage.audio_io import load_audio

    files = audio_files([str(DATA / "music"), str(DATA / "dance-with-melody")])
    music = {audio_name(f): load_audio(f, SR) for f in files}
    speech = np.concatenate([load_audio(f, SR) for f in sorted((DATA / "speech").glob("*.ogg"))])
    return music, speech


def bank_for(music: dict[str, np.ndarray], speech: dict[str, np.ndarray], cfg: ListenTrainConfig) -> FeatureBank:
    """The labelled feature frames of ``music`` and ``speech``, cached by their content."""
    from engine.music.listen_features import FEATURE_NAMES, ListenFeatureConfig
    from stream.storage.fileio import cache_dir

    h = hashlib.sha256((repr(cfg) + repr(ListenFeatureConfig()) + repr(FEATURE_NAMES)).encode())
    for k in sorted(music) + sorted(speech):
        h.update(k.encode())
    for a in [*[music[k] for k in sorted(music)], *[speech[k] for k in sorted(speech)]]:
        h.update(np.ascontiguousarray(a[::101]).tobytes())
    path = cache_dir() / f"listen-bank-{h.hexdigest()[:16]}.npz"
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            bank = FeatureBank()
            for i, n in enumerate(str(n) for n in z["names"]):
                bank.add(n, z[f"x{i}"], z[f"y{i}"], str(z["groups"][i]).split("\x1f"))
            return bank
    log(f"building the feature bank ({len(music)} pieces of music, {len(speech)} speech) -> {path}")
    bank = build_bank(music, speech, cfg, progress=lambda i, n, name: log(f"  bank {i}/{n} {name}") if i % 20 == 0
                      else None)
    names = list(bank.frames)
    path.parent.mkdir(parents=True, exist_ok=True)  # a fresh machine has no cache folder yet
    arrays = {f"x{i}": bank.frames[n] for i, n in enumerate(names)}
    arrays.update({f"y{i}": bank.labels[n] for i, n in enumerate(names)})
    np.savez(path, names=np.array(names), groups=np.array(["\x1f".join(bank.groups[n]) for n in names]),
             **arrays)  # type: ignore[arg-type]  # (mypy reads **arrays as possibly allow_pickle)
    return bank


def loo_model(banks: tuple[FeatureBank, FeatureBank], leave: list[str], half: int, cfg: ListenTrainConfig
              ) -> ListenerModel:
    """The listener fitted on the music bank without ``leave`` and on half ``half`` (0, 1) of the speech (kept in
    the user cache folder by what it was fitted on: bench_listen and calibrate_listener fit the same ones)."""
    import pickle

    from stream.storage.fileio import cache_dir

    xm, ym = banks[0].arrays(leave)
    other = {g for gs in banks[1].groups.values() for g in gs if g.startswith("speech:") and g != f"speech:half{half}"}
    xs, ys = banks[1].arrays(sorted(other))  # the training half's speech, its babble and the room sounds
    x, y = np.concatenate([xm, xs]), np.concatenate([ym, ys])
    h = hashlib.sha256(repr((cfg, sorted(leave), half, x.shape)).encode() + x[::97].tobytes() + y.tobytes())
    path = cache_dir() / f"listen-loo-{h.hexdigest()[:16]}.pkl"
    if path.is_file():
        with path.open("rb") as f:
            return pickle.load(f)  # noqa: S301 - our own cache file
    model = fit_listener(x, y, cfg, meta={"left_out": leave, "speech_half": half})
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        pickle.dump(model, f)
    return model


def make_mix(s: np.ndarray, t: np.ndarray, speech: np.ndarray, seed: int, room: bool = True) -> Any:
    """S 30 s, a quiet room 10 s (``room`` False: none, the speech right after the music), speech 20 s, T 30 s."""
    rng = np.random.default_rng(seed)
    quiet = quiet_sound("room", 10.0, rng, -60.0)
    talk = at_db(np.resize(speech, 20 * SR), -24.0) + quiet_sound("room", 20.0, rng, -60.0)

    def cut(y: np.ndarray, a: float) -> np.ndarray:
        return y[int(a * SR): int((a + 30) * SR)] if y.shape[0] >= (a + 30) * SR else np.resize(y, 30 * SR)

    parts = [Part(at_db(cut(s, 15.0), -14.0), "music", "S"), Part(quiet, "quiet", "room"),
             Part(talk, "speech", "speech"), Part(at_db(cut(t, 20.0), -16.0), "music", "T")]
    return build_mix(parts if room else [parts[0], *parts[2:]])


def mix_metrics(mix: Any, world: np.ndarray, dancing: np.ndarray) -> dict[str, Any]:
    """Joint speeds per part, their ratio to the music's, and the timing of the dance's starts and stops."""
    sp = joint_speed(world, FPS)
    out: dict[str, Any] = {}
    music = []
    for lab, name, (a, b) in zip(mix.labels, mix.names, mix.bounds, strict=True):
        seg = sp[int((a + 2.0) * FPS): int(b * FPS)]
        out[f"speed_{name}"] = round(float(seg.mean()), 4)
        if lab == "music":
            music.append(seg)
    m = float(np.concatenate(music).mean())
    out["speed_music"] = round(m, 4)
    for name in ("room", "speech"):
        if f"speed_{name}" in out:
            out[f"ratio_{name}"] = round(out[f"speed_{name}"] / m, 3)
    node = dancing[::FPS]  # one flag per node
    out.update(node_timing(node, mix.bounds, list(mix.names)))
    k = np.flatnonzero(node)
    out["first_start_s"] = round(float(k[0]), 2) if k.size else None
    return out


def node_timing(node: np.ndarray, bounds: np.ndarray, names: list[str]) -> dict[str, Any]:
    """From one dancing flag per node of a mix: seconds to the first idle node after the first song ends and to the
    first dancing node after song T starts (None: never), the share of the speech's nodes danced after its
    first 2 s, the nodes danced from 2 s after the first song ends until song T starts (false starts: the
    speech after a quiet room, a room's sounds; the stop's 2 s are the stop's), and the idle nodes among the
    first song's last 4 (``idle_before_stop``: a stop that comes before the music's end, which the stop time,
    counted from the end, does not show)."""
    out: dict[str, Any] = {}
    first_end = float(bounds[0, 1])
    last = int(math.floor(first_end))
    out["idle_before_stop"] = int((~node[max(0, last - 4): last]).sum())
    k = np.flatnonzero(~node[int(math.ceil(first_end)) - 1:])
    out["stop_after_s"] = round(float(k[0] + math.ceil(first_end) - 1 - first_end), 2) if k.size else None
    start = float(bounds[names.index("T"), 0])
    k = np.flatnonzero(node[int(math.ceil(start)):])
    out["start_after_s"] = round(float(k[0] + math.ceil(start) - start), 2) if k.size else None
    a, b = bounds[names.index("speech")]
    out["dancing_in_speech"] = round(float(node[int(a) + 2: int(b)].mean()), 3)
    out["danced_between"] = int(node[int(math.ceil(first_end)) + 2: int(start)].sum())
    return out


def idle_window_share(idle: np.ndarray) -> float:
    """The share of 4-s windows after the first 8 s of a song holding an idle node (``idle``: one flag per node)."""
    wins = [idle[a: a + 4].any() for a in range(8, len(idle) - 3, 4)]
    return float(np.mean(wins)) if wins else 0.0


async def record_live(loaded: Any, audio: np.ndarray, rate: float, k: int) -> tuple[np.ndarray, np.ndarray]:
    """An in-process server at latency 0 replaying ``audio`` on a ``rate`` clock: the 20-fps positions and dancing
    flags one subscriber received."""
    from websockets.asyncio.client import connect

    from engine.wire import Pose, Status, from_wire
    from stream.live.clock import Clock
    from stream.live.sources import ReplaySource
    from stream.net.config import ServerConfig
    from stream.net.server import ChoreoServer

    clock = Clock(rate)
    server = ChoreoServer(loaded, EngineConfig(k=k), ServerConfig(port=0, queue_frames=8192, latency_s=0.0,
                                                                  warm_up=False), clock)
    await server.start()
    pos, dancing = [], []
    try:
        async with connect(server.url("/poses?fps=20"), compression=None, max_size=None) as ws:
            await server.wait_subscribers(1)
            server.play(ReplaySource(audio, clock))
            async for data in ws:
                msg = from_wire(data)
                if isinstance(msg, Status) and msg.state in ("ended", "lost"):
                    break
                if isinstance(msg, Pose):
                    pos.append(np.asarray(msg.positions))
                    dancing.append(msg.dancing)
    finally:
        await server.stop()
    return np.stack(pos), np.array(dancing)


def part_mixes(args: argparse.Namespace, loaded: Any, banks: tuple[FeatureBank, FeatureBank],
               music: dict[str, np.ndarray], halves: list[np.ndarray], cfg: ListenTrainConfig) -> None:
    from stream.net.server import library_rig

    names = sorted(music)
    tests = names if args.all else names[args.offset:: args.every]
    rows: dict[str, list[dict[str, Any]]] = {"offline": [], "live": []}
    for i, s in enumerate(tests):
        t = names[(names.index(s) + 7) % len(names)]
        half = i % 2  # the speech the mix plays is the half the listener did not train on
        model = loo_model(banks, [s, t], 1 - half, cfg)
        mix = make_mix(music[s], music[t], halves[half], i, room=not args.no_room)
        ld = dataclasses.replace(loaded, listener=model)
        chor = ld.choreographer(EngineConfig(k=args.k))
        res = dance_audio(LiveDancer(chor, FULL_LATENCY_S, RATES, rig=library_rig(ld), listener=model, lead_s=LEAD_S,
                                     keep_nodes=True), mix.audio)
        flags = np.repeat([n.mode == "dance" for n in res.nodes], FPS)[: res.world.shape[0]]
        row = {"song": s, "other": t, "latency": "full", "room": not args.no_room, **mix_metrics(mix, res.world, flags)}
        rows["offline"].append(row)
        emit(bench="listen", part="mix", **row)
        if args.live:
            world, dancing = asyncio.run(record_live(ld, mix.audio, args.rate, args.k))
            row = {"song": s, "other": t, "latency": 0.0, "room": not args.no_room, **mix_metrics(mix, world, dancing)}
            rows["live"].append(row)
            emit(bench="listen", part="mix", **row)
        log(f"mix {i + 1}/{len(tests)} {s} + {t}")
    for kind, rs in rows.items():
        if not rs:
            continue
        target = 1.0 if kind == "offline" else 2.0
        starts = [r["start_after_s"] for r in rs]
        stops = [r["stop_after_s"] for r in rs]
        worst = [max(r.get("ratio_room", 0.0), r["ratio_speech"]) for r in rs]
        emit(bench="listen", part="mix_summary", run=kind, mixes=len(rs), room=not args.no_room,
             ratio_room_median=float(np.median([r["ratio_room"] for r in rs])) if not args.no_room else None,
             ratio_room_max=max(r["ratio_room"] for r in rs) if not args.no_room else None,
             ratio_speech_median=float(np.median([r["ratio_speech"] for r in rs])),
             ratio_speech_max=max(r["ratio_speech"] for r in rs),
             ratio_within_025=float(np.mean([w <= 0.25 for w in worst])),
             start_median_s=_median(starts), start_max_s=_max(starts),
             start_within_target=float(np.mean([x is not None and x <= target for x in starts])),
             stop_median_s=_median(stops), stop_max_s=_max(stops),
             stop_within_2s=float(np.mean([x is not None and x <= 2.0 for x in stops])),
             mixes_danced_between=sum(r["danced_between"] > 0 for r in rs),
             danced_between_s=sum(r["danced_between"] for r in rs),
             mixes_idle_before_stop=sum(r["idle_before_stop"] > 0 for r in rs),
             idle_before_stop_s=sum(r["idle_before_stop"] for r in rs), start_target_s=target)


def _median(xs: list[float | None]) -> float | None:
    v = [x for x in xs if x is not None]
    return float(np.median(v)) if v else None


def _max(xs: list[float | None]) -> float | None:
    v = [x for x in xs if x is not None]
    return float(max(v)) if v and len(v) == len(xs) else None


def part_songs(args: argparse.Namespace, loaded: Any, banks: tuple[FeatureBank, FeatureBank],
               music: dict[str, np.ndarray], cfg: ListenTrainConfig) -> None:
    names = sorted(music)
    tests = names if args.all else sorted(set(names[:: args.every]) | {n for n in names if SUNG in n})
    worst = []
    for i, s in enumerate(tests):
        model = loo_model(banks, [s], i % 2, cfg)
        audio = music[s][: int(args.song_seconds * SR)]
        for lat in (0.0, FULL_LATENCY_S):
            chor = loaded.choreographer(EngineConfig(k=8))
            _, nodes = dance_live(LiveDancer(chor, lat, RATES, listener=model, lead_s=LEAD_S), audio)
            idle = np.array([not n.dancing for n in nodes])
            share = idle_window_share(idle)
            heard = {h: round(float(np.mean([n.hearing == h for n in nodes[8:]])), 3) for h in ("music", "speech",
                                                                                                   "quiet")}
            emit(bench="listen", part="song", song=s, latency=lat, idle_window_share=round(share, 3),
                 idle_node_share=round(float(idle[8:].mean()), 3), heard=heard, seconds=len(nodes))
            worst.append((share, s, lat))
        log(f"song {i + 1}/{len(tests)} {s}")
    for lat in (0.0, FULL_LATENCY_S):
        shares = [w for w, _, la in worst if la == lat]
        emit(bench="listen", part="song_summary", latency=lat, songs=len(shares),
             within_010=float(np.mean([x <= 0.10 for x in shares])), median=float(np.median(shares)),
             worst=sorted([(round(w, 3), s) for w, s, la in worst if la == lat], reverse=True)[:5])


def part_cost(args: argparse.Namespace, loaded: Any, music: dict[str, np.ndarray]) -> None:
    from engine.choreography.hops import Hop
    from engine.music.features import LogMel
    from engine.music.listener import Listener

    song = music.get("Kevin_MacLeod_-_Vibe_Ace.hq", next(iter(music.values())))
    audio = song[: int(args.cost_seconds * SR)]
    mel = LogMel(RATES).offline(audio)
    lis = Listener(loaded.listener, RATES)
    feed = []
    for i in range(0, mel.shape[0] - RATES.mel_fps + 1, RATES.mel_fps):
        t0 = time.perf_counter()
        lis.feed(mel[i: i + RATES.mel_fps])
        lis.span(i / RATES.mel_fps, i / RATES.mel_fps + 1.0)
        feed.append(time.perf_counter() - t0)
    # the two dancers step the same hops in turn (which goes first alternates), so a busy moment of the shared
    # machine falls on both: the ratio is of paired hops
    hops: dict[str, list[float]] = {"with": [], "without": []}
    n = RATES.hop_samples
    dancers = {}
    for which in ("without", "with"):
        chor = loaded.choreographer(EngineConfig(k=512, mode="dance"))
        dancers[which] = LiveDancer(chor, 0.0, RATES, listener=loaded.listener if which == "with" else None,
                                    lead_s=LEAD_S)
        dancers[which].begin()
    for i in range(audio.shape[0] // n):
        hop = Hop(i, i * n, audio[i * n: (i + 1) * n], SR)
        for which in (("without", "with") if i % 2 else ("with", "without")):
            t0 = time.perf_counter()
            dancers[which].hop(hop)
            hops[which].append(time.perf_counter() - t0)
    w, wo = np.array(hops["with"][3:]), np.array(hops["without"][3:])
    feed = feed[3:]  # as the hops: the first calls load the kernels
    emit(bench="listen", part="cost", listener_ms_per_hop=round(1000 * float(np.median(feed)), 3),
         listener_p99_ms=round(1000 * float(np.percentile(feed, 99)), 3),
         hop_with_ms=round(1000 * float(np.median(w)), 2), hop_without_ms=round(1000 * float(np.median(wo)), 2),
         hop_ratio=round(float(np.median(w)) / float(np.median(wo)), 3),
         paired_ratio_median=round(float(np.median(w / wo)), 3), hops=int(w.shape[0]))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--part", choices=("mixes", "songs", "cost", "all"), default="all")
    p.add_argument("--all", action="store_true", help="every song (default: every --every-th)")
    p.add_argument("--every", type=int, default=3)
    p.add_argument("--offset", type=int, default=0, help="start at this song (the listener's HMM costs were chosen on "
                   "--every 4 --offset 0: report on another offset)")
    p.add_argument("--k", type=int, default=128, help="clips per second for the mixes' dances (default 128)")
    p.add_argument("--rate", type=float, default=4.0, help="the live server's clock rate (default 4x)")
    p.add_argument("--no-live", dest="live", action="store_false", help="mixes offline only")
    p.add_argument("--no-room", action="store_true",
                   help="mixes without the quiet room: the speech starts as the first song stops (a streamer stops the "
                        "music and talks)")
    p.add_argument("--song-seconds", type=float, default=120.0)
    p.add_argument("--cost-seconds", type=float, default=90.0)
    args = p.parse_args()
    from stream.storage.loader import load_all

    loaded = load_all()
    music, speech = load_sources()
    half = speech.shape[0] // 2
    halves = [speech[:half], speech[half:]]
    cfg = ListenTrainConfig()
    if args.part in ("mixes", "songs", "all"):
        banks = (bank_for(music, {}, cfg), bank_for({}, {"half0": halves[0], "half1": halves[1]}, cfg))
        if args.part in ("mixes", "all"):
            part_mixes(args, loaded, banks, music, halves, cfg)
        if args.part in ("songs", "all"):
            part_songs(args, loaded, banks, music, cfg)
    if args.part in ("cost", "all"):
        part_cost(args, loaded, music)
    return 0


if __name__ == "__main__":
    sys.exit(main())
