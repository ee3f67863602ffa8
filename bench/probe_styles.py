"""A probe for issue 21's solo-share misses: what the family head reads (its inputs, refit leave-one-out).

    .venv/bin/python bench/probe_styles.py          # family/genre heads on four input sets, LOO (about 4 minutes)

One JSON line per input set on stdout (progress on stderr). Nothing shipped changes.

- heads: every shared song's per-hop style-head inputs (S_m and the style features, as `choreograph
  train-style` computes them; cached under the user cache folder), then for each of four input sets (all; without
  S_m; without the timbre features (the 24 band levels and their dynamics, level_std, flatness); without both: the
  onsets, rhythm, tempo and meter only) the heads refit without each song (on the
  songs the models' split trains on, as the shipped heads) and the song's hops replayed through the engine's own
  family and genre decisions (``engine.training.style_heads.replay``; no dancing). Dropped inputs are zeroed,
  which takes them out of the fit. Per variant: own-genre medians per ballroom genre, the street songs at solo
  >= 0.8, and the four songs that miss it as shipped.
"""

from __future__ import annotations

import argparse
import hashlib
import pickle
import sys
import time
from typing import Any

import numpy as np
from common import REPO, emit, logger  # bench/common.py (bench/ is the script's folder)

sys.path.insert(0, str(REPO))

log = logger("probe_styles")
DATA = REPO.parent / "shared" / "data"
VARIANTS = ("all", "no_s_m", "no_timbre", "rhythm")
WATCH = ("On_the_run", "Haunted_Mansion_-_the_ballroom", "Mad_Bossa", "Sugar_Plum")


def song_inputs(models: Any) -> dict[str, Any]:
    """Every shared song's SongInputs by name (stream.cli.train_style.collect), cached by the S_m they read."""
    from engine.models.style_heads import style_digest
    from stream.cli.train_style import collect
    from stream.storage.fileio import cache_dir

    key = hashlib.sha256((style_digest(models.music_style) + "style-inputs-v1").encode()).hexdigest()[:16]
    path = cache_dir() / f"style-inputs-{key}.pkl"
    if path.is_file():
        with path.open("rb") as f:
            return pickle.load(f)  # noqa: S301 - our own cache file
    log(f"computing every song's style-head inputs -> {path} (about 2 minutes)")
    songs = collect([str(DATA / "dance-with-melody")], [str(DATA / "music")], models,
                    lambda i, n, name: log(f"  {i + 1}/{n} {name}") if i % 8 == 0 else None)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        pickle.dump(songs, f)
    return songs


def _masked(songs: dict[str, Any], variant: str) -> dict[str, Any]:
    """``songs`` with the inputs ``variant`` drops set to zero (a constant column: no weight in the fit)."""
    from engine.music.style_features import FEATURE_NAMES
    from engine.training.style_heads import SongInputs

    drop_s_m = variant in ("no_s_m", "rhythm")
    timbre = {"level_std", "flatness"} | {n for n in FEATURE_NAMES if n.startswith("band")}
    drop = [i for i, n in enumerate(FEATURE_NAMES) if variant in ("no_timbre", "rhythm") and n in timbre]
    out = {}
    for name, s in songs.items():
        f = s.feats.copy()
        f[:, drop] = 0.0
        out[name] = SongInputs(s.label, s.s_m * 0.0 if drop_s_m else s.s_m, f)
    return out


def part_heads(models: Any) -> None:
    from engine.training.style_heads import STREET_LABEL, leave_one_out, own_share, replay
    from stream.cli.train_style import held_out_songs

    songs = song_inputs(models)
    held = held_out_songs(models)
    for variant in VARIANTS:
        t0 = time.perf_counter()
        inputs = _masked(songs, variant)
        train = {k: v for k, v in inputs.items() if k not in held}
        loo = leave_one_out(train, sorted(inputs))  # a held-out song's heads: fit on every training song
        own = {name: own_share(inputs[name].label, *replay(heads, inputs[name])) for name, heads in loo.items()}
        by: dict[str, list[float]] = {}
        for name, share in own.items():
            by.setdefault(inputs[name].label, []).append(share)
        street = by.get(STREET_LABEL, [])
        emit(bench="probe_styles", part="heads", variant=variant,
             own_genre_median={g: round(float(np.median(v)), 3) for g, v in sorted(by.items()) if g != STREET_LABEL},
             street_solo_ge_08=int(sum(x >= 0.8 for x in street)), street_songs=len(street),
             watched={w: round(v, 3) for n, v in own.items() for w in WATCH if w in n},
             seconds=round(time.perf_counter() - t0, 1))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", default=None, metavar="DIR", help="model folder whose S_m the heads read (default: "
                   "the embedded models)")
    args = p.parse_args()
    from stream.storage.model_io import load_models

    part_heads(load_models(args.models))
    return 0


if __name__ == "__main__":
    sys.exit(main())
