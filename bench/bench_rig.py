"""Benchmark: do the streamed rotations reproduce the streamed positions on the canonical rig? One JSON line.

    .venv/bin/python bench/bench_rig.py                       # the 7 shared songs people dance to
    .venv/bin/python bench/bench_rig.py --music a.ogg b.mp3   # other songs

For every song, the offline dance (the live engine's steps at full latency) is made twice in the same run:
without a rig (the blended positions as the Dynamic Graph makes them) and on the library's rig (what the
server streams: the rotations solved from the blended pose and the positions their forward kinematics).
Reports, per song and over all frames:
- fk_error_cm: forward kinematics of the streamed rotations (and the hips) against the streamed positions;
- projection_cm: how far putting the blended pose on the rig moves each joint (what blending did to the
  bone lengths; the unrigged variant is the baseline of the same run);
- bone_length_std_cm: the spread over time of each limb's length, blended vs on the rig;
- nodes_by_source: where the nodes came from.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from common import REPO, emit, logger  # type: ignore[import-not-found]

sys.path.insert(0, str(REPO))

from engine.choreography.choreographer import EngineConfig  # noqa: E402
from engine.choreography.live import LiveDancer  # noqa: E402
from engine.choreography.session import dance_audio  # noqa: E402
from engine.config import FULL_LATENCY_S  # noqa: E402
from engine.motion.bones import forward_kinematics  # noqa: E402
from stream.net.server import library_rig  # noqa: E402
from stream.storage.audio_io import load_audio  # noqa: E402
from stream.storage.loader import load_all  # noqa: E402

log = logger("rig")

MUSIC = REPO.parent / "shared" / "data" / "music"
SONGS = ("Ace_of_Beat_-_B-Happy.ogg", "Juan_Linietsky_-_The_Second_Comeback.ogg", "Unwritten_Stories_-_Its_Simple.mp3",
         "MadDirtMonkey_-_Electronic_Happy_Song.mp3", "TAD_-_Cat_Caffe.mp3", "Spring_-_Mad_Bossa.ogg",
         "Kevin_MacLeod_-_Vibe_Ace.hq.ogg")
LIMBS = (("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"), ("right_shoulder", "right_elbow"),
         ("right_elbow", "right_wrist"), ("left_hip", "left_knee"), ("left_knee", "left_ankle"),
         ("right_hip", "right_knee"), ("right_knee", "right_ankle"))


def stats_cm(x: np.ndarray) -> dict[str, float]:
    x = np.asarray(x, np.float64).ravel() * 100.0
    return {"median": round(float(np.median(x)), 4), "p99": round(float(np.percentile(x, 99)), 4),
            "max": round(float(x.max()), 4)}


def limb_std_cm(world: np.ndarray, names: tuple[str, ...]) -> float:
    lengths = [np.linalg.norm(world[:, names.index(a)] - world[:, names.index(b)], axis=-1) for a, b in LIMBS]
    return round(float(np.mean([ln.std() for ln in lengths])) * 100.0, 4)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--music", type=Path, nargs="+", default=[MUSIC / s for s in SONGS if (MUSIC / s).is_file()])
    ap.add_argument("--seconds", type=float, default=60.0, help="seconds of each song (default 60)")
    args = ap.parse_args(argv)
    loaded = load_all()
    lib = loaded.library
    rig = library_rig(loaded)
    if rig is None:
        ap.error(f"the library's skeleton {lib.skeleton.name} has no rig")
    names = lib.skeleton.joint_names
    rates = lib.rates
    per, fk_all, proj_all = [], [], []
    for song in args.music:
        log(f"dancing {song.name}")
        audio = load_audio(song)[: int(args.seconds * rates.sample_rate)]
        # the same dance (no listener: every second dances) off and on the rig
        raw = dance_audio(LiveDancer(loaded.choreographer(EngineConfig()), FULL_LATENCY_S, keep_nodes=True), audio)
        on = dance_audio(LiveDancer(loaded.choreographer(EngineConfig()), FULL_LATENCY_S, rig=rig, keep_nodes=True),
                         audio)
        assert on.rotations is not None
        fk, _ = forward_kinematics(rig, on.rotations, on.world[:, lib.skeleton.root])
        fk_err = np.linalg.norm(fk - on.world, axis=-1)
        proj = np.linalg.norm(on.world - raw.world, axis=-1)
        fk_all.append(fk_err.ravel())
        proj_all.append(proj.ravel())
        sources: dict[str, int] = {}
        for nd in on.nodes:
            s = lib.sources[int(lib.clip_perf[nd.clip])]
            sources[s] = sources.get(s, 0) + 1
        per.append({"song": song.name, "frames": int(on.world.shape[0]), "fk_error_cm": stats_cm(fk_err),
                    "projection_cm": stats_cm(proj),
                    "bone_length_std_cm": {"blended": limb_std_cm(raw.world, names),
                                           "on_rig": limb_std_cm(on.world, names)},
                    "nodes_by_source": sources})
    emit(bench="rig", library_skeleton=lib.skeleton.name, songs=per,
         fk_error_cm=stats_cm(np.concatenate(fk_all)), projection_cm=stats_cm(np.concatenate(proj_all)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
