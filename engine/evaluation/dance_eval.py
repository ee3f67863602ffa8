"""Metrics of generated dances against music and real motion (the `choreograph eval` table)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..config import RATES, Rates
from ..music.features import MotionBeatConfig, motion_beats
from .character import (
    BeatRms,
    beat_recall,
    beat_rms,
    floor_spread,
    foot_skating,
    frame_steps,
    jump_stats,
    pool_beat_rms,
    rate_shares,
    speed_stats,
    time_map_steps,
)
from .metrics import (
    beat_align_score,
    beat_alignment,
    diversity,
    fid_k,
    fmd,
    fpd,
    kinetic_features,
    max_boundary_jump,
    normalise_features,
)

if TYPE_CHECKING:
    from ..choreography.dance import DanceResult


@dataclass
class Piece:
    """One dance (generated or real) on one piece of music. world (T, J, 3) metres; beats in seconds."""

    name: str
    world: np.ndarray
    music_beats_s: np.ndarray
    boundaries: np.ndarray  # node boundary frames (empty for real dances)
    seconds: float = 0.0  # compute time
    steps: np.ndarray | None = None  # (S,) time-map source steps (result_steps); None for real dances
    families: tuple[str | None, ...] = ()  # the style family (ballroom, street) of each node's clip; () for real dances
    genres: tuple[str | None, ...] = ()  # the genre of each node's clip; () for real dances
    # (T,) bool: frames of a real dance its cleaning marks as impossible motion (the engine never dances them: the
    # library leaves their clips out), left out of the jump figures; None: none
    impossible: np.ndarray | None = None


def piece_jumps(p: Piece) -> np.ndarray:
    """The frame steps' largest joint displacements of ``p`` without its impossible frames (character.frame_steps)."""
    return frame_steps(p.world, p.impossible)


STYLE_SHARE_KEYS = ("ballroom_share", "solo_share", "idle_share")
IDLE_FAMILY = "idle"
"""The family a Piece gives an idle node (it has no clip)."""


def genre_shares(genres: Sequence[str | None]) -> dict[str, float]:
    """Share of nodes per genre of their clips, largest first (empty without nodes)."""
    out: dict[str, float] = {}
    for g in genres:
        out[g or "unlabelled"] = out.get(g or "unlabelled", 0.0) + 1.0 / len(genres)
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def genre_switches(genres: Sequence[str | None]) -> int:
    """How many times the dance changes genre from one node to the next (an idle node counts as its own genre)."""
    return sum(a != b for a, b in zip(genres[:-1], genres[1:], strict=True))


def genre_switches_per_min(dances: Sequence[Sequence[str | None]], node_s: float = 1.0) -> float:
    """Genre switches per minute pooled over dances (each its nodes' genres, one node per ``node_s`` seconds); nan
    without nodes."""
    nodes = sum(len(g) for g in dances)
    return sum(genre_switches(g) for g in dances) * 60.0 / (nodes * node_s) if nodes else float("nan")


def style_shares(families: Sequence[str | None]) -> dict[str, float]:
    """Share of nodes from ballroom clips, from solo (street) clips, and idle (nan without nodes)."""
    n = len(families)
    if n == 0:
        return {k: float("nan") for k in STYLE_SHARE_KEYS}
    return {"ballroom_share": sum(f == "ballroom" for f in families) / n,
            "solo_share": sum(f == "street" for f in families) / n,
            "idle_share": sum(f == IDLE_FAMILY for f in families) / n}


def result_steps(res: DanceResult) -> np.ndarray:
    """Source frames per output frame of a generated dance (see engine.evaluation.character.time_map_steps).

    A node continues the previous one (the step into its first frame counts) when it is the next
    node of the same warped candidate (Node.continues)."""
    if not res.nodes:
        return np.zeros(0)
    pos = np.stack([nd.source_pos for nd in res.nodes])
    cont = [False] + [b.continues(a) for a, b in zip(res.nodes[:-1], res.nodes[1:], strict=True)]
    return time_map_steps(pos, np.array(cont), res.world.shape[0])


def windows(world: np.ndarray, frames: int) -> list[np.ndarray]:
    """Non-overlapping windows of ``frames`` frames (the tail shorter than a window is dropped)."""
    return [world[i : i + frames] for i in range(0, world.shape[0] - frames + 1, frames)]


def beat_scores(pieces: list[Piece], fps: int, beat_cfg: MotionBeatConfig | None = None
                ) -> tuple[list[float], list[float], list[float]]:
    """Per piece: motion2audio, audio2motion (squared 60-fps frames) and the Beat Align Score of the
    motion's own beats (speed minima) against the piece's music beats."""
    beat_cfg = beat_cfg or MotionBeatConfig()
    m2a, a2m, bas = [], [], []
    for p in pieces:
        db = motion_beats(p.world, fps, beat_cfg) / fps
        x, y = beat_alignment(db, p.music_beats_s)
        m2a.append(x)
        a2m.append(y)
        bas.append(beat_align_score(db, p.music_beats_s))
    return m2a, a2m, bas


def variant_row(
    pieces: list[Piece],
    real: list[np.ndarray],
    root: int,
    rates: Rates = RATES,
    beat_cfg: MotionBeatConfig | None = None,
    kinetic_window_s: float = 10.0,
    feet: Sequence[int] = (),
) -> dict[str, float]:
    """Means over pieces of motion2audio / audio2motion (squared 60-fps frames) and BAS; FPD and FMD
    of all pieces pooled against the real motion; FID_k and diversity over 10-s windows (kinetic
    features, normalised by the real windows); the largest joint jump at node boundaries (metres);
    and the character columns of :func:`character_row` (``feet``: foot joint indices for skating)."""
    fps = rates.motion_fps
    m2a, a2m, bas = beat_scores(pieces, fps, beat_cfg)
    gen_w = [w for p in pieces for w in windows(p.world, int(kinetic_window_s * fps))]
    real_w = [w for r in real for w in windows(r, int(kinetic_window_s * fps))]
    jumps = [max_boundary_jump(p.world, p.boundaries) for p in pieces if p.boundaries.size]
    row = {
        "motion2audio": float(np.nanmean(m2a)),
        "audio2motion": float(np.nanmean(a2m)),
        "beat_align_score": float(np.nanmean(bas)),
        "fpd": fpd([p.world for p in pieces], real, root=root),
        "fmd": fmd([p.world for p in pieces], real, root=root),
        "fid_k": fid_k(gen_w, real_w, fps) if len(gen_w) > 1 else float("nan"),
        "diversity": float("nan"),
        "max_boundary_jump_m": float(np.nanmax(jumps)) if jumps else float("nan"),
        "seconds": float(sum(p.seconds for p in pieces)),
    }
    if len(gen_w) > 1:
        g = np.stack([kinetic_features(w, fps) for w in gen_w])
        r_ = np.stack([kinetic_features(w, fps) for w in real_w])
        row["diversity"] = diversity(normalise_features(g, r_)[0])
    row.update(character_row(pieces, root, feet, rates, beat_cfg))
    return row


CHARACTER_KEYS = ("slow_share", "fast_share", "mean_rate", "speed_ms", "speed_cv", "floor_spread_m", "skate_ms",
                  "skate_share", "jump_p999_m", "jump_max_m", "beat_rms_s", "beat_rms_ratio", "beat_recall")
RELATIVE_KEYS = ("speed_ratio", "cv_ratio", "beat_rms_vs_unwarped", "m2a_vs_unwarped")


def piece_character(p: Piece, root: int, feet: Sequence[int] = (), rates: Rates = RATES,
                    beat_cfg: MotionBeatConfig | None = None) -> dict[str, float]:
    """The character metrics of one dance (engine.evaluation.character), at the motion rate ``rates.motion_fps``.

    - slow_share / fast_share: share of time-map steps <= 0.55 / >= 1.9 source frames per output
      frame; mean_rate: their mean; steps: how many (all ``nan`` / 0 for a real dance, no time map),
    - speed_ms / speed_cv: mean root-relative joint speed (m/s) and its coefficient of variation,
    - floor_spread_m: p95 - p5 of the per-second height of the lowest joint,
    - skate_ms / skate_share / contact_share / contacts: foot skating (ContactConfig defaults),
    - jump_p999_m / jump_max_m: 99.9th percentile and max of the largest per-frame joint displacement,
    - motion2audio (squared 60-fps frames), beat_rms_s, beat_rms_ratio (over random phase), beat_n,
      beat_mean_sq, beat_random_mean_sq: speed-minimum motion beats against the music beats.
    """
    fps = rates.motion_fps
    steps = np.zeros(0) if p.steps is None else np.asarray(p.steps, np.float64)
    slow, fast = rate_shares(steps)
    speed, cv = speed_stats(p.world, root, fps)
    sk = foot_skating(p.world, feet, fps) if len(feet) else None
    j99, jmax = jump_stats(p.world, impossible=p.impossible)
    db = motion_beats(p.world, fps, beat_cfg or MotionBeatConfig()) / fps
    br = beat_rms(db, p.music_beats_s)
    hits, counted = beat_recall(db, p.music_beats_s)
    return {
        "frames": int(p.world.shape[0]), "steps": int(steps.size), "slow_share": slow, "fast_share": fast,
        "mean_rate": float(steps.mean()) if steps.size else float("nan"), "speed_ms": speed, "speed_cv": cv,
        "floor_spread_m": floor_spread(p.world, fps),
        "skate_ms": sk.contact_speed if sk else float("nan"), "skate_share": sk.skate_share if sk else float("nan"),
        "contact_share": sk.contact_share if sk else float("nan"), "contacts": sk.contacts if sk else 0,
        "jump_p999_m": j99, "jump_max_m": jmax, "motion2audio": beat_alignment(db, p.music_beats_s)[0],
        "beat_rms_s": br.rms_s, "beat_rms_ratio": br.ratio, "beat_n": br.n, "beat_mean_sq": br.mean_sq,
        "beat_recall": hits / counted if counted else float("nan"), "beat_hits": hits, "beats_counted": counted,
        "beat_random_mean_sq": br.random_mean_sq,
    }


def _weighted(values: list[float], weights: list[float]) -> float:
    v, w = np.asarray(values, np.float64), np.asarray(weights, np.float64)
    ok = np.isfinite(v) & (w > 0)
    return float(np.sum(v[ok] * w[ok]) / np.sum(w[ok])) if ok.any() else float("nan")


def _mean(values: list[float]) -> float:
    return _weighted(values, [1.0] * len(values))


def character_row(pieces: list[Piece], root: int, feet: Sequence[int] = (), rates: Rates = RATES,
                  beat_cfg: MotionBeatConfig | None = None) -> dict[str, float]:
    """:func:`piece_character` over a variant's pieces as one row: shares and mean_rate pooled over
    all steps, skating pooled over contacts, the jump percentile over all frame steps pooled, beat
    RMS over all motion beats pooled; speed, CV and floor spread the means over pieces."""
    per = [piece_character(p, root, feet, rates, beat_cfg) for p in pieces]
    if not per:
        return {k: float("nan") for k in CHARACTER_KEYS}
    steps = [float(d["steps"]) for d in per]
    contacts = [float(d["contacts"]) for d in per]
    jumps = np.concatenate([piece_jumps(p) for p in pieces])
    br = pool_beat_rms([tracked_beat_rms(d) for d in per])
    return {
        "slow_share": _weighted([d["slow_share"] for d in per], steps),
        "fast_share": _weighted([d["fast_share"] for d in per], steps),
        "mean_rate": _weighted([d["mean_rate"] for d in per], steps),
        "speed_ms": _mean([d["speed_ms"] for d in per]),
        "speed_cv": _mean([d["speed_cv"] for d in per]),
        "floor_spread_m": _mean([d["floor_spread_m"] for d in per]),
        "skate_ms": _weighted([d["skate_ms"] for d in per], contacts),
        "skate_share": _weighted([d["skate_share"] for d in per], contacts),
        "jump_p999_m": float(np.percentile(jumps, 99.9)) if jumps.size else float("nan"),
        "jump_max_m": float(jumps.max()) if jumps.size else float("nan"),
        "beat_rms_s": br.rms_s,
        "beat_rms_ratio": br.ratio,
        "beat_recall": _weighted([d["beat_recall"] for d in per], [float(d["beats_counted"]) for d in per]),
    }


def relative_to(row: dict[str, float], ref: dict[str, float]) -> dict[str, float]:
    """Ratios of a variant's row (or one piece's metrics) to the unwarped variant's on the same music:
    speed_ratio, cv_ratio, beat_rms_vs_unwarped (RMS distances) and m2a_vs_unwarped."""
    def ratio(a: float, b: float) -> float:
        return float(a / b) if np.isfinite(a) and np.isfinite(b) and b > 0 else float("nan")

    return {"speed_ratio": ratio(row["speed_ms"], ref["speed_ms"]), "cv_ratio": ratio(row["speed_cv"], ref["speed_cv"]),
            "beat_rms_vs_unwarped": ratio(row["beat_rms_s"], ref["beat_rms_s"]),
            "m2a_vs_unwarped": ratio(row["motion2audio"], ref["motion2audio"])}


def charted_beat_rms(per_piece: Sequence[dict[str, float]], on_chart: dict[str, BeatRms]) -> BeatRms:
    """Beat RMS pooled over pieces, each against its chart's beats where it has one (``on_chart``: music name ->
    its BeatRms against the chart) and against its tracked music beats elsewhere (the ``music``, ``beat_n``,
    ``beat_mean_sq`` and ``beat_random_mean_sq`` of :func:`piece_character`'s dicts). A tracker's beats can lie on
    the off-beat (a song whose hi-hats are louder than its kick); a chart is the beat a player taps."""
    return pool_beat_rms([on_chart[str(d["music"])] if str(d["music"]) in on_chart else tracked_beat_rms(d)
                          for d in per_piece])


def tracked_beat_rms(d: dict[str, float]) -> BeatRms:
    """A piece's BeatRms against its tracked music beats, from :func:`piece_character`'s dict."""
    return BeatRms(int(d["beat_n"]), d["beat_mean_sq"], d["beat_random_mean_sq"])
