"""`choreograph train-style`: fits the music's style heads (ballroom or street, then the ballroom genre) on songs."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from engine.errors import InputError

from .train_listener import audio_files, audio_name, check_unique_names

if TYPE_CHECKING:
    from engine.training.style_heads import SongInputs  # torch: imported only when fitting

log = logging.getLogger(__name__)
DEFAULT_BALLROOM = ("../shared/data/dance-with-melody",)
DEFAULT_STREET = ("../shared/data/music",)


def add_parser(sub: Any) -> None:
    t = sub.add_parser(
        "train-style",
        help="fit the heads that tell ballroom music (and its genre) from street music",
        description="Compute, for every second of every song, what `auto` sees (the window's S_m from the models "
        "and its style features: timbre, tempo, meter, rhythm) and fit two logistic heads: street against "
        "ballroom (the family), and the ballroom genre. Ballroom songs are Dance with Melody folders "
        "(DANCE_W_* waltz, DANCE_R_* rumba, DANCE_C_* cha-cha, DANCE_T_* tango); street songs are music without "
        "ballroom dance. --loo also reports, per song, what heads fit without it decide (about 2 minutes "
        "more). The default heads were fit with the defaults, run from the repository root with ../shared "
        "beside it (about 2 minutes on 2 cores).",
    )
    t.add_argument("--ballroom", nargs="+", default=list(DEFAULT_BALLROOM), metavar="PATH",
                   help=f"Dance with Melody song folders, or a folder of them (default: {DEFAULT_BALLROOM[0]})")
    t.add_argument("--street", nargs="+", default=list(DEFAULT_STREET), metavar="PATH",
                   help=f"music files or folders without ballroom dance (default: {DEFAULT_STREET[0]})")
    t.add_argument("--models", default=None, metavar="DIR",
                   help="the model folder whose S_m the heads read (default: the embedded models)")
    t.add_argument("--out", default="runs/models/style_heads.pt", metavar="FILE",
                   help="checkpoint to write, with its inference export style_heads.infer.npz beside it (default: "
                        "runs/models/style_heads.pt; put both into the model folder to use them: without the "
                        "export the next start rebuilds it with torch)")
    t.add_argument("--loo", action="store_true", help="report every song as decided by heads fit without it")
    t.add_argument("--with-held-out", action="store_true",
                   help="also fit on the songs the models' split holds out (default: they are left out, as the "
                        "models left them out, so `eval` and bench/bench_retiming.py judge them on music no model "
                        "was fit on)")
    t.set_defaults(func=run_train_style)


def ballroom_label(name: str) -> str | None:
    """A Dance with Melody song's genre from its folder name (None: not one), as the library importer reads it."""
    from ..storage.importers.dwm import dwm_genre

    return dwm_genre(name)


def held_out_songs(models: Any) -> set[str]:
    """The performances the models' split holds out (their names; empty when the models carry no split)."""
    from engine.training.data import Split

    meta = getattr(models, "meta", None) or {}
    return set(Split.from_json(meta["split"]).held_out) if "split" in meta else set()


def collect(ballroom: list[str], street: list[str], models: Any, report: Any = None,
            exclude: set[str] | frozenset[str] = frozenset(), need_both: bool = False) -> dict[str, SongInputs]:
    """Every song's per-hop inputs (engine.training.style_heads.SongInputs), by name; songs named in ``exclude``
    are left out. InputError before any decoding for two files of one name, or (``need_both``) without songs of
    both families."""
    from engine.config import RATES
    from engine.music.features import LogMel
    from engine.training.style_heads import STREET_LABEL, song_inputs

    from ..storage.audio_io import load_audio

    files = [(f, True) for f in audio_files(ballroom)] + [(f, False) for f in audio_files(street)]
    files = [(f, b) for f, b in files if audio_name(f) not in exclude]
    check_unique_names([f for f, _ in files])
    if need_both and (not any(b for _, b in files) or all(b for _, b in files)):  # before minutes of decoding
        left = " (after leaving out the models' held-out performances)" if exclude else ""
        raise InputError(f"the style heads need songs of both families: ballroom (--ballroom) and street "
                         f"(--street){left}")
    logmel = LogMel(RATES)
    out = {}
    for i, (f, is_ballroom) in enumerate(files):
        name = audio_name(f)
        label = ballroom_label(name) if is_ballroom else STREET_LABEL
        if label is None:
            raise InputError(f"{f}: not a Dance with Melody song folder (DANCE_W_*, _R_*, _C_*, _T_*)")
        if report is not None:
            report(i, len(files), name)
        out[name] = song_inputs(logmel.offline(load_audio(f, RATES.sample_rate)), models, label, RATES)
    return out


def run_train_style(args: argparse.Namespace) -> int:
    import torch

    from engine.training.style_heads import STREET_LABEL, fit_style_heads, leave_one_out, own_share, replay

    from ..storage.model_io import load_models, save_style_heads
    from .progress import Progress

    t0 = time.monotonic()
    models = load_models(args.models)
    bar = Progress(1, "features")

    def step(i: int, n: int, name: str) -> None:
        bar.total = max(n, 1)
        bar.update(i, name)

    held = set() if args.with_held_out else held_out_songs(models)
    songs = collect(args.ballroom, args.street, models, step, exclude=held, need_both=True)
    bar.close()
    if held:
        print(f"left out the {len(held)} performances the models' split holds out (--with-held-out: fit on them "
              "too)", flush=True)
    labels = [s.label for s in songs.values()]
    print(f"{len(songs)} songs ({labels.count(STREET_LABEL)} street, {len(labels) - labels.count(STREET_LABEL)} "
          f"ballroom), {sum(s.s_m.shape[0] for s in songs.values())} hops", flush=True)
    meta: dict[str, object] = {"command": "choreograph " + " ".join(sys.argv[1:]) if sys.argv else "",
                               "torch": str(torch.__version__), "held_out": sorted(held)}
    try:
        heads = fit_style_heads(songs, models, meta=meta)
    except ValueError as exc:  # e.g. every ballroom song held out: one family only
        raise InputError(f"cannot fit the style heads: {exc}") from exc
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_style_heads(heads, out)
    print(f"wrote {out} in {time.monotonic() - t0:.0f} s (genres {', '.join(heads.genres)})", flush=True)
    if args.loo:
        names = sorted(songs)
        bar = Progress(len(names), "leave one out")
        loo = leave_one_out(songs, names, models, progress=lambda i, n, name: bar.update(i, name))
        bar.close()
        for n in names:
            fams, genres = replay(loo[n], songs[n])
            lab = songs[n].label
            own = own_share(lab, fams, genres)
            print(f"{n:60s} {lab:8s} {'street' if lab == STREET_LABEL else 'own genre'} share {own:.2f}")
    return 0
