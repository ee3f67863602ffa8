"""Import cleaning (engine.motion.cleaning): the floor from foot contacts, glitch repair, impossible motion marked."""

from __future__ import annotations

import numpy as np
import pytest

from engine.errors import InputError
from engine.motion.cleaning import CleanConfig, CleanReport, clean_motion, floor_curve, repair_glitches, stretched_bones

FPS = 20
# a stick figure: pelvis (root), head, and per foot a knee, a heel and a toe
PELVIS, HEAD, L_KNEE, L_HEEL, L_TOE, R_KNEE, R_HEEL, R_TOE = range(8)
FEET = (L_HEEL, L_TOE, R_HEEL, R_TOE)
PARENTS = (-1, PELVIS, PELVIS, L_KNEE, L_KNEE, PELVIS, R_KNEE, R_KNEE)


def standing_body(seconds: float = 30.0, floor: float = 0.08, noise: float = 0.01, drift: float = 0.0,
                  jump_at_s: float | None = None, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(joints (T, 8, 3) root-relative, root (T, 3)) of a body stepping in place on a floor at ``floor``
    metres (rising by ``drift`` metres over the take), heel and toe points with Gaussian noise of
    ``noise`` m and 2 % of frames with a 6-cm downward spike (noisy feet); every second one foot is
    lifted 15 cm for 0.4 s. ``jump_at_s``: the whole body jumps 25 cm for 0.4 s there."""
    rng = np.random.default_rng(seed)
    n = int(seconds * FPS)
    t = np.arange(n) / FPS
    ground = floor + drift * t / seconds
    lift = np.zeros((n, 2))
    for k, start in enumerate(np.arange(0.3, seconds - 0.5, 1.0)):
        i = (t >= start) & (t < start + 0.4)
        lift[i, k % 2] = 0.15 * np.sin(np.pi * (t[i] - start) / 0.4)
    world = np.zeros((n, 8, 3))
    world[:, PELVIS] = np.stack([0.3 * np.sin(0.2 * t), ground + 0.95 + 0.02 * np.sin(2 * np.pi * t), 0 * t], 1)
    world[:, HEAD] = world[:, PELVIS] + [0.0, 0.65, 0.05]
    for side, (knee, heel, toe) in enumerate(((L_KNEE, L_HEEL, L_TOE), (R_KNEE, R_HEEL, R_TOE))):
        x = world[:, PELVIS, 0] + (0.12 if side == 0 else -0.12)
        h = ground + lift[:, side]
        world[:, heel] = np.stack([x, h, -0.05 + 0 * t], 1)
        world[:, toe] = np.stack([x, h, 0.15 + 0 * t], 1)
        world[:, knee] = np.stack([x, ground + 0.5 + 0.5 * lift[:, side], 0.05 + 0 * t], 1)
    feet = list(FEET)
    world[:, feet, 1] += rng.normal(0, noise, (n, 4))
    spikes = rng.random((n, 4)) < 0.02
    world[:, feet, 1] -= 0.06 * spikes
    if jump_at_s is not None:
        i = (t >= jump_at_s) & (t < jump_at_s + 0.4)
        world[i] += np.array([0.0, 0.25, 0.0]) * np.sin(np.pi * (t[i] - jump_at_s) / 0.4)[:, None, None]
    root = world[:, PELVIS].copy()
    return world - root[:, None, :], root


def per_second_floor(world: np.ndarray) -> np.ndarray:
    low = world[:, :, 1].min(axis=1)
    m = low.shape[0] // FPS
    return low[: m * FPS].reshape(m, FPS).min(axis=1)


# ------------------------------------------------------------------------------------- the floor
def test_floor_of_a_body_standing_at_8_cm_with_noisy_feet() -> None:
    joints, root = standing_body(floor=0.08)
    floor, contact = floor_curve(joints + root[:, None, :], FPS)
    assert 0.5 < contact < 1.0  # the lifted feet and the jittering frames are not contacts
    # the median contact height of the lowest of four noisy points: 0.08 m less about one noise sigma
    assert np.median(floor) == pytest.approx(0.08, abs=0.015)
    assert floor.max() - floor.min() < 0.02  # one flat floor, not following the steps or the spikes
    j2, r2, report = clean_motion(joints, root, FPS)
    assert report.floor_offset_m == pytest.approx(float(floor.mean()), abs=1e-9)
    np.testing.assert_allclose(r2[:, 1], root[:, 1] - floor, atol=1e-12)  # only the root height moves
    np.testing.assert_allclose(r2[:, [0, 2]], root[:, [0, 2]], atol=1e-12)
    np.testing.assert_array_equal(j2, joints)
    low = (j2 + r2[:, None, :])[:, :, 1].min(axis=1)
    assert np.median(low) == pytest.approx(0.0, abs=0.015)  # the body now stands at y = 0


def test_a_drifting_floor_is_levelled_and_a_real_jump_kept() -> None:
    """The floor rises 0.4 m over 30 s (as Dance with Melody's do); the body jumps 25 cm at 15 s."""
    joints, root = standing_body(drift=0.4, jump_at_s=15.0)
    before = per_second_floor(joints + root[:, None, :])
    j2, r2, report = clean_motion(joints, root, FPS)
    after = per_second_floor(j2 + r2[:, None, :])
    assert np.percentile(before, 95) - np.percentile(before, 5) > 0.3
    assert np.percentile(after, 95) - np.percentile(after, 5) < 0.06
    assert report.floor_max_m - report.floor_min_m == pytest.approx(0.4, abs=0.05)
    # the jump: the pelvis 25 cm above its height a second before and after
    i = 15 * FPS + 4  # the top of the jump (0.2 s in)
    around = (r2[i - FPS, 1] + r2[i + FPS, 1]) / 2
    assert r2[i, 1] - around == pytest.approx(0.25, abs=0.04)


def test_a_body_that_never_stands_still_gets_one_flat_floor() -> None:
    n = 200
    t = np.arange(n) / FPS
    world = np.zeros((n, 2, 3))
    world[:, 0] = np.stack([2.0 * t, 1.0 + 0 * t, 0 * t], 1)  # both points always moving at 2 m/s
    world[:, 1] = world[:, 0] + [0.0, -0.9, 0.0]
    floor, contact = floor_curve(world, FPS)
    assert contact == 0.0
    np.testing.assert_allclose(floor, 0.1)
    with pytest.raises(InputError):
        floor_curve(world[:, :, :2], FPS)


# ------------------------------------------------------------------------------------- glitches
@pytest.mark.parametrize("parents", [PARENTS, None])
def test_a_spike_is_interpolated(parents: tuple[int, ...] | None) -> None:
    """A joint thrown 0.5 m off its body for two frames (an impossible 10 m/s jump out and back: its
    bone to the pelvis stretched) is put back on the line between its neighbours; nothing else
    changes. Without the skeleton (parents None) any such short excursion is mended."""
    joints, root = standing_body(seconds=10.0, noise=0.0)
    bad = joints.copy()
    bad[100:102, HEAD] += [0.5, 0.0, 0.0]
    if parents is not None:
        stretched = stretched_bones(bad + root[:, None, :], parents)
        assert np.flatnonzero(stretched[:, HEAD]).tolist() == [100, 101]
    j2, r2, fixed, impossible = repair_glitches(bad, root, FPS, parents=parents)
    assert np.flatnonzero(fixed).tolist() == [100, 101] and not impossible.any()
    np.testing.assert_allclose(j2[100:102, HEAD], joints[100:102, HEAD], atol=0.01)
    mask = np.ones(joints.shape[0], bool)
    mask[100:102] = False
    np.testing.assert_allclose(j2[mask], joints[mask], atol=1e-12)
    np.testing.assert_allclose(r2, root, atol=1e-12)
    _, _, report = clean_motion(bad, root, FPS, parents=parents)
    assert report.frames_repaired == 2 and report.bad_spans == ()


def test_a_fast_kick_with_its_bones_intact_is_marked_not_mended() -> None:
    """The whole left leg kicks 0.6 m forward and back in 4 frames (9 m/s, over the 7.5 m/s limit):
    the bones keep their length, so this is motion, too fast, not a lost marker; drawing a line
    through it would invent another motion. It is left as recorded and marked impossible."""
    joints, root = standing_body(seconds=10.0, noise=0.0)
    kick = joints.copy()
    for i, angle in zip(range(100, 105), (0.0, 0.45, 0.9, 0.45, 0.0), strict=True):  # the leg swings about the pelvis
        c, s = np.cos(angle), np.sin(angle)
        turn = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])  # about x: the foot goes forward and up
        kick[i, [L_KNEE, L_HEEL, L_TOE]] = kick[i, [L_KNEE, L_HEEL, L_TOE]] @ turn.T
    steps = np.linalg.norm(np.diff(kick[99:106, L_TOE], axis=0), axis=1)
    assert steps.max() > 7.5 / FPS  # too fast
    assert not stretched_bones(kick + root[:, None, :], PARENTS).any()  # and rigid
    j2, r2, fixed, impossible = repair_glitches(kick, root, FPS, parents=PARENTS)
    assert not fixed.any() and np.flatnonzero(impossible).tolist() == list(range(100, 105))
    np.testing.assert_allclose(j2, kick, atol=1e-12)  # (back from world space: float rounding only)
    _, _, report = clean_motion(kick, root, FPS, parents=PARENTS)
    assert report.bad_spans == ((100, 105),) and report.frames_repaired == 0
    _, _, fixed, _ = repair_glitches(kick, root, FPS, parents=None)
    assert fixed.any()  # without the skeleton's bones the kick would have been taken for a glitch


def test_a_teleport_and_a_sustained_burst_are_marked_not_repaired() -> None:
    joints, root = standing_body(seconds=20.0, noise=0.0)
    tele = root.copy()
    tele[150:, 0] += 1.0  # the root jumps 1 m and stays: no line between good frames mends that
    j2, r2, report = clean_motion(joints, tele, FPS)
    assert report.frames_repaired == 0
    assert report.bad_spans == ((149, 151),)
    np.testing.assert_allclose(r2[:, 0], tele[:, 0], atol=1e-12)  # left as recorded
    burst = root.copy()
    burst[200:, 0] += np.minimum(np.arange(root.shape[0] - 200), 20) * (5.0 / FPS)  # 5 m/s for 1 s
    _, _, report = clean_motion(joints, burst, FPS)
    assert report.frames_repaired == 0 and len(report.bad_spans) == 1
    a, b = report.bad_spans[0]
    assert a <= 200 and b >= 221 and report.bad_frames == b - a
    mask = report.bad_mask(root.shape[0])
    assert mask.sum() == report.bad_frames and mask[a] and not mask[b]


def test_report_round_trip_and_config_checks() -> None:
    r = CleanReport(0.1, 0.05, 0.2, 3, ((5, 9), (20, 22)), clips_left_out=4, contact_share=0.7)
    assert CleanReport.from_dict(r.to_dict()) == r and r.bad_frames == 6
    with pytest.raises(InputError):
        CleanConfig(joint_speed_max=0.0)
    with pytest.raises(InputError):
        CleanConfig(max_repair_s=-1.0)


def test_limits_per_family_and_the_check_on_the_rig() -> None:
    """A wrist at 12 m/s is a street move and an impossible ballroom one; too_fast finds the frames."""
    from engine.choreography.library import clean_config_for
    from engine.motion.canonical import CANONICAL_SKELETON
    from engine.motion.cleaning import DEFAULT_CLEAN, too_fast

    ballroom, street = clean_config_for("tango", "dance-with-melody"), clean_config_for("krump", "aist++")
    assert ballroom.distal_speed_max == 10.0 and street == DEFAULT_CLEAN
    assert clean_config_for(None, "bvh") == DEFAULT_CLEAN
    fps = 20
    w = np.zeros((40, CANONICAL_SKELETON.n_joints, 3))
    wrist = CANONICAL_SKELETON.index("left_wrist")
    w[20:, wrist, 0] = 12.0 / fps  # one step of 12 m/s between frames 19 and 20
    parents = CANONICAL_SKELETON.parents
    assert np.flatnonzero(too_fast(w, fps, ballroom, parents)).tolist() == [19, 20]
    assert not too_fast(w, fps, street, parents).any()
    w[30:, CANONICAL_SKELETON.root, 2] = 9.0 / fps  # the root (and everything with it) at 9 m/s: impossible for both
    assert too_fast(w, fps, street, parents)[[29, 30]].all()
