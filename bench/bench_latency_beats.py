"""Beat alignment of the live dance at several latencies (JSON lines on stdout, progress on stderr).

    .venv/bin/python bench/bench_latency_beats.py                         # the two shared songs
    .venv/bin/python bench/bench_latency_beats.py --pairs ../shared/data/dance-with-melody --models DIR

Runs the server's own hop path (engine.choreography.session.dance_live: hops -> LiveDancer -> Choreographer, no
sockets) on held-out music at --latency 0, 1, 2 and full, and reports motion2audio, audio2motion and
the Beat Align Score per latency (means over the pieces), with the ratio of motion2audio to full.
With --pairs, the held-out performances of the models' split are danced too and their real dances
form a reference row.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
from common import REPO, float_settings  # bench/common.py (bench/ is the script's folder)

sys.path.insert(0, str(REPO))

from engine.choreography.live import LiveDancer  # noqa: E402
from engine.choreography.session import dance_live  # noqa: E402
from engine.config import FULL_LATENCY_S  # noqa: E402
from engine.evaluation.dance_eval import Piece, beat_scores  # noqa: E402
from engine.music.features import LogMel, music_beats, onset_strength  # noqa: E402
from stream.cli.dance import engine_config  # noqa: E402
from stream.storage.audio_io import load_audio  # noqa: E402
from stream.storage.loader import load_all  # noqa: E402

MUSIC = REPO.parent / "shared" / "data" / "music"


def beats_row(pieces: list[Piece], fps: int, beat_cfg) -> dict[str, float]:
    m2a, a2m, bas = beat_scores(pieces, fps, beat_cfg)
    return {"motion2audio": round(float(np.nanmean(m2a)), 3), "audio2motion": round(float(np.nanmean(a2m)), 3),
            "beat_align_score": round(float(np.nanmean(bas)), 4), "pieces": len(pieces)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--music", nargs="*", type=Path, default=sorted(MUSIC.glob("*.ogg")))
    ap.add_argument("--seconds", type=float, default=60.0, help="dance the first S seconds of each song")
    ap.add_argument("--pairs", type=Path, default=None, help="Dance with Melody folder: held-out pairs too")
    ap.add_argument("--latencies", nargs="*", type=float, default=[0.0, 1.0, 2.0, FULL_LATENCY_S])
    ap.add_argument("--library", default=None)
    ap.add_argument("--models", default=None)
    ap.add_argument("--k", type=int, default=512)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="an EngineConfig float field held at VALUE (repeatable; e.g. lambda_beat=0: no beat fit)")
    args = ap.parse_args(argv)
    settings = float_settings(args.set, ap.error)
    loaded = load_all(args.library, args.models)
    lib = loaded.library
    sr, fps = lib.rates.sample_rate, lib.rates.motion_fps
    logmel = LogMel(lib.rates)
    music: list[tuple[str, np.ndarray, np.ndarray]] = []
    for m in args.music:
        audio = load_audio(m, sr)[: int(args.seconds * sr)]
        music.append((m.name, audio, music_beats(onset_strength(logmel.offline(audio)))[1]))
    real: list[Piece] = []
    if args.pairs:
        from stream.cli.evaluate import model_split
        from stream.storage.importers.dwm import import_dwm

        held = set(model_split(loaded).held_out)
        for perf in import_dwm(args.pairs):
            if perf.name not in held or perf.audio is None:
                continue
            n = min(perf.n_frames, int(args.seconds * fps))
            audio = perf.audio[: int(round(n / fps * sr))]
            beats = music_beats(onset_strength(logmel.offline(audio)))[1]
            music.append((perf.name, audio, beats))
            real.append(Piece(perf.name, perf.world()[:n].astype(np.float32), beats, np.zeros(0, np.int64)))
    rows = {}
    for lat in args.latencies:
        pieces = []
        t0 = time.monotonic()
        for name, audio, beats in music:
            chor = loaded.choreographer(dataclasses.replace(engine_config(args), **settings))
            world, _ = dance_live(LiveDancer(chor, lat), audio)
            pieces.append(Piece(name, world, beats, np.zeros(0, np.int64)))
        rows[lat] = beats_row(pieces, fps, lib.beat_config)
        rows[lat]["seconds"] = round(time.monotonic() - t0, 1)
        print(f"[bench_latency_beats] latency {lat:g} done", file=sys.stderr, flush=True)
    full = rows.get(FULL_LATENCY_S, {}).get("motion2audio")
    for lat, row in rows.items():
        ratio = round(row["motion2audio"] / full, 3) if full else None
        print(json.dumps({"bench": "latency_beats", "latency_s": lat, **row, "m2a_vs_full": ratio,
                          "k": args.k, "set": settings, "models": str(loaded.models_path),
                          "music": [m[0] for m in music]}), flush=True)
    if real:
        ref = beats_row(real, fps, lib.beat_config)
        print(json.dumps({"bench": "latency_beats", "latency_s": "real dance", **ref}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
