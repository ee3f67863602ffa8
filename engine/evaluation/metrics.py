"""Objective dance metrics: beat alignment, BAS, Fréchet pose/movement/kinetic distances, diversity, jumps."""

from __future__ import annotations

import logging
import warnings
from collections.abc import Sequence
from typing import Literal

import numpy as np
from scipy import linalg

from ..config import RATES
from ..errors import InputError

logger = logging.getLogger(__name__)

Motions = Sequence[np.ndarray] | np.ndarray
"""Several motions, each (T_i, J, 3) metres; a single (T, J, 3) array or an (N, T, J, 3) stack also works."""

Normalise = Literal["real", "union", "none"]


# ---------------------------------------------------------------------------------------------
# Beat alignment
# ---------------------------------------------------------------------------------------------

def _beat_times(beats_s: np.ndarray | Sequence[float], what: str) -> np.ndarray:
    """(B,) seconds, any order -> (B,) float64 sorted; raises InputError on non-finite or non-1-D input."""
    b = np.asarray(beats_s, dtype=np.float64)
    if b.ndim != 1:
        raise InputError(f"{what}: beat times must be a 1-D array of seconds, got shape {b.shape}")
    if not np.all(np.isfinite(b)):
        raise InputError(f"{what}: beat times contain NaN or infinity")
    return np.sort(b)


def _nearest_distance(queries: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Distance from each query to its nearest target. queries (Q,), targets (B,) sorted, B >= 1 -> (Q,)."""
    idx = np.searchsorted(targets, queries)
    left = targets[np.clip(idx - 1, 0, targets.shape[0] - 1)]
    right = targets[np.clip(idx, 0, targets.shape[0] - 1)]
    return np.minimum(np.abs(queries - left), np.abs(queries - right))


def beat_alignment(motion_beats_s: np.ndarray | Sequence[float], music_beats_s: np.ndarray | Sequence[float],
                   fps: float = RATES.mel_fps) -> tuple[float, float]:
    """The paper's two beat-alignment scores (Sec. 4.2.2, Tables 1 and 4); lower is better.

    motion_beats_s: (Bd,) motion beat times in seconds; music_beats_s: (Bm,) music beat times in seconds
    (any order). Returns ``(motion2audio, audio2motion)``:

    - motion2audio: mean over motion beats of (distance to the nearest music beat)^2,
    - audio2motion: mean over music beats of (distance to the nearest motion beat)^2,

    both in **squared frames at ``fps``**, i.e. ``mean((d_seconds * fps) ** 2)``. The default
    ``fps = RATES.mel_fps = 60`` gives squared 60 fps frames, the only unit under which the paper's
    numbers are plausible: motion2audio 87.8 is an RMS offset of 9.4 frames = 156 ms (at 20 fps it
    would be 0.47 s, most of a beat period, even though the paper warps every motion beat onto a music
    beat; in ms^2 it would be 9 ms, finer than the 50 ms motion frame), and audio2motion 1302.4 is
    36 frames = 0.6 s, music beats left without a motion beat. Pass ``fps=RATES.motion_fps`` for
    squared motion frames or ``fps=1000`` for squared milliseconds.

    If either list is empty both scores are ``nan`` (no nearest beat exists, or the mean is over
    nothing); callers averaging over sequences should use ``np.nanmean`` and report how many were nan.
    """
    d_beats = _beat_times(motion_beats_s, "motion beats")
    m_beats = _beat_times(music_beats_s, "music beats")
    if d_beats.size == 0 or m_beats.size == 0:
        return float("nan"), float("nan")
    m2a = float(np.mean((_nearest_distance(d_beats, m_beats) * fps) ** 2))
    a2m = float(np.mean((_nearest_distance(m_beats, d_beats) * fps) ** 2))
    return m2a, a2m


def beat_align_score(motion_beats_s: np.ndarray | Sequence[float], music_beats_s: np.ndarray | Sequence[float],
                     sigma_frames: float = 3.0, fps: float = 60.0) -> float:
    """Bailando / LODGE Beat Align Score in [0, 1]; higher is better.

    ``mean over music beats of exp(-d^2 / (2 sigma^2))`` with d the distance (s) from the music beat to
    its nearest motion beat and ``sigma = sigma_frames / fps`` seconds. The defaults are Bailando's
    (``exp(-d^2 / 2 / 9)`` on 60 fps frame indices), sigma = 3 / 60 = 0.05 s. Because beat times
    come in seconds the score does not depend on the motion frame rate; to keep Bailando's width while
    counting frames at another rate r pass ``sigma_frames = 0.05 * r`` and ``fps = r``.

    motion_beats_s: (Bd,) seconds; music_beats_s: (Bm,) seconds. No music beats gives ``nan``; music
    beats but no motion beats give 0.0 (every d is infinite; Bailando's code would crash there).

    Differences from Bailando's evaluation (utils/beat_align_score.py) lie in the beats, not in
    this formula: they take motion beats as ``argrelextrema(np.less)`` of the 60 fps mean joint
    displacement smoothed by ``gaussian_filter(sigma=5 frames)``, index i meaning the step from
    frame i to i+1, and music beats from the librosa beat column of their 60 fps audio features,
    truncated to the motion length; they average per-sequence scores over the test set. Here the beats
    are whatever the caller passes, e.g. ``engine.music.features.motion_beats`` (find_peaks on the
    smoothed 20 fps speed, with a minimum spacing and prominence) and ``music_beats``.
    """
    if sigma_frames <= 0 or fps <= 0:
        raise InputError(f"beat_align_score needs sigma_frames > 0 and fps > 0, got {sigma_frames}, {fps}")
    d_beats = _beat_times(motion_beats_s, "motion beats")
    m_beats = _beat_times(music_beats_s, "music beats")
    if m_beats.size == 0:
        return float("nan")
    if d_beats.size == 0:
        return 0.0
    sigma_s = sigma_frames / fps
    d = _nearest_distance(m_beats, d_beats)
    return float(np.mean(np.exp(-(d**2) / (2.0 * sigma_s**2))))


# ---------------------------------------------------------------------------------------------
# Fréchet distances
# ---------------------------------------------------------------------------------------------

def frechet_from_stats(mu1: np.ndarray, sigma1: np.ndarray, mu2: np.ndarray, sigma2: np.ndarray,
                       eps: float = 1e-6) -> float:
    """Fréchet distance between N(mu1, sigma1) and N(mu2, sigma2): |mu1-mu2|^2 + tr(S1 + S2 - 2 sqrt(S1 S2)).

    mu: (D,), sigma: (D, D), in the features' units; the result is in those units squared, >= 0.
    As in the standard FID code, if ``sqrtm(S1 S2)`` is not finite (or scipy reports it singular)
    it is recomputed with ``eps`` added to both diagonals, and a small imaginary part from rounding
    is dropped (logged if it is not small).
    """
    mu1, mu2 = np.atleast_1d(np.asarray(mu1, np.float64)), np.atleast_1d(np.asarray(mu2, np.float64))
    s1, s2 = np.atleast_2d(np.asarray(sigma1, np.float64)), np.atleast_2d(np.asarray(sigma2, np.float64))
    if mu1.shape != mu2.shape or s1.shape != s2.shape or s1.shape != (mu1.shape[0], mu1.shape[0]):
        raise InputError(f"Fréchet distance: mismatched statistics {mu1.shape}, {s1.shape}, {mu2.shape}, {s2.shape}")
    diff = mu1 - mu2
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", linalg.LinAlgWarning)
        covmean = linalg.sqrtm(s1 @ s2)
    if not np.all(np.isfinite(covmean)) or any(issubclass(w.category, linalg.LinAlgWarning) for w in caught):
        logger.debug("Fréchet distance: singular covariance product, adding %g to the diagonals", eps)
        offset = np.eye(s1.shape[0]) * eps
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", linalg.LinAlgWarning)
            covmean = linalg.sqrtm((s1 + offset) @ (s2 + offset))
    if np.iscomplexobj(covmean):
        imag = float(np.max(np.abs(np.imag(covmean)))) if covmean.size else 0.0
        if imag > 1e-3:
            logger.warning("Fréchet distance: dropping an imaginary component of %.3g from sqrtm", imag)
        covmean = np.real(covmean)
    d = float(diff @ diff + np.trace(s1) + np.trace(s2) - 2.0 * np.trace(covmean))
    return max(d, 0.0)


def _gaussian_fit(x: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    """(N, D) samples -> (mean (D,), unbiased covariance (D, D)); needs N >= 2."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2:
        raise InputError(f"{what}: expected an (N, D) array of samples, got shape {x.shape}")
    if x.shape[0] < 2:
        raise InputError(f"{what}: a Gaussian fit needs at least 2 samples, got {x.shape[0]}")
    if not np.all(np.isfinite(x)):
        raise InputError(f"{what}: samples contain NaN or infinity")
    return x.mean(axis=0), np.atleast_2d(np.cov(x, rowvar=False))


def frechet_distance(a: np.ndarray, b: np.ndarray, eps: float = 1e-6) -> float:
    """Fréchet distance between Gaussians fitted to a (N, D) and b (M, D); units of the features squared.

    Mean and unbiased covariance (``np.cov``) of each set, then :func:`frechet_from_stats`.
    N, M >= 2 (InputError otherwise); with fewer samples than dimensions the covariances are
    singular and the eps fallback applies, so compare values computed from similar sample counts.
    """
    mu1, s1 = _gaussian_fit(a, "Fréchet distance, first set")
    mu2, s2 = _gaussian_fit(b, "Fréchet distance, second set")
    if mu1.shape != mu2.shape:
        raise InputError(f"Fréchet distance: feature sizes differ ({mu1.shape[0]} vs {mu2.shape[0]})")
    return frechet_from_stats(mu1, s1, mu2, s2, eps)


def _motion_list(motions: Motions, what: str) -> list[np.ndarray]:
    """Motions -> list of (T_i, J, 3) float64 arrays with one J; raises InputError on bad shapes."""
    if isinstance(motions, np.ndarray):
        if motions.ndim == 3:
            motions = [motions]
        elif motions.ndim != 4:
            raise InputError(f"{what}: expected (T, J, 3) motions, got an array of shape {motions.shape}")
    out = [np.asarray(m, dtype=np.float64) for m in motions]
    if not out:
        raise InputError(f"{what}: no motions given")
    for i, m in enumerate(out):
        if m.ndim != 3 or m.shape[2] != 3:
            raise InputError(f"{what}: motion {i} has shape {m.shape}, expected (T, J, 3)")
        if m.shape[1] != out[0].shape[1]:
            raise InputError(f"{what}: motion {i} has {m.shape[1]} joints, motion 0 has {out[0].shape[1]}")
        if not np.all(np.isfinite(m)):
            raise InputError(f"{what}: motion {i} contains NaN or infinity")
    return out


def pose_features(world: np.ndarray, root: int = 0) -> np.ndarray:
    """Per-frame pose vectors for FPD/FMD: root-relative joint positions with the root joint left out.

    world: (T, J, 3) metres (root included at index ``root``). Returns (T, 3 * (J - 1)) float64 metres,
    joints in index order, xyz interleaved. The paper (after Transflower) uses joint exponential
    maps without normalisation; we only have positions, so a pose is its joint positions relative
    to the root of the same frame. Global translation and facing direction are therefore not part of
    the pose; the root joint itself is dropped because its relative position is always zero.
    """
    w = np.asarray(world, dtype=np.float64)
    if w.ndim != 3 or w.shape[2] != 3 or not 0 <= root < w.shape[1]:
        raise InputError(f"pose_features: expected (T, J, 3) with root < J, got shape {w.shape}, root {root}")
    rel = np.delete(w - w[:, root: root + 1, :], root, axis=1)
    return rel.reshape(w.shape[0], -1)


def movement_features(world: np.ndarray, root: int = 0) -> np.ndarray:
    """Concatenated consecutive poses (p_{i-1}, p_i, p_{i+1}) of one motion for FMD.

    world: (T, J, 3) metres. Returns (T - 2, 9 * (J - 1)) float64 metres (empty when T < 3); windows
    never cross from one motion into another.
    """
    p = pose_features(world, root)
    if p.shape[0] < 3:
        return np.zeros((0, 3 * p.shape[1]))
    return np.concatenate([p[:-2], p[1:-1], p[2:]], axis=1)


def fpd(gen: Motions, real: Motions, root: int = 0) -> float:
    """Fréchet pose distance (m^2) between all frames of the generated and of the real motions.

    gen, real: lists of (T_i, J, 3) metres, frames of all motions pooled; see :func:`pose_features`.
    """
    g = np.concatenate([pose_features(m, root) for m in _motion_list(gen, "FPD generated")])
    r = np.concatenate([pose_features(m, root) for m in _motion_list(real, "FPD real")])
    return frechet_distance(g, r)


def fmd(gen: Motions, real: Motions, root: int = 0) -> float:
    """Fréchet movement distance (m^2) over triples of consecutive poses, pooled over motions.

    gen, real: lists of (T_i, J, 3) metres; see :func:`movement_features`. Unlike FPD it sees the
    temporal order: shuffling frames leaves FPD unchanged but raises FMD.
    """
    g = np.concatenate([movement_features(m, root) for m in _motion_list(gen, "FMD generated")])
    r = np.concatenate([movement_features(m, root) for m in _motion_list(real, "FMD real")])
    return frechet_distance(g, r)


# ---------------------------------------------------------------------------------------------
# Kinetic features (AIST++ / Bailando FID_k, Div_k)
# ---------------------------------------------------------------------------------------------

def _window_sums(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Sums of x[lo[i]..hi[i]] (inclusive, along axis 0) via a cumulative sum; empty windows give 0."""
    c = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)])
    hi_c = np.maximum(hi + 1, lo)
    return c[hi_c] - c[lo]


def kinetic_features(world: np.ndarray, fps: float = RATES.motion_fps, sliding_window: int = 2,
                     up_axis: int = 1) -> np.ndarray:
    """AIST++ / Bailando kinetic features of one motion: (3 * J,) float64, per joint [KE_h, KE_v, EE].

    world: (T, J, 3) metres, T >= 2, axis ``up_axis`` (default y) up. With frame time 1 / fps, for
    every frame i = 1..T-1 the velocity is the mean of the frame-to-frame displacements
    ``p[k] - p[k-1]`` over k in [i - w, i + w] ∩ [1, T-1] divided by the frame time, and the
    acceleration is the mean of ``(p[k+1] - 2 p[k] + p[k-1]) / frame_time^2`` over k in
    [i - w, i + w] ∩ [1, T-2], with w = ``sliding_window`` frames. Then, averaged over i (dividing
    by T - 1):

    - KE_h: squared horizontal speed, (m/s)^2 (no 1/2 and no mass, as in the reference code),
    - KE_v: squared vertical speed, (m/s)^2,
    - EE ("energy expenditure"): the norm of the acceleration, m/s^2 (an empty window adds 0).

    This is fairmotion's ``extract_kinetic_features`` as used by Bailando (72-d for 24 joints),
    vectorised. Bailando computes it on 60 fps positions (``frame_time = 1/60``) of at most 1200
    frames, translated so the root starts at the origin (which changes nothing here), so the global
    root motion is included. At 20 fps the same ``sliding_window = 2`` spans 0.25 s instead of
    0.083 s and the finite differences are coarser, so values are not comparable with published
    AIST++ numbers, only with each other at one frame rate.
    """
    w = np.asarray(world, dtype=np.float64)
    if w.ndim != 3 or w.shape[2] != 3 or w.shape[0] < 2:
        raise InputError(f"kinetic_features: expected (T >= 2, J, 3) positions, got shape {w.shape}")
    if fps <= 0 or sliding_window < 0 or up_axis not in (0, 1, 2):
        raise InputError(f"kinetic_features: bad fps {fps}, sliding_window {sliding_window} or up_axis {up_axis}")
    t = w.shape[0]
    dt = 1.0 / fps
    i = np.arange(1, t)  # frames with a feature value
    disp = np.diff(w, axis=0)  # (T-1, J, 3); row k-1 is p[k] - p[k-1]
    lo = np.maximum(i - sliding_window, 1)
    hi = np.minimum(i + sliding_window, t - 1)
    vel = _window_sums(disp, lo - 1, hi - 1) / ((hi - lo + 1)[:, None, None] * dt)  # (T-1, J, 3) m/s
    horiz = [a for a in range(3) if a != up_axis]
    ke_h = np.sum(vel[:, :, horiz] ** 2, axis=2).mean(axis=0)
    ke_v = (vel[:, :, up_axis] ** 2).mean(axis=0)
    if t >= 3:
        acc = (w[2:] - 2.0 * w[1:-1] + w[:-2]) / dt**2  # (T-2, J, 3); row k-1 is frame k
        hi_a = np.minimum(i + sliding_window, t - 2)
        n_a = np.maximum(hi_a - lo + 1, 0)
        acc_sum = _window_sums(acc, lo - 1, hi_a - 1)
        mean_acc = acc_sum / np.maximum(n_a, 1)[:, None, None]
        ee = np.linalg.norm(mean_acc, axis=2).sum(axis=0) / (t - 1)
    else:
        ee = np.zeros(w.shape[1])
    return np.stack([ke_h, ke_v, ee], axis=1).reshape(-1)


def normalise_features(gen: np.ndarray, real: np.ndarray, mode: Normalise = "real",
                       eps: float = 1e-10) -> tuple[np.ndarray, np.ndarray]:
    """Standardise two feature sets (N, D) and (M, D) with one per-dimension mean and std.

    mode "real" (Bailando's ``normalize(gt, pred)``): the statistics of the real set; "union": those
    of both sets stacked; "none": unchanged. Returns (gen, real) as ``(x - mean) / (std + eps)``
    (population std, ``ddof = 0``, as Bailando).
    """
    g, r = np.asarray(gen, np.float64), np.asarray(real, np.float64)
    if mode == "none":
        return g, r
    if mode == "real":
        ref = r
    elif mode == "union":
        ref = np.concatenate([g, r])
    else:
        raise InputError(f"normalise_features: unknown mode {mode!r} (real, union or none)")
    mean, std = ref.mean(axis=0), ref.std(axis=0)
    return (g - mean) / (std + eps), (r - mean) / (std + eps)


def _kinetic_sets(gen: Motions, real: Motions, fps: float, normalise: Normalise) -> tuple[np.ndarray, np.ndarray]:
    g = np.stack([kinetic_features(m, fps) for m in _motion_list(gen, "kinetic generated")])
    r = np.stack([kinetic_features(m, fps) for m in _motion_list(real, "kinetic real")])
    return normalise_features(g, r, normalise)


def fid_k(gen: Motions, real: Motions, fps: float = RATES.motion_fps, normalise: Normalise = "real") -> float:
    """FID_k: Fréchet distance between the kinetic features of generated and real motions (Bailando).

    gen, real: lists of (T_i, J, 3) metres, one feature vector (3J,) per motion, so each list needs
    at least 2 motions (and many more than 3J for a well-conditioned covariance). Features are first
    standardised with the real set's per-dimension mean and std (Bailando's ``normalize``; pass
    ``normalise="union"`` for the stacked sets or ``"none"``), so the result is unitless.
    """
    g, r = _kinetic_sets(gen, real, fps, normalise)
    return frechet_distance(g, r)


def diversity(features: np.ndarray) -> float:
    """Average Euclidean distance over all pairs i < j of the rows of features (N, D); units of the features.

    Bailando's ``calculate_avg_distance``; N < 2 gives ``nan``.
    """
    f = np.asarray(features, dtype=np.float64)
    if f.ndim != 2:
        raise InputError(f"diversity: expected (N, D) features, got shape {f.shape}")
    n = f.shape[0]
    if n < 2:
        return float("nan")
    sq = np.sum(f**2, axis=1)
    d2 = np.maximum(sq[:, None] + sq[None, :] - 2.0 * (f @ f.T), 0.0)
    iu = np.triu_indices(n, k=1)
    return float(np.sqrt(d2[iu]).mean())


def div_k(gen: Motions, real: Motions, fps: float = RATES.motion_fps, normalise: Normalise = "real") -> float:
    """Div_k as Bailando reports it: :func:`diversity` of the generated kinetic features after
    :func:`normalise_features` with the real set (unitless). Call ``div_k(real, real)`` for the
    real data's own diversity.
    """
    g, _ = _kinetic_sets(gen, real, fps, normalise)
    return diversity(g)


# ---------------------------------------------------------------------------------------------
# Transition jumps
# ---------------------------------------------------------------------------------------------

def per_frame_motion(world: np.ndarray) -> np.ndarray:
    """Largest joint displacement per frame step. world: (T, J, 3) metres -> (T - 1,) metres per frame."""
    w = np.asarray(world, dtype=np.float64)
    if w.ndim != 3 or w.shape[2] != 3:
        raise InputError(f"per_frame_motion: expected (T, J, 3), got shape {w.shape}")
    if w.shape[0] < 2:
        return np.zeros(0)
    return np.linalg.norm(np.diff(w, axis=0), axis=2).max(axis=1)


def max_boundary_jump(world: np.ndarray, boundaries: np.ndarray | Sequence[int]) -> float:
    """Largest joint displacement (metres per frame, max over joints) across segment boundaries.

    world: (T, J, 3) metres; boundaries: frame indices b where a new segment starts, so the step
    from frame b - 1 to frame b is measured. Indices outside 1..T-1 (e.g. 0 or T) are ignored;
    with none left the result is ``nan``. Compare with :func:`per_frame_motion_percentile` of the
    library at the same frame rate.
    """
    steps = per_frame_motion(world)
    b = np.asarray(boundaries, dtype=np.int64).reshape(-1)
    b = b[(b >= 1) & (b <= steps.shape[0])]
    if b.size == 0:
        return float("nan")
    return float(steps[b - 1].max())


def per_frame_motion_percentile(world_list: Motions, q: float = 99.0) -> float:
    """q-th percentile (metres per frame) of :func:`per_frame_motion` pooled over several motions.

    world_list: (T_i, J, 3) metres each, steps never cross from one motion to the next. The
    reference for :func:`max_boundary_jump`: a boundary jump above the real library's 99th
    percentile is larger than all but 1 % of recorded frame steps. No steps at all gives ``nan``.
    """
    if not 0.0 <= q <= 100.0:
        raise InputError(f"per_frame_motion_percentile: q must be in [0, 100], got {q}")
    steps = [per_frame_motion(m) for m in _motion_list(world_list, "per-frame motion")]
    pooled = np.concatenate(steps)
    if pooled.size == 0:
        return float("nan")
    return float(np.percentile(pooled, q))
