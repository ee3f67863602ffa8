"""`choreograph train-motion-style`: trains S_d further on its own (a stronger genre term; S_m and T frozen)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from engine.errors import InputError

log = logging.getLogger(__name__)


def add_parser(sub: Any) -> None:
    t = sub.add_parser(
        "train-motion-style",
        help="train the motion style embedding S_d further, with S_m and the tempo models frozen",
        description="Start from a model folder and train only S_d (the motion style ST-GCN): eq. (1)'s terms "
        "against the frozen S_m on paired windows, plus a supervised genre term, weighted up, on windows of every "
        "training performance of the library (AIST++ included), so that S_d tells the street genres apart. S_m, "
        "B_m, T_d, T'_d and T_m are not touched, so the style heads, which read S_m, stay valid. Writes style.pt "
        "and its inference export to --out, and copies the folder's other files there. Then run `choreograph warm-up "
        "--models DIR`: the clip-index cache holds every clip's S_d. About 15 minutes on 2 cores with the defaults. "
        "The embedded models' S_d is not this one: with the defaults it beats a pose-statistics descriptor on held-out "
        "AIST++ genres, but the held-out ballroom pairs it dances are worse (docs/styles.md).",
    )
    t.add_argument("--models", default=None, metavar="DIR", help="the model folder to start from (default: the "
                   "embedded models)")
    t.add_argument("--library", default=None, metavar="LIB", help="library file to train on (default: the embedded "
                   "default library); the models' split decides which performances are trained on")
    t.add_argument("--out", default="runs/models", metavar="DIR", help="output model folder (default: runs/models)")
    t.add_argument("--steps", type=int, default=None, help="optimiser steps (default 800)")
    t.add_argument("--lr", type=float, default=None, help="AdamW learning rate (default 1e-3)")
    t.add_argument("--genre-weight", type=float, default=None, help="weight of the genre term (default 8)")
    t.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    t.set_defaults(func=run_train_motion_style)


def run_train_motion_style(args: argparse.Namespace) -> int:
    import torch

    from engine.training.data import Split
    from engine.training.motion_style import MotionStyleTuneConfig, tune_motion_style

    from ..storage.clipcache import SHIPPED_FEATURES
    from ..storage.libfile import load_library
    from ..storage.model_io import DEFAULT_MODELS, STYLE_FILE, load_models, save_style_checkpoint
    from .progress import Progress

    t0 = time.monotonic()
    src = Path(args.models) if args.models is not None else DEFAULT_MODELS
    out = Path(args.out)
    cfg = MotionStyleTuneConfig(seed=args.seed)
    changes = {k: v for k, v in (("steps", args.steps), ("lr", args.lr), ("genre_weight", args.genre_weight))
               if v is not None}
    try:
        cfg = dataclasses.replace(cfg, **changes)
    except ValueError as exc:
        raise InputError(str(exc)) from exc
    bundle = load_models(src)
    meta = dict(bundle.meta or {})
    if "split" not in meta:
        raise InputError(f"{src}: the models carry no split (train them with `choreograph train`)")
    split = Split.from_json(meta["split"])
    lib = load_library(args.library)
    bundle.check_library(lib.skeleton, lib.rates, str(src))
    print(f"training S_d for {cfg.steps} steps on the {len(split.train)} performances the models' split trains on "
          f"(holding out {len(split.held_out)})", flush=True)
    bar = Progress(cfg.steps, "S_d")
    try:
        history = tune_motion_style(bundle, lib, split, cfg, progress=bar.step_callback())
    except ValueError as exc:  # a library that holds none of the split's training performances
        raise InputError(f"{args.library or 'the default library'}: {exc}") from exc
    finally:
        bar.close()
    meta["motion_style_tune"] = {
        "command": "choreograph " + " ".join(sys.argv[1:]) if sys.argv else "",
        "config": dataclasses.asdict(cfg), "history": history, "library_fingerprint": lib.fingerprint(),
        "from": str(src), "torch": str(torch.__version__), "seconds": round(time.monotonic() - t0, 1),
    }
    out.mkdir(parents=True, exist_ok=True)
    if out.resolve() != src.resolve():
        for f in sorted(src.iterdir()):
            # style.pt and its export are written below; the shipped clip-index cache holds the old S_d
            if f.is_file() and not f.name.startswith(Path(STYLE_FILE).stem + ".") and f.name != SHIPPED_FEATURES:
                shutil.copy2(f, out / f.name)
    path = save_style_checkpoint(bundle, out, meta)
    print(f"wrote {path} in {time.monotonic() - t0:.0f} s (last losses: {history[-1]})", flush=True)
    return 0
