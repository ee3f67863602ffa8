"""Known-answer tests of the character metrics (engine/evaluation: character, dance_eval) on hand-made motion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from engine.errors import InputError
from engine.evaluation.character import (
    BeatRms,
    ContactConfig,
    beat_rms,
    floor_heights,
    floor_spread,
    foot_joints,
    foot_skating,
    jump_stats,
    per_second_speed,
    pool_beat_rms,
    rate_shares,
    root_relative_speed,
    speed_stats,
    time_map_steps,
)
from engine.evaluation.dance_eval import (
    Piece,
    character_row,
    charted_beat_rms,
    genre_shares,
    genre_switches,
    genre_switches_per_min,
    piece_character,
    relative_to,
    style_shares,
)
from engine.motion.skeleton import DWM_SKELETON, Skeleton
from engine.motion.smpl import COCO_PELVIS_SKELETON, SMPL_SKELETON

FPS = 20
F = 20  # output frames per node


def constant_map(rate: float, nodes: int, start: float = 40.0) -> np.ndarray:
    """(nodes, F) source positions of one candidate played at a constant rate across its nodes."""
    return (start + rate * np.arange(nodes * F)).reshape(nodes, F)


# ----------------------------------------------------------------------------- time map


@pytest.mark.parametrize(("rate", "slow", "fast"), [(1.0, 0.0, 0.0), (0.5, 1.0, 0.0), (2.0, 0.0, 1.0),
                                                    (0.55, 1.0, 0.0), (1.9, 0.0, 1.0), (0.6, 0.0, 0.0)])
def test_constant_rate_time_map_gives_known_shares(rate: float, slow: float, fast: float) -> None:
    steps = time_map_steps(constant_map(rate, 3), [False, True, True])
    assert steps.shape == (3 * F - 1,)
    np.testing.assert_allclose(steps, rate)
    assert rate_shares(steps) == (slow, fast)


def test_alternating_rates_give_half_and_half() -> None:
    pos = np.concatenate([[0.0], np.cumsum(np.tile([0.5, 2.0], 2 * F))])[: 2 * F].reshape(2, F)
    slow, fast = rate_shares(time_map_steps(pos, [False, True]))
    assert slow == pytest.approx(20 / 39) and fast == pytest.approx(19 / 39)


def test_node_boundaries_count_only_when_continuous() -> None:
    # node 1 switches to another clip (its positions restart at 40): no step into its first frame;
    # node 2 continues node 1 (at rate 2): that step counts
    pos = np.stack([constant_map(1.0, 1)[0], 40.0 + 2.0 * np.arange(F), 40.0 + 2.0 * np.arange(F, 2 * F)])
    steps = time_map_steps(pos, [False, False, True])
    assert steps.shape == (3 * (F - 1) + 1,)
    np.testing.assert_allclose(steps, [1.0] * (F - 1) + [2.0] * (2 * F - 1))
    # flagging node 1 as continuous would add the step 59 -> 40 (a backwards jump)
    assert time_map_steps(pos, [False, True, True]).min() == pytest.approx(40.0 - 59.0)


def test_cut_dance_counts_only_its_frames() -> None:
    pos = constant_map(1.0, 2)
    assert time_map_steps(pos, [False, True], n_frames=25).shape == (24,)
    assert time_map_steps(pos, [False, False], n_frames=25).shape == (23,)
    assert time_map_steps(pos, [False, True], n_frames=1).shape == (0,)
    assert all(math.isnan(x) for x in rate_shares(np.zeros(0)))


def test_time_map_rejects_bad_shapes() -> None:
    with pytest.raises(InputError):
        time_map_steps(np.zeros(20), [False])
    with pytest.raises(InputError):
        time_map_steps(np.zeros((2, 20)), [False])


# ----------------------------------------------------------------------------- speed


def body(t: int, j: int = 4) -> np.ndarray:
    """(t, j, 3) a rigid body: joint i at (i * 0.1, 1.0, 0) around a root at joint 0."""
    w = np.zeros((t, j, 3))
    w[:, :, 0] = np.arange(j) * 0.1
    w[:, :, 1] = 1.0
    return w


def test_root_travel_alone_has_no_root_relative_speed() -> None:
    w = body(30)
    w += (np.arange(30) * 0.07)[:, None, None] * np.array([1.0, 0.0, 0.5])  # the whole body travels
    np.testing.assert_allclose(root_relative_speed(w, 0, FPS), 0.0, atol=1e-12)


def test_one_joint_moving_at_known_speed() -> None:
    w = body(30, j=5)
    w[:, 3, 2] += np.arange(30) * 0.05  # 0.05 m per frame = 1 m/s, one of the 4 non-root joints
    v = root_relative_speed(w, 0, FPS)
    assert v.shape == (29,)
    np.testing.assert_allclose(v, 0.25)
    mean, cv = speed_stats(w, 0, FPS)
    assert mean == pytest.approx(0.25) and cv == pytest.approx(0.0, abs=1e-9)


def test_stop_and_go_has_cv_one() -> None:
    w = body(41, j=2)
    steps = np.tile([0.0, 0.1], 20)  # still, 2 m/s, still, 2 m/s ...
    w[1:, 1, 0] += np.cumsum(steps)
    mean, cv = speed_stats(w, 0, FPS)
    assert mean == pytest.approx(1.0) and cv == pytest.approx(1.0)
    still = body(10)
    assert math.isnan(speed_stats(still, 0, FPS)[1])


# ----------------------------------------------------------------------------- floor


def test_body_on_one_floor_has_no_spread() -> None:
    w = body(100)
    w[:, :, 1] = np.linspace(0.1, 1.7, 4)  # lowest joint at y = 0.1 in every frame
    w[::7, 2, 1] = 0.5  # a joint moving above the floor does not change it
    np.testing.assert_allclose(floor_heights(w, FPS), 0.1)
    assert floor_spread(w, FPS) == pytest.approx(0.0)


def test_two_floors_spread_by_their_difference() -> None:
    w = body(20 * 40)
    w[:, :, 1] = np.linspace(0.1, 1.7, 4)
    w[20 * 20:, :, 1] += 0.25  # the second half of the dance is 0.25 m higher
    w[5:15, 0, 1] += 0.3  # lifting the lowest joint for half a second: another joint is not lower
    h = floor_heights(w, FPS)
    assert h.shape == (40,)
    assert floor_spread(w, FPS) == pytest.approx(0.25)
    assert math.isnan(floor_spread(w[:10], FPS))


def test_floor_is_the_lowest_joint_in_the_whole_second() -> None:
    w = body(40)
    w[:, :, 1] = 1.0
    w[3, 1, 1] = 0.02  # one frame touching lower in the first second
    np.testing.assert_allclose(floor_heights(w, FPS), [0.02, 1.0])


# ----------------------------------------------------------------------------- foot skating

def feet_motion(t: int, slide_speed: float, height: float = 0.0) -> np.ndarray:
    """(t, 3, 3): root at 1 m, a planted foot (joint 1) at the floor, and foot 2 sliding along x at
    slide_speed m/s, ``height`` above the floor."""
    w = np.zeros((t, 3, 3))
    w[:, 0, 1] = 1.0
    w[:, 1, 2] = 0.3
    w[:, 2, 0] = np.arange(t) * slide_speed / FPS
    w[:, 2, 1] = height
    return w


def test_sliding_foot_in_contact_at_known_speed() -> None:
    w = feet_motion(60, 0.3)
    s = foot_skating(w, [2], FPS)
    assert s.contact_speed == pytest.approx(0.3) and s.skate_share == 0.0 and s.contact_share == 1.0
    assert s.contacts == 60
    fast = foot_skating(feet_motion(60, 0.8), [2], FPS)
    assert fast.contact_speed == pytest.approx(0.8) and fast.skate_share == 1.0
    both = foot_skating(feet_motion(60, 0.8), [1, 2], FPS)  # with the planted foot: half the contacts skate
    assert both.contact_speed == pytest.approx(0.4) and both.skate_share == pytest.approx(0.5)


def test_foot_in_the_air_or_moving_up_is_not_in_contact() -> None:
    lifted = foot_skating(feet_motion(60, 0.8, height=0.2), [1, 2], FPS)
    assert lifted.contact_speed == pytest.approx(0.0) and lifted.contact_share == pytest.approx(0.5)
    w = feet_motion(60, 0.8)
    w[:, 2, 1] = 0.015 * np.array([0, 1, 2, 3, 2, 1] * 10)  # bobbing 1.5 cm per frame (0.3 m/s), below 5 cm
    bob = foot_skating(w, [2], FPS)
    assert bob.contacts == 19  # only the turning points (central differences 0): 9 at the bottom, 10 at the top
    w[:, 2, 1] = 0.015 * np.array([0, 1, 2, 1] * 15)  # turning points are where it stops moving
    assert foot_skating(w, [2], FPS).contacts == 29
    up = feet_motion(60, 0.8)
    up[:, 2, 1] = 0.2 + 0.015 * np.arange(60)  # rising from 0.2 m: never near the planted foot's floor
    planted = foot_skating(up, [1, 2], FPS)  # only the planted foot's 60 frames are contacts
    assert planted.contacts == 60 and planted.contact_speed == 0.0
    alone = foot_skating(up, [2], FPS)  # its own local floor, but moving up at 0.3 m/s
    assert alone.contacts == 0 and math.isnan(alone.contact_speed) and math.isnan(alone.skate_share)


def test_contact_uses_the_local_floor() -> None:
    w = feet_motion(200, 0.3)
    w[100:, :, 1] += 0.3  # the floor steps up by 0.3 m after 5 s (a clip with another floor)
    s = foot_skating(w, [1, 2], FPS)
    assert s.contact_share > 0.9  # one floor per dance would lose the second half
    assert foot_skating(w, [1, 2], FPS, ContactConfig(height_m=0.01)).contacts <= s.contacts
    with pytest.raises(InputError):
        ContactConfig(height_m=0.0)


def test_foot_joints_per_skeleton() -> None:
    names = lambda sk: [sk.joint_names[i] for i in foot_joints(sk)]  # noqa: E731
    assert names(DWM_SKELETON) == ["left_heel", "left_toe", "right_heel", "right_toe"]
    assert names(SMPL_SKELETON) == ["left_ankle", "left_toe", "right_ankle", "right_toe"]
    assert names(COCO_PELVIS_SKELETON) == ["left_ankle", "right_ankle"]
    other = Skeleton("other", ("hips", "left_ankle", "left_toe", "right_heel", "right_toe"), (-1, 0, 1, 0, 3))
    assert names(other) == ["left_ankle", "left_toe", "right_heel", "right_toe"]
    with pytest.raises(InputError):
        foot_joints(Skeleton("blob", ("a", "b"), (-1, 0)))


# ----------------------------------------------------------------------------- jumps


def test_jump_stats_of_one_teleport() -> None:
    w = body(2001)
    w[1000:, 2, 1] += 0.8  # one joint jumps 0.8 m once in 2000 steps, otherwise still
    p999, mx = jump_stats(w)
    assert mx == pytest.approx(0.8)
    assert p999 == pytest.approx(np.percentile(np.r_[np.zeros(1999), 0.8], 99.9))
    assert p999 < 0.8
    assert all(math.isnan(x) for x in jump_stats(w[:1]))


def test_a_real_dances_glitch_that_cleaning_found_is_no_jump_reference() -> None:
    """The library leaves out clips touching frames the cleaning marks impossible, so the engine never dances
    them: the real reference's jumps leave out the steps into and out of those frames too."""
    from engine.evaluation.dance_eval import Piece, piece_jumps

    w = body(2001)
    w[1000, 2, 1] += 0.8  # a one-frame glitch: out and back
    bad = np.zeros(2001, bool)
    bad[1000] = True
    whole = piece_jumps(Piece("real", w, np.zeros(0), np.zeros(0, np.int64)))
    clean = piece_jumps(Piece("real", w, np.zeros(0), np.zeros(0, np.int64), impossible=bad))
    assert whole.size == 2000 and whole.max() == pytest.approx(0.8)
    assert clean.size == 1998 and clean.max() == pytest.approx(0.0)


# ----------------------------------------------------------------------------- beat RMS


def test_beats_on_the_grid_score_zero_and_the_off_beat_sqrt3() -> None:
    grid = np.arange(0.0, 30.0, 0.5)
    on = beat_rms(grid[1:-1], grid)
    assert on.ratio == 0.0 and on.rms_s == 0.0
    assert on.random_mean_sq == pytest.approx(0.25 / 12)
    off = beat_rms(grid[:-1] + 0.25, grid)
    assert off.rms_s == pytest.approx(0.25) and off.ratio == pytest.approx(math.sqrt(3))


def test_random_beats_score_about_one() -> None:
    rng = np.random.default_rng(0)
    music = np.cumsum(rng.uniform(0.4, 0.7, 400))  # an uneven grid: the reference is per interval
    motion = rng.uniform(music[0], music[-1], 2000)
    r = beat_rms(motion, music)
    assert r.n == 2000
    assert r.ratio == pytest.approx(1.0, abs=0.05)


def test_beats_outside_the_music_are_left_out() -> None:
    grid = np.arange(1.0, 5.01, 0.5)
    r = beat_rms([0.0, 0.2, 2.0, 9.0], grid)
    assert r.n == 1 and r.rms_s == 0.0
    assert beat_rms([0.0], grid).n == 0 and math.isnan(beat_rms([0.0], grid).ratio)
    assert beat_rms([1.0], [1.0]).n == 0


def test_pooled_beat_rms_weights_every_beat() -> None:
    a, b = BeatRms(1, 0.04, 0.02), BeatRms(3, 0.0, 0.02)
    p = pool_beat_rms([a, b, BeatRms(0, float("nan"), float("nan"))])
    assert p.n == 4 and p.mean_sq == pytest.approx(0.01) and p.ratio == pytest.approx(math.sqrt(0.5))


def test_charted_beat_rms_takes_the_chart_where_a_piece_has_one() -> None:
    chart = np.arange(0.0, 30.0, 0.5)
    tracked = chart + 0.25  # a tracker on the off-beat
    dance = chart[1:-1]  # a dance on the chart's beat
    on_tracked = beat_rms(dance, tracked)
    assert on_tracked.ratio == pytest.approx(math.sqrt(3))
    other = BeatRms(4, 0.01, 0.02)
    per = [{"music": "charted", "beat_n": on_tracked.n, "beat_mean_sq": on_tracked.mean_sq,
            "beat_random_mean_sq": on_tracked.random_mean_sq},
           {"music": "plain", "beat_n": other.n, "beat_mean_sq": other.mean_sq,
            "beat_random_mean_sq": other.random_mean_sq}]
    both = charted_beat_rms(per, {"charted": beat_rms(dance, chart)})
    assert both.n == len(dance) + 4
    assert both.mean_sq == pytest.approx(4 * 0.01 / both.n)  # the charted piece on its chart's beat: 0
    assert charted_beat_rms(per, {}).mean_sq == pytest.approx(pool_beat_rms([on_tracked, other]).mean_sq)


def test_genre_and_style_shares_and_switches() -> None:
    genres = ["pop", "pop", "house", "idle", "pop"]
    assert genre_shares(genres) == pytest.approx({"pop": 0.6, "house": 0.2, "idle": 0.2})
    assert list(genre_shares(genres))[0] == "pop"  # largest first
    assert genre_switches(genres) == 3 and genre_switches(["waltz"]) == 0 and genre_switches([]) == 0
    assert genre_switches_per_min([genres, ["waltz"] * 5]) == pytest.approx(3 * 60.0 / 10)  # pooled over 10 nodes
    assert math.isnan(genre_switches_per_min([[]]))
    shares = style_shares(["street", "ballroom", "idle", "street"])
    assert shares == {"ballroom_share": 0.25, "solo_share": 0.5, "idle_share": 0.25}


# ----------------------------------------------------------------------------- rows


def dancer(t: int, step_m: float) -> np.ndarray:
    """(t, 21, 3) a DWM-skeleton body standing on y = 0 whose hands swing by step_m per frame."""
    w = np.zeros((t, DWM_SKELETON.n_joints, 3))
    w[:, :, 1] = np.linspace(0.0, 1.7, DWM_SKELETON.n_joints)[None]
    for name in ("left_hand", "right_hand"):
        w[:, DWM_SKELETON.index(name), 0] = step_m * (np.arange(t) % 2)
    for i in foot_joints(DWM_SKELETON):
        w[:, i, 1] = 0.0
    return w


def test_piece_and_row_metrics() -> None:
    feet = foot_joints(DWM_SKELETON)
    beats = np.arange(0.0, 10.0, 0.5)
    root = DWM_SKELETON.root
    slow = Piece("a", dancer(200, 0.02), beats, np.arange(20, 200, 20), steps=np.full(190, 0.5))
    natural = Piece("a", dancer(200, 0.04), beats, np.arange(20, 200, 20), steps=np.ones(190))
    real = Piece("a", dancer(200, 0.04), beats, np.zeros(0, np.int64))
    m = piece_character(slow, root, feet)
    assert (m["slow_share"], m["fast_share"], m["mean_rate"], m["steps"]) == (1.0, 0.0, 0.5, 190)
    assert m["speed_ms"] == pytest.approx(2 * 0.02 * FPS / (DWM_SKELETON.n_joints - 1))
    assert m["floor_spread_m"] == pytest.approx(0.0) and m["jump_max_m"] == pytest.approx(0.02)
    assert m["skate_ms"] == pytest.approx(0.0) and m["contact_share"] == 1.0
    r = piece_character(real, root, feet)
    assert math.isnan(r["slow_share"]) and r["steps"] == 0
    rel = relative_to(m, piece_character(natural, root, feet))
    assert rel["speed_ratio"] == pytest.approx(0.5) and rel["cv_ratio"] == pytest.approx(1.0)
    row = character_row([slow, natural], root, feet)
    assert row["slow_share"] == pytest.approx(0.5) and row["mean_rate"] == pytest.approx(0.75)
    assert row["speed_ms"] == pytest.approx((m["speed_ms"] + 2 * m["speed_ms"]) / 2)
    assert row["jump_max_m"] == pytest.approx(0.04)
    no_feet = piece_character(slow, root)
    assert math.isnan(no_feet["skate_ms"]) and no_feet["contacts"] == 0


def test_per_second_speed_averages_whole_seconds() -> None:
    """A hand that moves in the first second and stands in the second: one speed per whole second, the tail
    shorter than a second dropped."""
    t = 2 * FPS + 5
    w = np.zeros((t, 2, 3))
    w[: FPS + 1, 1, 0] = np.arange(FPS + 1) * 0.5 / FPS  # 0.5 m/s for the first second's steps
    w[FPS + 1:, 1, 0] = w[FPS, 1, 0]
    got = per_second_speed(w, 0, FPS)
    assert got.shape == (2,)
    np.testing.assert_allclose(got, [0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(got, root_relative_speed(w, 0, FPS)[: 2 * FPS].reshape(2, FPS).mean(axis=1))


def test_beat_recall_sees_a_dance_that_stops_marking_the_beat() -> None:
    """Beat RMS looks only at the motion beats there are: a dance on the beat for 10 s and then a glide without
    speed minima scores as well on it. Beat recall counts the music beats danced."""
    from engine.evaluation.character import beat_recall

    music = np.arange(0.0, 60.0, 0.5)  # 120 bpm
    on_every = music + 0.02
    then_glide = on_every[on_every < 10.0]
    hits, n = beat_recall(on_every, music)
    assert n == music.size - 2 and hits == n
    hits, n = beat_recall(then_glide, music)
    assert hits / n == pytest.approx(19 / 118)
    assert beat_rms(then_glide, music).rms_s <= beat_rms(on_every, music).rms_s  # the hole beat RMS leaves
    assert beat_recall(music[::2] + 0.25, music)[0] == 0  # every motion beat on the off-beat: none danced
    assert beat_recall([], music) == (0, n) and beat_recall(on_every, music[:2]) == (0, 0)
