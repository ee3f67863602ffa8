"""Held-out evaluation of the learned modules against trivial stand-ins (the `eval models` report)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..choreography.clipindex import ClipIndex
from ..choreography.dtw import subsequence_dtw_batch
from ..choreography.library import Library
from ..models.bundle import ModelBundle
from ..models.warper import sample_frames
from ..music.features import batch_speed, motion_beats
from ..training.data import Split
from .metrics import beat_alignment


@dataclass
class HeldOut:
    """Middle-4-s windows of every held-out clip with music, and the 8-s clips themselves."""

    clips: np.ndarray  # (N,) clip ids
    mel_mid: np.ndarray  # (N, 240, 96)
    motion_mid: np.ndarray  # (N, 80, J, 3)
    n_beats: np.ndarray  # (N,)
    genre: list[str | None]
    perf: np.ndarray  # (N,)


def held_out_windows(lib: Library, split: Split) -> HeldOut:
    r = lib.rates
    held = {lib.names.index(n) for n in split.held_out}
    clips = np.array(
        [c for c in range(lib.n_clips) if int(lib.clip_perf[c]) in held and lib.mel[lib.clip_perf[c]] is not None]
    )
    q = r.window_frames // 2
    mel = np.stack([lib.clip_mel(c)[q * r.mel_per_motion : (q + r.window_frames) * r.mel_per_motion] for c in clips])
    mot = np.stack([lib.clip_motion(c)[0][q : q + r.window_frames] for c in clips])
    return HeldOut(
        clips,
        mel,
        mot,
        lib.clip_mid_beats[clips].astype(np.float64),
        [lib.genres[int(lib.clip_perf[c])] for c in clips],
        lib.clip_perf[clips],
    )


def retrieval(s_m: np.ndarray, s_d: np.ndarray, rng: np.random.Generator) -> dict[str, Any]:
    """Rank of each music window's own motion among all motion windows, by style distance (ties count half),
    against a random ranking drawn in the same run."""
    n = s_m.shape[0]
    d = np.linalg.norm(s_m[:, None] - s_d[None], axis=2)
    own = d[np.arange(n), np.arange(n)][:, None]
    # a tie is half a window ahead: with every distance equal (a collapsed S_d) the own motion ranks in the
    # middle, as chance does, not first
    ranks = (d < own).sum(axis=1) + 0.5 * ((d == own).sum(axis=1) - 1) + 1
    rand = np.array([int(np.flatnonzero(rng.permutation(n) == i)[0]) + 1 for i in range(n)])

    def summary(r: np.ndarray) -> dict[str, float]:
        return {
            "recall@1": float(np.mean(r <= 1)),
            "recall@5": float(np.mean(r <= 5)),
            "recall@10": float(np.mean(r <= 10)),
            "median_rank": float(np.median(r)),
        }

    return {"n": n, "model": summary(ranks), "random": summary(rand)}


def genre_precision(
    lib: Library,
    bundle: ModelBundle,
    s_m: np.ndarray,
    beat_pred: np.ndarray,
    genres: list[str | None],
    train_clips: np.ndarray,
    style_train: np.ndarray,
    k: int = 32,
) -> dict[str, Any]:
    """Macro-averaged (over genres) precision of the genre of the top-k training clips by eq. (1),
    against the genre base rates of the training clips."""
    clip_genre = np.array([lib.genres[int(lib.clip_perf[c])] or "" for c in train_clips])
    nb = lib.clip_mid_beats[train_clips].astype(np.float64)
    cost = np.linalg.norm(s_m[:, None] - style_train[None], axis=2) + 0.1 * np.abs(beat_pred[:, None] - nb[None])
    top = np.argsort(cost, axis=1)[:, :k]
    per_genre: dict[str, list[float]] = {}
    for i, g in enumerate(genres):
        if g:
            per_genre.setdefault(g, []).append(float(np.mean(clip_genre[top[i]] == g)))
    model = {g: float(np.mean(v)) for g, v in sorted(per_genre.items())}
    base = {g: float(np.mean(clip_genre == g)) for g in model}
    return {
        "k": k,
        "model": model,
        "base_rate": base,
        "model_macro": float(np.mean(list(model.values()))),
        "base_macro": float(np.mean(list(base.values()))),
    }


def warped_alignment(lib: Library, bundle: ModelBundle, clips: np.ndarray) -> dict[str, Any]:
    """Warp each held-out 8-s motion onto T_m's density for its own middle-4-s music (subsequence
    DTW, slope 0.5..2) and measure motion2audio against the music's beats (squared 60-fps frames),
    against the same motion unwarped (its real middle 4 s) and against warping to a flat density. Each mean is over
    the clips where every variant has a motion beat (``skipped``: the others), so the three compare the same clips."""
    r = lib.rates
    q = r.window_frames // 2
    rows: dict[str, list[float]] = {"warped": [], "unwarped": [], "flat": []}
    mels = np.stack([lib.clip_mel(c)[q * r.mel_per_motion : (q + r.window_frames) * r.mel_per_motion] for c in clips])
    targets = bundle.music_density(mels)
    joints = np.stack([lib.clip_motion(c)[0] for c in clips])
    roots = np.stack([lib.clip_motion(c)[1] for c in clips])
    dens = bundle.motion_density(joints, roots)
    skipped = 0
    for i, c in enumerate(clips):
        mb = lib.clip_music_beats(int(c))
        mb = mb[(mb >= q / r.motion_fps) & (mb < (q + r.window_frames) / r.motion_fps)] - q / r.motion_fps
        world = joints[i] + roots[i][:, None]
        variants = {"unwarped": q + np.arange(r.window_frames, dtype=np.float64)}
        for name, tgt in (("warped", targets[i]), ("flat", np.full(r.window_frames, float(targets[i].mean())))):
            variants[name] = subsequence_dtw_batch(tgt, dens[i : i + 1])[3][0]
        got = {}
        for name, pos in variants.items():
            w = sample_frames(world, pos)
            db = motion_beats(w, r.motion_fps, lib.beat_config) / r.motion_fps
            got[name] = beat_alignment(db, mb)[0]
        if all(np.isfinite(v) for v in got.values()):  # a clip counts for every variant or for none: the means
            for name, v in got.items():  # compare the same clips (a warp that froze a clip is not spared it)
                rows[name].append(float(v))
        else:
            skipped += 1
    return {
        "unit": "squared frames at 60 fps",
        "n": len(rows["warped"]),
        "skipped": skipped,  # clips where a variant had no motion beat (left out of every variant)
        **{f"motion2audio_{k}": float(np.mean(v)) if v else float("nan") for k, v in rows.items()},
        **{f"motion2audio_{k}_median": float(np.median(v)) if v else float("nan") for k, v in rows.items()},
    }


def _pose_descriptor(motion: np.ndarray) -> np.ndarray:
    """(N, T, J, 3) -> (N, 2 * J * 3): per-joint mean and std of root-relative positions (a stand-in style)."""
    return np.concatenate([motion.mean(axis=1).reshape(len(motion), -1), motion.std(axis=1).reshape(len(motion), -1)],
                          axis=1)


def _motion_genre_precision(query: np.ndarray, ref: np.ndarray, q_genre: list[str], ref_genre: np.ndarray,
                            k: int) -> dict[str, float]:
    """Macro-averaged precision of the genre of each query's k nearest reference windows (Euclidean)."""
    d = np.linalg.norm(query[:, None] - ref[None], axis=2)
    top = np.argsort(d, axis=1)[:, :k]
    per: dict[str, list[float]] = {}
    for i, g in enumerate(q_genre):
        per.setdefault(g, []).append(float(np.mean(ref_genre[top[i]] == g)))
    return {g: float(np.mean(v)) for g, v in sorted(per.items())}


def _period_hits(curves: np.ndarray, periods: np.ndarray, fps: float, tol: float = 0.1) -> float:
    """Share of curves (N, T) whose autocorrelation has its highest peak within lags 0.25-1.6 s at the known beat
    period, or at half or twice it, within ``tol`` octaves. A peak is a local maximum
    inside the range, not its edge: a curve without rhythm (smooth noise, a ramp) falls off from lag 0 and would
    otherwise "peak" at 0.25 s, half of a 120-BPM period. No peak: no hit."""
    hits = []
    lo, hi = int(round(0.25 * fps)), int(round(1.6 * fps))
    for c, period in zip(curves, periods, strict=True):
        x = c - c.mean()
        lags = np.arange(lo - 1, min(hi + 1, x.shape[0] - 1) + 1)
        ac = np.array([np.dot(x[:-lag], x[lag:]) for lag in lags])
        inner = np.flatnonzero((ac[1:-1] > ac[:-2]) & (ac[1:-1] >= ac[2:])) + 1 if ac.size >= 3 else np.zeros(0, int)
        if not inner.size:
            hits.append(False)
            continue
        lag = lags[inner[np.argmax(ac[inner])]] / fps
        dev = min(abs(np.log2(lag / (period * m))) for m in (0.5, 1.0, 2.0))
        hits.append(dev <= tol)
    return float(np.mean(hits)) if hits else float("nan")


def motion_only_evidence(lib: Library, bundle: ModelBundle, split: Split, style_all: np.ndarray,
                         dens_all: np.ndarray, k: int = 32) -> dict[str, Any]:
    """What S_d and T_d do on the held-out performances without music (AIST++), against stand-ins:
    genre precision of the k nearest training windows by S_d, by a pose-statistics descriptor and by chance;
    and how often T_d's density repeats at the track's known beat period, against the joint speed it is fed."""
    r = lib.rates
    q = r.window_frames // 2
    held = {lib.names.index(n) for n in split.held_out}
    silent = [c for c in range(lib.n_clips) if lib.mel[int(lib.clip_perf[c])] is None]
    ho = np.array([c for c in silent if int(lib.clip_perf[c]) in held], np.int64)
    tr = np.array([c for c in silent if int(lib.clip_perf[c]) not in held], np.int64)
    if ho.size == 0 or tr.size == 0:
        return {"n": 0}
    genre = np.array([lib.genres[int(lib.clip_perf[c])] or "" for c in range(lib.n_clips)])
    mid = np.stack([lib.clip_motion(int(c))[0][q: q + r.window_frames] for c in ho])
    ref_mid = np.stack([lib.clip_motion(int(c))[0][q: q + r.window_frames] for c in tr])
    s_d = bundle.motion_style_of(mid)
    model = _motion_genre_precision(s_d, style_all[tr], list(genre[ho]), genre[tr], k)
    pose = _motion_genre_precision(_pose_descriptor(mid), _pose_descriptor(ref_mid), list(genre[ho]), genre[tr], k)
    base = {g: float(np.mean(genre[tr] == g)) for g in model}
    tempo = np.array([lib.tempo[int(lib.clip_perf[c])] for c in ho], np.float64)
    known = tempo > 0
    periods = 60.0 / np.where(known, tempo, 1.0)
    joints = np.stack([lib.clip_motion(int(c))[0] for c in ho])
    roots = np.stack([lib.clip_motion(int(c))[1] for c in ho])
    speed = batch_speed(joints + roots[:, :, None], r.motion_fps)
    return {
        "n": int(ho.size), "performances": sorted({lib.names[int(lib.clip_perf[c])] for c in ho}),
        "genre_precision": {"k": k, "model": model, "pose_statistics": pose, "base_rate": base,
                            "model_macro": float(np.mean(list(model.values()))),
                            "pose_statistics_macro": float(np.mean(list(pose.values()))),
                            "base_macro": float(np.mean(list(base.values())))},
        "density_period": {"n": int(known.sum()), "tolerance_octaves": 0.1,
                           "T_d": _period_hits(dens_all[ho][known], periods[known], r.motion_fps),
                           "joint_speed": _period_hits(speed[known], periods[known], r.motion_fps)},
    }


def evaluate_models(lib: Library, bundle: ModelBundle, split: Split, seed: int = 0, top_k: int = 32,
                    index: ClipIndex | None = None) -> dict[str, Any]:
    """The whole report: retrieval, genre precision, beat-count MAE, tempo-density alignment, collapse checks.

    ``index`` (the clip index of this library and these models) supplies S_d and T_d of every clip,
    which are otherwise computed here."""
    rng = np.random.default_rng(seed)
    ho = held_out_windows(lib, split)
    s_m, beat_pred = bundle.music_style_and_beats(ho.mel_mid)
    s_d = bundle.motion_style_of(ho.motion_mid)
    held = {lib.names.index(n) for n in split.held_out}
    train_clips = np.array([c for c in range(lib.n_clips) if int(lib.clip_perf[c]) not in held])
    r = lib.rates
    q = r.window_frames // 2
    style_all, dens_all = (index.style, index.density) if index is not None else ClipIndex.learned_features(lib, bundle)
    train_mean = float(lib.clip_mid_beats[train_clips].mean())
    with_music = [int(c) for c in train_clips if lib.mel[int(lib.clip_perf[c])] is not None]
    lib_mels = np.stack([lib.clip_mel(c)[q * 3 : (q + r.window_frames) * 3] for c in with_music[::4]])
    s_m_lib, _ = bundle.music_style_and_beats(lib_mels)
    return {
        "held_out_performances": list(split.held_out),
        "held_out_windows": int(ho.clips.shape[0]),
        "style_retrieval": retrieval(s_m, s_d, rng),
        "genre_precision": genre_precision(
            lib, bundle, s_m, beat_pred, ho.genre, train_clips, style_all[train_clips], top_k
        ),
        "beat_count_mae": {
            "model": float(np.mean(np.abs(beat_pred - ho.n_beats))),
            "train_mean": float(np.mean(np.abs(train_mean - ho.n_beats))),
        },
        "tempo_alignment": warped_alignment(lib, bundle, ho.clips),
        "motion_only": motion_only_evidence(lib, bundle, split, style_all, dens_all, top_k),
        "collapse": {
            "s_m_std_per_dim": float(s_m_lib.std(0).mean()),
            "s_d_std_per_dim": float(style_all.std(0).mean()),
            "T_d_std_over_time": float(dens_all.std(1).mean()),
            "T_d_std_over_clips": float(dens_all.mean(1).std()),
        },
    }
