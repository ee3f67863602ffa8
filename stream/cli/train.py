"""`choreograph train`: trains the modules in the paper's order with progress, validation and resume."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

from engine.errors import CheckpointError, ConfigError

log = logging.getLogger(__name__)
STATE_FILE = "train_state.pt"


def add_parser(sub: Any) -> None:
    t = sub.add_parser(
        "train",
        help="train the style and tempo models on a library",
        description="Train S_m/S_d/B_m, then T_d/T'_d, then T_m (T_d frozen) on a library, "
        "split by performance. Checkpoints after every epoch; rerunning the same "
        "command resumes. Writes style.pt, tempo.pt and split.json to --out.",
    )
    t.add_argument("--library", metavar="LIB", help="library file (default: the embedded default library)")
    t.add_argument("--out", default="runs/models", metavar="DIR", help="output folder (default: runs/models)")
    t.add_argument("--epochs", type=int, metavar="N", help="epochs for every stage (default: the config's)")
    t.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    t.add_argument("--quick", action="store_true", help="tiny models and few steps (for tests; about a minute)")
    t.add_argument("--fresh", action="store_true", help="ignore a saved training state in --out")
    t.set_defaults(func=run_train)


def run_train(args: argparse.Namespace) -> int:
    import torch

    from engine.models.bundle import ModelBundle
    from engine.training.data import split_by_performance
    from engine.training.loops import STAGES, TrainConfig, Trainer

    from ..storage.fileio import atomic_write_bytes
    from ..storage.inference_io import file_sha256
    from ..storage.libfile import DEFAULT_LIBRARY, load_library
    from ..storage.model_io import load_checkpoint, save_checkpoint, save_models
    from .progress import Progress

    t0 = time.monotonic()
    lib = load_library(args.library)
    cfg = TrainConfig.quick(args.seed) if args.quick else TrainConfig(seed=args.seed)
    if args.epochs is not None:
        if args.epochs < 1:
            raise ConfigError("--epochs must be at least 1")
        cfg = dataclasses.replace(cfg, epochs={s: args.epochs for s in STAGES})
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    split = split_by_performance(lib, seed=args.seed)
    # the resume check keys on the library file's bytes: its fingerprint samples the motion only, and the training
    # also reads the mel, the labels and the beats
    library_sha = file_sha256(args.library if args.library is not None else DEFAULT_LIBRARY)
    history: list[dict[str, Any]] = []
    done: dict[str, int] = {s: 0 for s in STAGES}
    state_path = out / STATE_FILE
    st = load_checkpoint(state_path) if state_path.exists() and not args.fresh else None
    if st is not None and (st.get("config") != cfg.to_json() or st.get("fingerprint") != lib.fingerprint()
                           or st.get("library_sha256") != library_sha):
        raise CheckpointError(  # before anything in the folder changes: its models and split stay as they are
            f"{state_path}: saved training state is for another config or library; use --fresh to start over"
        )
    atomic_write_bytes(out / "split.json", (json.dumps(split.to_json(), indent=2) + "\n").encode())
    trainer = Trainer(lib, split, cfg)
    if st is not None:
        trainer.load_state(st["trainer"])
        done, history = dict(st["done"]), list(st["history"])
        print(f"resuming from {state_path}: " + ", ".join(f"{s} {done[s]}/{cfg.epochs[s]}" for s in STAGES))
    print(
        f"training on {len(split.train)} performances, holding out {len(split.held_out)}: {', '.join(split.held_out)}"
    )
    for stage in STAGES:
        total = cfg.epochs[stage]
        for epoch in range(done[stage], total):
            bar = Progress(cfg.steps_per_epoch, f"{stage} epoch {epoch + 1}/{total}")
            losses = trainer.run_epoch(stage, epoch, progress=bar.step_callback())
            bar.close()
            history.append({"stage": stage, "epoch": epoch + 1, **{k: round(v, 5) for k, v in losses.items()}})
            parts = "  ".join(f"{k} {v:.4f}" for k, v in losses.items() if k.startswith("val_"))
            print(f"{stage} epoch {epoch + 1}/{total}: train {losses['train_loss']:.4f}  {parts}", flush=True)
            done[stage] = epoch + 1
            save_checkpoint(
                {
                    "config": cfg.to_json(),
                    "fingerprint": lib.fingerprint(),
                    "library_sha256": library_sha,
                    "done": done,
                    "history": history,
                    "trainer": trainer.state(),
                },
                state_path,
            )
    bundle = ModelBundle.build(cfg.style, cfg.tempo, lib.skeleton, lib.rates, trainer.norm.to_tensors())
    for k, m in bundle.modules().items():
        m.load_state_dict(trainer.models[k].state_dict(), strict=True)
    bundle.fingerprint = lib.fingerprint()
    meta = {
        "command": "choreograph " + " ".join(sys.argv[1:]) if sys.argv else "",
        "split": split.to_json(),
        "train_config": cfg.to_json(),
        "history": history,
        "torch": str(torch.__version__),
        "library_fingerprint": lib.fingerprint(),
        "seconds": round(time.monotonic() - t0, 1),
    }
    paths = save_models(bundle, out, meta)
    print(f"wrote {', '.join(str(p) for p in paths)} in {time.monotonic() - t0:.0f} s")
    return 0

