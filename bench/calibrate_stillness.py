"""Calibrate the stillness term's slow-speed quantile on Dance with Melody songs nobody reports on.

    .venv/bin/python bench/calibrate_stillness.py [--seconds 60] [--quantiles 0.05 0.1 0.2] [--every 1]

For every Dance with Melody performance the models' split trains on (never the held-out pairs that
bench/bench_retiming.py reports), its own performance out of the clip index (engine.choreography.holdout): its
first --seconds danced in forced dance mode (auto style, K 512) with the term off (lambda_still 0) and with each
--quantile, against its real dance's first --seconds. Per setting one JSON line: the share of still seconds
(mean root-relative joint speed below 0.3 m/s) and the mean speed, pooled over the songs, beside the real dances';
the last line names the quantile whose still share is nearest the real dances'. About 40 s of CPU per song and
setting on the shared 2-core machine (--every N: every N-th song).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

import numpy as np
from common import DWM, REPO, calibration_set, logger  # bench/common.py (bench/ is the script's folder)

sys.path.insert(0, str(REPO))

from engine.choreography.holdout import without_performances  # noqa: E402
from engine.config import EngineConfig  # noqa: E402
from engine.evaluation.character import per_second_speed  # noqa: E402
from stream.cli.evaluate import dance_pieces, load_pairs  # noqa: E402

log = logger("calibrate_stillness")
STILL_MS = 0.3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="the first seconds of every song (default 60)")
    ap.add_argument("--quantiles", type=float, nargs="+", default=[0.05, 0.1, 0.2])
    ap.add_argument("--every", type=int, default=1, help="every N-th training song (default all)")
    ap.add_argument("--k", type=int, default=512)
    args = ap.parse_args(argv)
    loaded, split, names = calibration_set(args.every)
    lib = loaded.library
    settings = [("off", {"lambda_still": 0.0})] + [(f"q{q:g}", {"still_quantile": q}) for q in args.quantiles]
    speeds: dict[str, list[np.ndarray]] = {name: [] for name, _ in [("real", {}), *settings]}
    fps, root = lib.rates.motion_fps, lib.skeleton.root
    for i, name in enumerate(names):
        music, real = load_pairs(DWM, loaded, [name], args.seconds)
        run = dataclasses.replace(loaded, index=without_performances(loaded.index, [name]))
        speeds["real"].append(per_second_speed(real[0].world, root, fps))
        for label, over in settings:
            cfg = EngineConfig(k=args.k, style="auto", style_ref_exclude=tuple(split.held_out), mode="dance", **over)
            speeds[label].append(per_second_speed(dance_pieces(run, music, cfg)[0].world, root, fps))
        log(f"{i + 1}/{len(names)} {name}: still share real {float((speeds['real'][-1] < STILL_MS).mean()):.2f}, "
            + ", ".join(f"{lb} {float((speeds[lb][-1] < STILL_MS).mean()):.2f}" for lb, _ in settings))
    pooled = {k: np.concatenate(v) for k, v in speeds.items()}
    real_share = float((pooled["real"] < STILL_MS).mean())
    for label, _ in [("real", {}), *settings]:
        s = pooled[label]
        print(json.dumps({"bench": "stillness_calibration", "setting": label, "songs": len(names),
                          "seconds": args.seconds, "still_share": round(float((s < STILL_MS).mean()), 4),
                          "mean_speed_ms": round(float(s.mean()), 4), "speed_cv_per_second": round(
                              float(s.std() / s.mean()), 4)}), flush=True)
    best = min(args.quantiles, key=lambda q: abs(float((pooled[f"q{q:g}"] < STILL_MS).mean()) - real_share))
    print(json.dumps({"bench": "stillness_calibration_choice", "real_still_share": round(real_share, 4),
                      "nearest_quantile": best}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
