"""Known-answer tests of engine.evaluation.metrics on hand-made beats, Gaussians and motions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from engine.errors import InputError
from engine.evaluation.metrics import (
    beat_align_score,
    beat_alignment,
    div_k,
    diversity,
    fid_k,
    fmd,
    fpd,
    frechet_distance,
    frechet_from_stats,
    kinetic_features,
    max_boundary_jump,
    movement_features,
    normalise_features,
    per_frame_motion,
    per_frame_motion_percentile,
    pose_features,
)

# ----------------------------------------------------------------------------- beat alignment


def test_identical_beats_score_zero_and_bas_one() -> None:
    beats = np.array([0.5, 1.0, 1.5, 2.0])
    assert beat_alignment(beats, beats) == (0.0, 0.0)
    assert beat_align_score(beats, beats) == pytest.approx(1.0)


def test_offset_beats_give_exact_squared_frames() -> None:
    music = np.array([0.5, 1.0, 1.5, 2.0])
    motion = music + 0.05  # 3 frames at 60 fps, 1 frame at 20 fps, 50 ms
    m2a, a2m = beat_alignment(motion, music)
    assert m2a == pytest.approx(9.0) and a2m == pytest.approx(9.0)
    assert beat_alignment(motion, music, fps=20) == pytest.approx((1.0, 1.0))
    assert beat_alignment(motion, music, fps=1000) == pytest.approx((2500.0, 2500.0))


def test_asymmetric_beat_alignment() -> None:
    music = np.array([0.0, 0.5, 1.0, 1.5, 2.0])
    motion = np.array([1.0])  # one motion beat exactly on a music beat
    m2a, a2m = beat_alignment(motion, music, fps=60)
    assert m2a == 0.0
    # music beats are 1.0, 0.5, 0, 0.5, 1.0 s from the motion beat -> 60, 30, 0, 30, 60 frames
    assert a2m == pytest.approx((3600 + 900 + 0 + 900 + 3600) / 5)

    music2 = np.array([1.0])
    motion2 = np.array([0.9, 1.0, 1.3])  # 6, 0, 18 frames from the music beat; it has one at 0
    m2a2, a2m2 = beat_alignment(motion2, music2)
    assert m2a2 == pytest.approx((36 + 0 + 324) / 3)
    assert a2m2 == 0.0


def test_beat_alignment_unsorted_and_nearest_on_either_side() -> None:
    music = np.array([2.0, 0.0, 1.0])
    motion = np.array([0.6, 0.3])  # nearest: 1.0 (0.4 s) and 0.0 (0.3 s)
    m2a, _ = beat_alignment(motion, music, fps=10)
    assert m2a == pytest.approx((16 + 9) / 2)


def test_beat_alignment_empty_is_nan() -> None:
    beats = np.array([0.5, 1.0])
    for a, b in [([], beats), (beats, []), ([], [])]:
        m2a, a2m = beat_alignment(np.asarray(a, float), np.asarray(b, float))
        assert math.isnan(m2a) and math.isnan(a2m)


def test_beat_alignment_rejects_nan() -> None:
    with pytest.raises(InputError):
        beat_alignment(np.array([np.nan]), np.array([1.0]))


def test_bas_at_one_sigma_is_exp_minus_half() -> None:
    music = np.array([1.0, 2.0, 3.0])
    motion = music + 3.0 / 60.0  # d = sigma = 3 frames at 60 fps = 0.05 s
    assert beat_align_score(motion, music) == pytest.approx(math.exp(-0.5))
    # same width expressed in 20 fps frames
    assert beat_align_score(motion, music, sigma_frames=1.0, fps=20.0) == pytest.approx(math.exp(-0.5))


def test_bas_means_over_music_beats_only() -> None:
    music = np.array([1.0, 2.0])
    motion = np.array([1.0, 1.5, 1.7, 3.3])  # extra motion beats do not count; 2.0 is 0.3 s from 1.7
    expected = (1.0 + math.exp(-(0.3**2) / (2 * 0.05**2))) / 2
    assert beat_align_score(motion, music) == pytest.approx(expected)


def test_bas_edge_cases() -> None:
    assert math.isnan(beat_align_score(np.array([1.0]), np.zeros(0)))
    assert beat_align_score(np.zeros(0), np.array([1.0])) == 0.0
    with pytest.raises(InputError):
        beat_align_score(np.array([1.0]), np.array([1.0]), sigma_frames=0.0)


# ----------------------------------------------------------------------------- Fréchet distances


def _samples_with_stats(rng: np.random.Generator, n: int, mu: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """n samples whose sample mean and unbiased sample covariance are exactly mu and cov."""
    x = rng.standard_normal((n, mu.shape[0]))
    x -= x.mean(axis=0)
    chol_x = np.linalg.cholesky(np.cov(x, rowvar=False))
    white = x @ np.linalg.inv(chol_x).T
    return white @ np.linalg.cholesky(cov).T + mu


def _sqrt_psd(a: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(a)
    return (v * np.sqrt(np.clip(w, 0, None))) @ v.T


def _closed_form(mu1: np.ndarray, c1: np.ndarray, mu2: np.ndarray, c2: np.ndarray) -> float:
    """|mu1-mu2|^2 + tr(C1 + C2 - 2 (C1^1/2 C2 C1^1/2)^1/2), via symmetric eigen-decompositions."""
    r1 = _sqrt_psd(c1)
    return float(np.sum((mu1 - mu2) ** 2) + np.trace(c1 + c2 - 2 * _sqrt_psd(r1 @ c2 @ r1)))


def test_frechet_of_identical_samples_is_zero() -> None:
    rng = np.random.default_rng(0)
    x = rng.standard_normal((500, 6))
    assert frechet_distance(x, x) == pytest.approx(0.0, abs=1e-8)


def test_frechet_matches_closed_form() -> None:
    rng = np.random.default_rng(1)
    d = 4
    a1, a2 = rng.standard_normal((d, d)), rng.standard_normal((d, d))
    c1, c2 = a1 @ a1.T + 0.1 * np.eye(d), a2 @ a2.T + 0.1 * np.eye(d)
    mu1, mu2 = rng.standard_normal(d), rng.standard_normal(d)
    want = _closed_form(mu1, c1, mu2, c2)
    assert frechet_from_stats(mu1, c1, mu2, c2) == pytest.approx(want, rel=1e-8)
    a = _samples_with_stats(rng, 300, mu1, c1)
    b = _samples_with_stats(rng, 200, mu2, c2)
    assert frechet_distance(a, b) == pytest.approx(want, rel=1e-8)


def test_frechet_one_dimensional_and_diagonal() -> None:
    # 1-D: (m1 - m2)^2 + (s1 - s2)^2
    assert frechet_from_stats(np.array([1.0]), np.array([[4.0]]), np.array([3.0]), np.array([[1.0]])) == \
        pytest.approx(4.0 + 1.0)
    # commuting diagonal covariances: sum of (sqrt(v1) - sqrt(v2))^2
    v1, v2 = np.array([1.0, 4.0, 9.0]), np.array([4.0, 4.0, 1.0])
    assert frechet_from_stats(np.zeros(3), np.diag(v1), np.zeros(3), np.diag(v2)) == pytest.approx(1 + 0 + 4)


def test_frechet_singular_covariance_is_finite() -> None:
    rng = np.random.default_rng(2)
    x = rng.standard_normal((50, 3))
    x = np.concatenate([x, np.zeros((50, 1))], axis=1)  # one zero-variance dimension
    y = x + np.array([1.0, 0.0, 0.0, 0.0])
    assert frechet_distance(x, x) == pytest.approx(0.0, abs=1e-5)
    assert frechet_distance(x, y) == pytest.approx(1.0, abs=1e-4)


def test_frechet_input_errors() -> None:
    with pytest.raises(InputError):
        frechet_distance(np.zeros((1, 3)), np.zeros((5, 3)))
    with pytest.raises(InputError):
        frechet_distance(np.zeros((5, 3)), np.zeros((5, 4)))


# ----------------------------------------------------------------------------- FPD / FMD


def _smooth_motion(rng: np.random.Generator, t: int, j: int) -> np.ndarray:
    """(t, j, 3) metres: each coordinate a sum of slow random sinusoids, plus a moving root."""
    time = np.arange(t)[:, None, None] / 20.0
    out = np.zeros((t, j, 3))
    for _ in range(3):
        freq = rng.uniform(0.3, 2.0, size=(1, j, 3))
        phase = rng.uniform(0, 2 * np.pi, size=(1, j, 3))
        out += 0.2 * np.sin(2 * np.pi * freq * time + phase)
    out[:, 0] += np.array([0.5, 0.0, 0.0]) * time[:, 0]  # root walks along x
    return out


def test_pose_features_are_root_relative() -> None:
    rng = np.random.default_rng(3)
    w = rng.standard_normal((5, 4, 3))
    p = pose_features(w)
    assert p.shape == (5, 9)
    np.testing.assert_allclose(p.reshape(5, 3, 3), w[:, 1:] - w[:, :1])
    np.testing.assert_allclose(pose_features(w + np.array([3.0, 1.0, -2.0])), p)
    m = movement_features(w)
    assert m.shape == (3, 27)
    np.testing.assert_allclose(m[0], np.concatenate([p[0], p[1], p[2]]))


def test_fpd_and_fmd_of_identical_sets_are_zero() -> None:
    rng = np.random.default_rng(4)
    motions = [_smooth_motion(rng, 400, 4) for _ in range(3)]
    assert fpd(motions, motions) == pytest.approx(0.0, abs=1e-8)
    assert fmd(motions, motions) == pytest.approx(0.0, abs=1e-8)


def test_shuffled_frames_keep_fpd_but_raise_fmd() -> None:
    rng = np.random.default_rng(5)
    real = _smooth_motion(rng, 3000, 4)
    shuffled = real[rng.permutation(real.shape[0])]
    assert fpd([shuffled], [real]) == pytest.approx(0.0, abs=1e-8)
    f = fmd([shuffled], [real])
    assert f > 0.1
    assert f > 1e6 * max(fpd([shuffled], [real]), 1e-12)


def test_fpd_sees_a_pose_offset() -> None:
    rng = np.random.default_rng(6)
    real = _smooth_motion(rng, 1000, 3)
    gen = real.copy()
    gen[:, 1] += np.array([0.1, 0.0, 0.0])  # one joint moved 10 cm relative to the root
    assert fpd(gen, real) == pytest.approx(0.01, rel=1e-6)
    assert fmd(gen, real) == pytest.approx(0.03, rel=1e-6)  # the offset appears in all three poses


def test_motion_list_validation() -> None:
    with pytest.raises(InputError):
        fpd([], [np.zeros((5, 3, 3))])
    with pytest.raises(InputError):
        fpd([np.zeros((5, 3, 3))], [np.zeros((5, 4, 3))])
    with pytest.raises(InputError):
        fpd([np.zeros((5, 3))], [np.zeros((5, 3, 3))])


# ----------------------------------------------------------------------------- kinetic features


def _kinetic_reference(pos: np.ndarray, fps: float, w: int = 2) -> np.ndarray:
    """Loop transcription of fairmotion/Bailando's KineticFeatures (y up) for comparison."""
    ft = 1.0 / fps
    t, nj, _ = pos.shape
    out = []
    for j in range(nj):
        kh = kv = ee = 0.0
        for i in range(1, t):
            v = np.zeros(3)
            n = 0
            for k in range(i - w, i + w + 1):
                if k - 1 < 0 or k >= t:
                    continue
                v += pos[k, j] - pos[k - 1, j]
                n += 1
            v = v / (n * ft)
            kh += v[0] ** 2 + v[2] ** 2
            kv += v[1] ** 2
            a = np.zeros(3)
            n = 0
            for k in range(i - w, i + w + 1):
                if k - 1 < 0 or k + 1 >= t:
                    continue
                a += ((pos[k + 1, j] - pos[k, j]) / ft - (pos[k, j] - pos[k - 1, j]) / ft) / ft
                n += 1
            ee += float(np.linalg.norm(a / n)) if n else 0.0
        out += [kh / (t - 1), kv / (t - 1), ee / (t - 1)]
    return np.array(out)


def test_kinetic_features_of_static_pose_are_zero() -> None:
    rng = np.random.default_rng(7)
    pose = rng.standard_normal((1, 5, 3))
    f = kinetic_features(np.repeat(pose, 30, axis=0), fps=20)
    assert f.shape == (15,)
    np.testing.assert_allclose(f, 0.0, atol=1e-12)


def test_kinetic_features_of_constant_velocity() -> None:
    fps = 20.0
    t = np.arange(40)[:, None, None] / fps
    vel = np.array([[[1.0, 2.0, 0.5]], [[0.0, -1.0, 0.0]]])  # (2 joints, 3) m/s
    world = np.zeros((40, 2, 3)) + vel[None, :, 0, :] * t
    f = kinetic_features(world, fps=fps).reshape(2, 3)
    # joint 0: horizontal speed^2 = 1 + 0.25, vertical^2 = 4, no acceleration
    np.testing.assert_allclose(f[0], [1.25, 4.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(f[1], [0.0, 1.0, 0.0], atol=1e-9)


def test_kinetic_features_of_constant_acceleration() -> None:
    fps = 20.0
    t = np.arange(30) / fps
    world = np.zeros((30, 1, 3))
    world[:, 0, 1] = 0.5 * 3.0 * t**2  # 3 m/s^2 upwards
    f = kinetic_features(world, fps=fps)
    assert f[2] == pytest.approx(3.0)
    assert f[0] == pytest.approx(0.0, abs=1e-12)


def test_kinetic_features_match_reference_loops() -> None:
    rng = np.random.default_rng(8)
    for t in (2, 3, 4, 7, 25):
        world = rng.standard_normal((t, 3, 3)) * 0.1
        for w in (0, 1, 2):
            np.testing.assert_allclose(kinetic_features(world, fps=60, sliding_window=w),
                                       _kinetic_reference(world, 60, w), rtol=1e-10, atol=1e-10)


def test_kinetic_features_reject_short_motion() -> None:
    with pytest.raises(InputError):
        kinetic_features(np.zeros((1, 3, 3)))


def test_fid_k_of_a_set_with_itself_is_zero() -> None:
    rng = np.random.default_rng(9)
    motions = [_smooth_motion(rng, 80, 3) * rng.uniform(0.5, 2.0) for _ in range(40)]
    assert fid_k(motions, motions) == pytest.approx(0.0, abs=1e-6)
    faster = [m * 2.0 for m in motions]
    assert fid_k(faster, motions) > 1.0


def test_normalise_features_modes() -> None:
    rng = np.random.default_rng(10)
    g, r = rng.standard_normal((20, 3)) + 5.0, rng.standard_normal((30, 3)) * 2.0
    gn, rn = normalise_features(g, r, "real")
    np.testing.assert_allclose(rn.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(rn.std(axis=0), 1.0, rtol=1e-8)
    gu, ru = normalise_features(g, r, "union")
    both = np.concatenate([gu, ru])
    np.testing.assert_allclose(both.mean(axis=0), 0.0, atol=1e-12)
    gg, rr = normalise_features(g, r, "none")
    np.testing.assert_array_equal(gg, g)
    with pytest.raises(InputError):
        normalise_features(g, r, "bad")  # type: ignore[arg-type]


def test_diversity() -> None:
    assert diversity(np.ones((5, 4))) == 0.0
    f = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]])  # distances 3, 4, 5
    assert diversity(f) == pytest.approx(4.0)
    assert math.isnan(diversity(np.ones((1, 4))))
    rng = np.random.default_rng(11)
    motion = _smooth_motion(rng, 60, 3)
    others = [_smooth_motion(rng, 60, 3) for _ in range(10)]
    assert div_k([motion] * 4, others) == pytest.approx(0.0, abs=1e-6)
    assert div_k(others, others) > 0.0


# ----------------------------------------------------------------------------- boundary jumps


def test_max_boundary_jump_on_a_constructed_jump() -> None:
    world = np.zeros((20, 3, 3))
    world[:, :, 0] = np.arange(20)[:, None] * 0.01  # 1 cm per frame everywhere
    world[10:, 2, 1] += 0.3  # joint 2 jumps up 30 cm between frames 9 and 10
    steps = per_frame_motion(world)
    assert steps.shape == (19,)
    assert max_boundary_jump(world, [10]) == pytest.approx(math.hypot(0.3, 0.01))
    assert max_boundary_jump(world, [5]) == pytest.approx(0.01)
    assert max_boundary_jump(world, [0, 5, 10, 20]) == pytest.approx(math.hypot(0.3, 0.01))
    assert math.isnan(max_boundary_jump(world, [0, 20]))
    assert math.isnan(max_boundary_jump(world, []))


def test_per_frame_motion_percentile() -> None:
    a = np.zeros((101, 2, 3))
    a[:, 0, 0] = np.cumsum(np.r_[0.0, np.linspace(0.01, 1.0, 100)])  # steps 0.01 .. 1.00 m
    b = np.zeros((1, 2, 3))  # a single frame adds no steps
    assert per_frame_motion_percentile([a, b], q=100) == pytest.approx(1.0)
    assert per_frame_motion_percentile([a], q=0) == pytest.approx(0.01)
    assert per_frame_motion_percentile([a], q=50) == pytest.approx(np.percentile(np.linspace(0.01, 1.0, 100), 50))
    # steps never cross motions: two static motions far apart have zero motion
    far = [np.zeros((5, 2, 3)), np.ones((5, 2, 3)) * 10]
    assert per_frame_motion_percentile(far) == 0.0
    assert math.isnan(per_frame_motion_percentile([b]))


def test_retrieval_gives_ties_to_chance_not_to_the_model() -> None:
    """A collapsed S_d (every motion window at one point) is as good as a random ranking, not perfect."""
    from engine.evaluation.heldout import retrieval

    rng = np.random.default_rng(0)
    s_m = rng.normal(size=(200, 8))
    collapsed = retrieval(s_m, np.zeros((200, 8)), np.random.default_rng(1))
    assert collapsed["model"]["recall@1"] == 0.0 and collapsed["model"]["median_rank"] == pytest.approx(100.5)
    exact = retrieval(s_m, s_m.copy(), np.random.default_rng(1))  # S_d = S_m: the own window is nearest
    assert exact["model"]["recall@1"] == 1.0


def test_warped_alignment_compares_the_variants_on_the_same_clips(monkeypatch) -> None:
    """A warp that freezes a clip (no motion beat) drops that clip from every variant's mean, not only its own,
    so it cannot win by leaving out its worst clip."""
    import engine.evaluation.heldout as H
    from engine.config import RATES
    from engine.music.features import MotionBeatConfig

    w_frames, fps = RATES.window_frames, RATES.motion_fps
    t = np.arange(2 * w_frames) / fps
    world = np.zeros((2 * w_frames, 4, 3))
    world[:, 1:, 0] = 0.3 * np.sin(2 * np.pi * t / 0.5)[:, None]  # speed minima every 0.5 s
    world[:, 1:, 1] = [0.5, 1.0, 1.5]

    class Lib:
        rates, beat_config = RATES, MotionBeatConfig()

        def clip_mel(self, c):
            return np.zeros((2 * w_frames * RATES.mel_per_motion, RATES.n_mels))

        def clip_motion(self, c):
            return world, np.zeros((2 * w_frames, 3))

        def clip_music_beats(self, c):  # clip 2's beats half a beat off its motion: its worst
            return np.arange(0.25, 8.0, 0.5) + (0.25 if c == 2 else 0.0)

    class Bundle:
        def music_density(self, m):
            return np.ones((len(m), w_frames))

        def motion_density(self, j, r):
            return np.ones((len(j), 2 * w_frames))

    calls = []

    def dtw(target, dens):  # warped (first call per clip) freezes clip 2; flat plays every clip straight
        c, variant = divmod(len(calls), 2)
        calls.append(1)
        pos = np.full(w_frames, 10.0) if (c == 2 and variant == 0) else w_frames // 2 + np.arange(w_frames, dtype=float)
        return None, None, None, pos[None]

    monkeypatch.setattr(H, "subsequence_dtw_batch", dtw)
    out = H.warped_alignment(Lib(), Bundle(), np.array([0, 1, 2]))  # type: ignore[arg-type]
    assert out["n"] == 2 and out["skipped"] == 1
    assert out["motion2audio_warped"] == pytest.approx(out["motion2audio_unwarped"])  # the same two clips


def test_period_hits_need_a_rhythm_not_the_edge_of_the_lag_range() -> None:
    """A curve without rhythm falls off from lag 0: its autocorrelation's largest value in 0.25-1.6 s is at
    0.25 s, half of a 120-BPM period. Only a peak inside the range counts."""
    from engine.evaluation.heldout import _period_hits

    fps, n = 20, 160
    rng = np.random.default_rng(0)
    smooth = np.convolve(rng.normal(size=n + 40), np.ones(20) / 20, mode="valid")[:n]
    ramp = np.linspace(0.0, 1.0, n)
    periods = np.array([0.5, 0.5])
    assert _period_hits(np.stack([smooth, ramp]), periods, fps) == 0.0
    t = np.arange(n) / fps
    beat = np.cos(2 * np.pi * t / 0.5) + 0.1 * rng.normal(size=n)  # a real 120-BPM rhythm
    assert _period_hits(beat[None], np.array([0.5]), fps) == 1.0
    assert _period_hits(beat[None], np.array([0.75]), fps) == 0.0  # at 80 BPM it is the wrong period
