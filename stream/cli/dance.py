"""`choreograph dance`: a whole song in, a dance of exactly its length out (.bvh, .npz, .json, .vrma or .glb)."""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from engine.config import MODES, VARIANTS, EngineConfig
from engine.errors import InputError

from ..storage.fileio import atomic_write_bytes

if TYPE_CHECKING:  # the heavy imports (torch, librosa, numba) wait until a command runs
    import numpy as np

    from engine.choreography.dance import DanceResult

    from ..storage.loader import Loaded

log = logging.getLogger(__name__)
OUTPUT_KINDS = (".bvh", ".npz", ".json", ".vrma", ".glb")  # engine/export/formats.py describes them


def add_engine_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--library", metavar="LIB", help="library file (default: the embedded default library)")
    p.add_argument("--models", metavar="DIR", help="model folder with style.pt and tempo.pt (default: embedded)")
    p.add_argument(
        "--k", type=int, default=EngineConfig.k, help=f"clips selected per second (default {EngineConfig.k})"
    )
    p.add_argument("--seed", type=int, default=EngineConfig.seed, help=f"random seed (default {EngineConfig.seed})")
    p.add_argument("--style", default=EngineConfig.style, metavar="STYLE",
                   help=f"dance style: a genre of the library (waltz, house, ...), a family (ballroom, street) or "
                        f"auto (the family from the music, docs/styles.md; default {EngineConfig.style})")
    p.add_argument("--mode", default=EngineConfig.mode, choices=MODES, type=str.lower,
                   help=f"auto: dance to music, idle through speech, silence and noise (the listener decides; "
                        f"default {EngineConfig.mode}); dance: dance to whatever is heard; idle: hold the idle")


def add_parser(sub: Any) -> None:
    d = sub.add_parser(
        "dance",
        help="make a dance for a music file",
        description="Choreograph a whole music file (wav/mp3/ogg/flac, any rate and channels) "
        "with the library and models; the output lasts exactly as long as the music.",
    )
    d.add_argument("music", metavar="MUSIC", help="audio file")
    d.add_argument("-o", "--output", required=True, metavar="OUT",
                   help="output file: .bvh, .npz, .json, .vrma (VRM Animation) or .glb (the mannequin dancing)")
    d.add_argument("--variant", choices=VARIANTS, default=EngineConfig.variant,
                   help=f"pipeline variant (default {EngineConfig.variant})")
    d.add_argument("--preview", metavar="PREVIEW", help="also render a stick-figure .gif or .mp4")
    add_engine_args(d)
    d.set_defaults(func=run_dance)


def engine_config(args: argparse.Namespace, variant: str | None = None) -> EngineConfig:
    variant = variant or getattr(args, "variant", EngineConfig.variant)  # serve and eval have no --variant
    return EngineConfig(k=args.k, seed=args.seed, variant=str(variant),
                        style=getattr(args, "style", EngineConfig.style), mode=getattr(args, "mode", EngineConfig.mode))


def choreograph_file(loaded: Loaded, music: str | Path, cfg: EngineConfig, progress: bool = True) -> DanceResult:
    """Decode, analyse and dance one file."""
    from ..storage.audio_io import load_audio

    return choreograph_audio(loaded, load_audio(music, loaded.library.rates.sample_rate), cfg, str(music), progress)


def choreograph_audio(
    loaded: Loaded, audio: np.ndarray, cfg: EngineConfig, music: str = "music", progress: bool = True
) -> DanceResult:
    """Dance mono audio (N,) at the library's sample rate: the live stream's own path at full latency
    (engine.choreography.session.dance_audio: the listener, the idle, the rig), so `serve --latency full` streams
    exactly this dance."""
    import numpy as np

    from engine.choreography.live import LiveDancer
    from engine.choreography.session import dance_audio
    from engine.config import FULL_LATENCY_S

    from ..net.config import DEFAULT_LEAD_S
    from .progress import Progress

    rates = loaded.library.rates
    duration = audio.shape[0] / rates.sample_rate
    if audio.shape[0] == 0:
        raise InputError(f"{music}: no audio samples")
    if duration < rates.window_seconds:
        log.warning(
            "%s is %.2f s long, shorter than one %d-s window: padding it", music, duration, rates.window_seconds
        )
    if not np.any(np.abs(audio) > 1e-4):
        log.warning("%s is silent: the dancer keeps the models' default tempo", music)
    chor = loaded.choreographer(cfg)
    bar = Progress(
        -(-int(round(duration * rates.motion_fps)) // rates.motion_fps),
        f"dancing {Path(music).name}",
        enabled=None if progress else False,
    )
    from ..net.server import library_rig

    # on the library's rig, as the live stream puts it (the rotations and their forward kinematics)
    dancer = LiveDancer(chor, FULL_LATENCY_S, rates, rig=library_rig(loaded), lead_s=DEFAULT_LEAD_S,
                        listener=loaded.listener, keep_nodes=True)
    res = dance_audio(dancer, audio, progress=lambda i, n: bar.update(i))
    bar.close()
    if not np.isfinite(res.world).all():
        raise InputError(f"{music}: the engine produced non-finite positions (please report this)")
    return res


def write_dance(res: DanceResult, loaded: Loaded, out: Path) -> None:
    """Write by extension: .npz (positions, root, fps, joint names, nodes), .json, .bvh."""
    import numpy as np

    lib = loaded.library
    names = [lib.names[p] for p in loaded.index.clip_perf]
    table = res.node_table(names, loaded.index.clip_start)
    ext = out.suffix.lower()
    if ext == ".npz":
        import io

        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            positions=res.world,
            root=res.root,
            fps=np.int32(res.fps),
            joint_names=np.array(lib.skeleton.joint_names),
            parents=np.array(lib.skeleton.parents),
            nodes=np.array(json.dumps(table)),
        )
        atomic_write_bytes(out, buf.getvalue())
    elif ext == ".json":
        doc = {
            "fps": res.fps,
            "duration_s": res.duration_s,
            "units": "metres",
            "up": "y",
            "joint_names": list(lib.skeleton.joint_names),
            "parents": list(lib.skeleton.parents),
            # rounded as float64: a float32 rounded to 5 decimals still prints as 17 digits (twice the file)
            "positions": np.round(res.world.astype(np.float64), 5).tolist(),
            "root": np.round(res.root.astype(np.float64), 5).tolist(),
            "nodes": table,
            "credits": sorted(set(lib.credits)),
        }
        atomic_write_bytes(out, json.dumps(doc).encode())
    elif ext == ".bvh":
        from engine.export.formats import bvh_text

        atomic_write_bytes(out, bvh_text(res.world, lib.skeleton, res.fps).encode())
    elif ext in (".vrma", ".glb"):
        from ..storage.export_io import write_rig_motion

        write_rig_motion(out, ext, res.world, lib.skeleton, res.fps)
    else:
        raise InputError(f"{out}: unknown output type {ext or '(none)'}; use one of {', '.join(OUTPUT_KINDS)}")


def run_dance(args: argparse.Namespace) -> int:
    out = Path(args.output)
    from engine.export.formats import output_format

    output_format(str(out), OUTPUT_KINDS)
    from ..storage.loader import load_all

    if args.preview:
        from ..storage.preview import check_preview_path

        check_preview_path(args.preview)  # fail before the work, not after it
    if not Path(args.music).is_file():
        raise InputError(f"{args.music}: no such audio file")
    t0 = time.monotonic()
    loaded = load_all(args.library, args.models)
    res = choreograph_file(loaded, args.music, engine_config(args))
    write_dance(res, loaded, out)
    print(
        f"wrote {out}: {res.world.shape[0]} frames at {res.fps} fps ({res.duration_s:.2f} s), "
        f"{len(res.nodes)} nodes, in {time.monotonic() - t0:.1f} s"
    )
    if args.preview:
        from ..storage.preview import render_preview

        render_preview(res, loaded.library.skeleton, Path(args.preview), args.music)
        print(f"wrote preview {args.preview}")
    return 0
