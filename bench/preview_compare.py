"""Side-by-side stick-figure frames of one song danced under two or more engine settings, for looking at a change.

    .venv/bin/python bench/preview_compare.py SONG --from 26 --to 38 -o docs/previews/NAME.png \\
        --row "before: no stillness term" lambda_still=0 --row "after: the default"
    .venv/bin/python bench/preview_compare.py ../shared/data/dance-with-melody/DANCE_W_8/audio.ogg \\
        --leave-out DANCE_W_8 -o x.png --row warped --row unwarped variant=no-retempo

Each --row is a label and EngineConfig overrides (key=value; numbers and words as the dataclass types them; ground=0:
the clip index without its ground lift, engine.motion.ground, every frame at its recorded height); the song is
danced in forced dance mode (auto style, K 512, the models' held-out performances out of the auto reference, as
bench_retiming) once per row over its first --to + 2 s. One row of frames per setting, a frame
every 0.5 s from --from to --to, under each second its mean root-relative joint speed (red below 0.3 m/s:
standing), and under the row the height of the lowest joint in every frame against the floor (y = 0, +-12 cm).
Prints the share of still seconds and the floor spread (p95 - p5 of the per-second lowest point) per row.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np
from common import REPO, logger  # bench/common.py (bench/ is the script's folder)

sys.path.insert(0, str(REPO))

from engine.choreography.holdout import without_performances  # noqa: E402
from engine.config import EngineConfig  # noqa: E402
from engine.evaluation.character import floor_spread, per_second_speed  # noqa: E402
from stream.cli.dance import choreograph_audio  # noqa: E402
from stream.cli.evaluate import load_music, model_split  # noqa: E402
from stream.storage.loader import load_all  # noqa: E402
from stream.storage.preview import render_frames  # noqa: E402

log = logger("preview_compare")
STILL_MS = 0.3
STRIP, STRIP_M = 56, 0.12  # the lowest-joint strip under a row: its height (px) and the +- range it shows (m)


def _typed(default: object, value: str) -> object:
    if isinstance(default, bool):
        return value.lower() in ("1", "true", "yes")
    return cast(Callable[[str], object], type(default))(value)


def overrides(pairs: list[str]) -> tuple[dict[str, Any], bool]:
    """(key=value strings as EngineConfig field values, typed like the defaults; whether the clip index keeps its
    ground lift: the pseudo-field ground, default true)."""
    fields = {f.name for f in dataclasses.fields(EngineConfig)}
    out: dict[str, Any] = {}
    ground = True
    for p in pairs:
        key, _, value = p.partition("=")
        if key == "ground":
            ground = bool(_typed(True, value))
        elif key in fields:
            out[key] = _typed(getattr(EngineConfig(), key), value)
        else:
            raise SystemExit(f"preview_compare: EngineConfig has no field {key!r}")
    return out, ground


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("song", type=Path)
    ap.add_argument("--from", dest="t0", type=float, default=20.0, help="first second shown (default 20)")
    ap.add_argument("--to", dest="t1", type=float, default=32.0, help="last second shown (default 32)")
    ap.add_argument("--row", nargs="+", action="append", required=True, metavar=("LABEL", "KEY=VALUE"),
                    help="a row: its label, then EngineConfig overrides")
    ap.add_argument("--leave-out", nargs="+", default=[], metavar="PERFORMANCE",
                    help="performances out of the clip index (a Dance with Melody song's own: DANCE_W_8)")
    ap.add_argument("-o", "--output", type=Path, required=True, help="the .png to write")
    args = ap.parse_args(argv)
    from PIL import Image, ImageDraw, ImageFont

    loaded = load_all()
    if args.leave_out:
        loaded = dataclasses.replace(loaded, index=without_performances(loaded.index, args.leave_out))
    sk = loaded.library.skeleton
    split = model_split(loaded)
    name, audio, beats = load_music([args.song], loaded, args.t1 + 2.0)[0]
    size, rows = 200, []
    for label, *pairs in args.row:
        over, ground = overrides(pairs)
        cfg = dataclasses.replace(EngineConfig(style="auto", style_ref_exclude=tuple(split.held_out), mode="dance"),
                                  **over)
        run = loaded
        if not ground:
            ix = loaded.index
            run = dataclasses.replace(loaded, index=dataclasses.replace(ix, frame_lift=np.zeros_like(ix.frame_lift)))
        log(f"dancing {name} with {label!r}")
        res = choreograph_audio(run, audio, cfg, name, progress=False)
        frames = list(render_frames(res, sk, beats, size=size, fps=2))[int(args.t0 * 2): int(args.t1 * 2)]
        per = per_second_speed(res.world, sk.root, res.fps)[int(args.t0): int(args.t1)]
        low = res.world[int(args.t0 * res.fps): int(args.t1 * res.fps), :, 1].min(axis=1)
        rows.append((label, frames, per, low))
        print(f"{label}: still seconds (< {STILL_MS} m/s) {float((per < STILL_MS).mean()):.3f}, "
              f"mean speed {float(per.mean()):.2f} m/s, floor spread {floor_spread(res.world, res.fps):.4f} m "
              f"(the whole dance)", flush=True)
    cols = max(len(f) for _, f, _, _ in rows)
    band = size + 40 + 14 + STRIP + 8
    sheet = Image.new("RGB", (size * cols, band * len(rows)), "white")
    d, font = ImageDraw.Draw(sheet), ImageFont.load_default()
    for r, (label, frames, per, low) in enumerate(rows):
        y0 = r * band
        d.text((5, y0 + size + 40), f"the lowest joint in every frame (blue) against the floor, y = 0 (gray; the strip "
               f"spans +-{STRIP_M * 100:.0f} cm)", fill="black", font=font)
        ys = y0 + size + 54 + STRIP // 2  # the strip's floor line
        d.rectangle([0, ys - STRIP // 2, size * cols - 1, ys + STRIP // 2], outline="lightgray")
        d.line([(0, ys), (size * cols, ys)], fill="gray", width=1)
        xs = np.linspace(0, size * cols - 1, low.shape[0])
        yv = ys - np.clip(low, -STRIP_M, STRIP_M) / STRIP_M * (STRIP // 2 - 1)
        d.line(list(zip(xs.tolist(), yv.tolist(), strict=True)), fill="blue", width=2)
        d.text((5, y0 + 3), f"{label}  ({args.song.stem[:48]}, {args.t0:g}-{args.t1:g} s, a frame every 0.5 s; "
               "the second's mean joint speed under it)", fill="black", font=font)
        for i, f in enumerate(frames):
            sheet.paste(f.convert("RGB"), (i * size, y0 + 16))
            if i % 2 == 0 and i // 2 < len(per):
                s = float(per[i // 2])
                d.text((i * size + 5, y0 + 22 + size), f"{args.t0 + i / 2:.0f} s: {s:.2f} m/s"
                       + ("  still" if s < STILL_MS else ""), fill="red" if s < STILL_MS else "black", font=font)
    sheet.convert("P", palette=Image.Palette.ADAPTIVE, colors=32).save(args.output, optimize=True)
    log(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
