"""`choreograph train-listener`: fits the listener's music/speech/quiet classifier on recorded music and speech."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from pathlib import Path
from typing import Any

from engine.errors import InputError

log = logging.getLogger(__name__)
AUDIO_SUFFIXES = (".ogg", ".mp3", ".wav", ".flac")
DEFAULT_MUSIC = ("../shared/data/music", "../shared/data/dance-with-melody")
DEFAULT_SPEECH = ("../shared/data/speech",)


def add_parser(sub: Any) -> None:
    t = sub.add_parser(
        "train-listener",
        help="train the listener that tells music from speech and a quiet room",
        description="Build labelled streams from recorded music, recorded speech (re-spliced, filtered, "
        "reverberated and at many levels) and synthetic room sounds (hiss, hum, HVAC, babble, "
        "clicks, silence), each after a lead-in of another sound as a live stream has them; "
        "compute the listener's causal features on them and fit one classifier head per age of "
        "the current sound. The default listener was trained with the defaults, run from the "
        "repository root with ../shared beside it (about 2 minutes on 2 cores).",
    )
    t.add_argument("--music", nargs="+", default=list(DEFAULT_MUSIC), metavar="PATH",
                   help="music files or folders (a folder: its audio files and each subfolder's audio.*; "
                        f"default: {' '.join(DEFAULT_MUSIC)})")
    t.add_argument("--speech", nargs="+", default=list(DEFAULT_SPEECH), metavar="PATH",
                   help=f"speech files or folders (default: {' '.join(DEFAULT_SPEECH)})")
    t.add_argument("--out", default="runs/models/listener.pt", metavar="FILE",
                   help="checkpoint to write, with its inference export listener.infer.npz beside it (default: "
                        "runs/models/listener.pt; a model folder holding listener.pt uses it in place of the "
                        "default one; copy both: without the export the next start rebuilds it with torch)")
    t.add_argument("--seed", type=int, default=0, help="random seed of the streams built (default 0)")
    t.add_argument("--hidden", type=int, default=None, metavar="H",
                   help="hidden units per head (default 16, a tanh layer; 0: logistic heads)")
    t.set_defaults(func=run_train_listener)


def audio_files(paths: list[str]) -> list[Path]:
    """The audio files named by ``paths``: files as given, a folder's audio files and its subfolders' audio.*."""
    out: list[Path] = []
    for s in paths:
        p = Path(s)
        if p.is_file():
            out.append(p)
        elif p.is_dir():
            found = [f for f in sorted(p.iterdir()) if f.is_file() and f.suffix.lower() in AUDIO_SUFFIXES]
            found += [f for d in sorted(p.iterdir()) if d.is_dir()
                      for f in sorted(d.glob("audio.*")) if f.suffix.lower() in AUDIO_SUFFIXES]
            if not found:
                raise InputError(f"{p}: no audio files in this folder")
            out += found
        else:
            raise InputError(f"{p}: no such file or folder")
    return out


def audio_name(f: Path) -> str:
    """A piece's name: the file's stem, or its folder's name for a Dance with Melody ``audio.*``."""
    return f.parent.name if f.stem == "audio" else f.stem


def check_unique_names(files: list[Path]) -> None:
    """InputError naming both files when two pieces would have one name (``audio_name``): training keys pieces
    by name, and the second would silently replace the first."""
    seen: dict[str, Path] = {}
    for f in files:
        name = audio_name(f)
        if name in seen:
            raise InputError(f"{seen[name]} and {f} are both named {name!r}: rename one (pieces are kept by name)")
        seen[name] = f


def run_train_listener(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from engine.config import RATES
    from engine.training.listen import ListenTrainConfig, build_bank, fit_listener

    from ..storage.audio_io import load_audio
    from ..storage.model_io import save_listener
    from .progress import Progress

    if args.hidden is not None and args.hidden < 0:
        raise InputError("--hidden must be 0 or more")
    t0 = time.monotonic()
    music_files, speech_files = audio_files(args.music), audio_files(args.speech)
    check_unique_names(music_files + speech_files)
    bar = Progress(len(music_files) + len(speech_files), "decoding")
    music: dict[str, np.ndarray] = {}
    speech: dict[str, np.ndarray] = {}
    for i, f in enumerate(music_files + speech_files):
        bar.update(i, f.name)
        (music if i < len(music_files) else speech)[audio_name(f)] = load_audio(f, RATES.sample_rate)
    bar.close()
    cfg = ListenTrainConfig(seed=args.seed)
    if args.hidden is not None:
        cfg = dataclasses.replace(cfg, hidden=args.hidden)
    print(f"building streams from {len(music)} pieces of music and {len(speech)} speech recordings", flush=True)
    bar = Progress(1, "features")

    def step(i: int, n: int, name: str) -> None:
        bar.total = max(n, 1)
        bar.update(i, name)

    bank = build_bank(music, speech, cfg, progress=step)
    bar.close()
    x, y = bank.arrays()
    print(f"fitting {len(cfg.heads)} heads on {x.shape[0]} frames", flush=True)
    meta = {"command": "choreograph " + " ".join(sys.argv[1:]) if sys.argv else "",
            "music": sorted(music), "speech": sorted(speech),
            "train_config": {k: v for k, v in dataclasses.asdict(cfg).items() if k != "heads"},
            "torch": str(torch.__version__), "seconds": round(time.monotonic() - t0, 1)}
    try:
        model = fit_listener(x, y, cfg, meta=meta)
    except ValueError as exc:  # e.g. no speech given: a class without frames
        raise InputError(f"cannot train the listener: {exc}") from exc
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_listener(model, out)
    accs = ", ".join(f"{a:.3f}" for a in (model.meta or {}).get("train_accuracy", []))
    print(f"wrote {out} in {time.monotonic() - t0:.0f} s (balanced training accuracy per head: {accs})")
    return 0
