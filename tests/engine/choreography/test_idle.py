"""The idle: calm standing stretches found in recorded motion, played slowly, joined to the dance without pops."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from engine.choreography.choreographer import IDLE, Choreographer, EngineConfig
from engine.choreography.idle import (
    DEFAULT_IDLE,
    IdleIndex,
    find_idle_spans,
    joint_speed,
    mirror_order,
    standing,
)
from engine.choreography.live import LiveDancer, check_mode
from engine.config import RATES
from engine.errors import ConfigError
from engine.motion.canonical import CANONICAL_SKELETON, canonical_rest_joints
from stream.storage.libfile import library_from_arrays, library_to_bytes

FPS = RATES.motion_fps
J = {n: i for i, n in enumerate(CANONICAL_SKELETON.joint_names)}


def arms_down(rest: np.ndarray) -> np.ndarray:
    """The canonical T-pose with both arms hanging down beside the body."""
    p = rest.copy()
    for side in ("left", "right"):
        sh = p[J[f"{side}_shoulder"]]
        for k, name in enumerate(("elbow", "wrist", "hand"), start=1):
            p[J[f"{side}_{name}"]] = sh + np.array([0.0, -0.28 * k, 0.0])
    return p


def standing_figure(seconds: float, sway_m: float = 0.01, seed: int = 0) -> np.ndarray:
    """(T, J, 3) a figure standing with arms down, swaying a centimetre (a person waiting)."""
    rng = np.random.default_rng(seed)
    pose = arms_down(canonical_rest_joints())
    n = int(seconds * FPS)
    t = np.arange(n) / FPS
    sway = sway_m * np.sin(2 * np.pi * 0.3 * t + rng.uniform(0, 6))
    world = np.repeat(pose[None], n, axis=0)
    upper = [J[n] for n in CANONICAL_SKELETON.joint_names if not n.endswith(("toe", "heel", "ankle", "knee"))]
    world[:, upper, 0] += sway[:, None]
    return world


def dancing_figure(seconds: float, seed: int = 1) -> np.ndarray:
    """(T, J, 3) the same figure flinging its arms about at dance speed, both arms raised half the time."""
    rng = np.random.default_rng(seed)
    w = standing_figure(seconds, 0.0, seed)
    n = w.shape[0]
    t = np.arange(n) / FPS
    for side, phase in (("left", 0.0), ("right", 1.5)):
        for k, name in enumerate(("elbow", "wrist", "hand"), start=1):
            w[:, J[f"{side}_{name}"], 1] += 0.3 * k * (1 + np.sin(2 * np.pi * 2.0 * t + phase))
            w[:, J[f"{side}_{name}"], 2] += 0.1 * k * np.cos(2 * np.pi * 2.0 * t + phase + rng.uniform(0, 1))
    return w


def test_a_standing_stretch_between_moves_is_found_and_trimmed() -> None:
    world = np.concatenate([standing_figure(3.0), dancing_figure(2.0), standing_figure(4.0, seed=2)])
    spans = find_idle_spans(world, CANONICAL_SKELETON, FPS)
    assert spans.shape == (2, 2)
    trim = int(round(DEFAULT_IDLE.trim_seconds * FPS))
    assert spans[0, 0] == trim and spans[0, 1] <= 3 * FPS - trim
    assert spans[1, 0] >= 5 * FPS + trim and spans[1, 1] == world.shape[0] - trim
    # frames cleaning marked as impossible motion never idle
    bad = np.zeros(world.shape[0], bool)
    bad[FPS: FPS + 2] = True
    split = find_idle_spans(world, CANONICAL_SKELETON, FPS, bad=bad)
    assert not any(a <= FPS < b for a, b in split)


def test_raised_arms_or_one_foot_up_is_not_standing() -> None:
    world = standing_figure(2.0)
    assert standing(world, CANONICAL_SKELETON).all()
    raised = world.copy()
    raised[:, J["left_wrist"], 1] = raised[:, J["left_shoulder"], 1] + 0.2
    assert not standing(raised, CANONICAL_SKELETON).any()
    reach = world.copy()
    reach[:, J["right_wrist"], 2] += 0.6
    assert not standing(reach, CANONICAL_SKELETON).any()
    hop = world.copy()
    for j in ("left_ankle", "left_heel", "left_toe"):
        hop[:, J[j], 1] += 0.3
    assert not standing(hop, CANONICAL_SKELETON).any()
    assert find_idle_spans(raised, CANONICAL_SKELETON, FPS).shape == (0, 2)


def test_mirrored_stretches_double_the_idle_and_swap_the_sides() -> None:
    world = standing_figure(3.0)
    root = world[:, CANONICAL_SKELETON.root].copy()
    joints = world - root[:, None, :]
    joints[:, J["left_wrist"], 0] += 0.05  # an asymmetry the mirror must move to the other side
    spans = np.array([[0, 10, 50]])
    ix = IdleIndex.gather([joints], [root], spans, FPS, CANONICAL_SKELETON)
    assert ix.n_spans == 2 and ix.joints.shape[0] == 80
    a, b = ix.spans
    order = mirror_order(CANONICAL_SKELETON)
    assert order is not None and order[J["left_wrist"]] == J["right_wrist"]
    np.testing.assert_allclose(ix.joints[b[0]: b[1], J["right_wrist"], 0], -ix.joints[a[0]: a[1], J["left_wrist"], 0],
                               atol=1e-5)
    plain = IdleIndex.gather([joints], [root], spans, FPS, CANONICAL_SKELETON, dataclasses.replace(DEFAULT_IDLE,
                                                                                                   mirror=False))
    assert plain.n_spans == 1


def test_the_idle_stands_on_the_dances_floor() -> None:
    """A take recorded with its floor 4 cm off (the feet 4 cm below y = 0): its idle stretch gets the ground lift the
    dance's frames get (engine.motion.ground), so the idle's feet are on y = 0 and a join to the dance does not
    move the body up or down."""
    world = standing_figure(4.0)
    world[..., 1] -= float(world[..., 1].min()) + 0.04
    root = world[:, CANONICAL_SKELETON.root].copy()
    ix = IdleIndex.gather([world - root[:, None, :]], [root], np.array([[0, 10, 70]]), FPS, CANONICAL_SKELETON)
    low = (ix.joints[..., 1] + ix.root[:, None, 1]).min(axis=1)
    np.testing.assert_allclose(low, 0.0, atol=1e-4)


def test_a_library_without_standing_stretches_idles_on_its_calmest_windows() -> None:
    world = np.concatenate([dancing_figure(6.0), dancing_figure(5.0, seed=3) * 1.0])
    root = world[:, CANONICAL_SKELETON.root].copy()
    ix = IdleIndex.gather([world - root[:, None, :]], [root], np.zeros((0, 3), np.int64), FPS)
    assert ix.n_spans == 1 and ix.joints.shape[0] == 2 * FPS


def test_idle_nodes_are_calm_continuous_and_join_the_dance_without_pops(tiny_index, random_models) -> None:
    chor = Choreographer(tiny_index, random_models, EngineConfig(k=16))
    assert chor.idle is not None
    rng = np.random.default_rng(0)
    win = rng.normal(-40.0, 10.0, (RATES.window_mel, RATES.n_mels)).astype(np.float32)
    nodes = [chor.step(win) for _ in range(4)] + [chor.idle_step() for _ in range(12)] + \
        [chor.step(win) for _ in range(4)]
    assert [n.mode for n in nodes] == ["dance"] * 4 + [IDLE] * 12 + ["dance"] * 4
    assert [n.t for n in nodes] == list(range(20))
    world = np.concatenate([n.world for n in nodes])
    step = np.linalg.norm(np.diff(world, axis=0), axis=2).max(axis=1)  # (T-1,) the largest joint step per frame
    dance_steps = np.concatenate([step[: 4 * FPS - 1], step[16 * FPS: -1]])
    joins = step[[4 * FPS - 1, 16 * FPS - 1]]  # into the idle and back into the dance
    assert joins.max() <= max(dance_steps.max(), 0.05)
    calm = world[6 * FPS: 16 * FPS]  # the idle after its first two seconds
    assert joint_speed(calm, FPS)[1:].mean() < 0.25 * max(joint_speed(world[: 4 * FPS], FPS)[1:].mean(), 0.4)
    assert step[4 * FPS: 16 * FPS - 1].max() <= max(dance_steps.max(), 0.05)  # no pop inside the idle either
    assert np.isfinite(world).all()


def test_the_variety_memory_fades_through_the_idle(tiny_index, random_models) -> None:
    """``repeat_tau_s`` is a time: twelve idle seconds after a dance leave its performances' counts twelve
    seconds faded, as twelve danced seconds of other performances would."""
    chor = Choreographer(tiny_index, random_models, EngineConfig(k=16))
    win = np.random.default_rng(0).normal(-40.0, 10.0, (RATES.window_mel, RATES.n_mels)).astype(np.float32)
    for _ in range(4):
        chor.step(win)
    danced = chor.recent.counts.copy()
    assert danced.sum() > 0
    for _ in range(12):
        chor.idle_step()
    assert np.allclose(chor.recent.counts, danced * chor.recent.decay ** 12)


def test_the_idle_goes_round_its_stretches(tiny_index, random_models) -> None:
    chor = Choreographer(tiny_index, random_models, EngineConfig(k=16))
    assert chor.idle is not None
    seen = set()
    for _ in range(60):
        chor.idle_step()
        assert chor.idle.play is not None
        seen.add(chor.idle.play.span)
    assert len(seen) >= min(3, chor.idle.index.n_spans)


def test_idle_stretches_are_stored_in_the_library_file(tiny_library) -> None:
    import io
    import json

    data = library_to_bytes(tiny_library)
    with np.load(io.BytesIO(data)) as z:
        a = {k: z[k] for k in z.files}
    header = json.loads(bytes(a.pop("header")).decode())
    back = library_from_arrays(header, a, "memory")
    np.testing.assert_array_equal(back.idle_spans, tiny_library.idle_spans)
    # an older file (no idle stretches stored) finds them when read
    a.pop("idle_spans")
    old = library_from_arrays({**header, "version": 3}, a, "old")
    np.testing.assert_array_equal(old.idle_spans, tiny_library.idle_spans)


def test_modes(tiny_index, random_models) -> None:
    assert check_mode(" Dance ") == "dance"
    with pytest.raises(ConfigError, match="auto, dance, idle"):
        check_mode("party")
    with pytest.raises(ConfigError, match="mode"):
        EngineConfig(mode="party")
    chor = Choreographer(tiny_index, random_models, EngineConfig(k=8, mode="idle"))
    d = LiveDancer(chor, 0.0, RATES)
    assert d.mode == "idle"
    from engine.choreography.hops import Hop

    n = RATES.hop_samples
    audio = np.random.default_rng(0).normal(0, 0.1, 6 * n).astype(np.float32)
    out = list(d.begin().nodes)
    for i in range(3):
        out += d.hop(Hop(i, i * n, audio[i * n:(i + 1) * n], RATES.sample_rate)).nodes
    assert out and not any(nd.dancing for nd in out)
    d.set_mode("dance")  # from the next node on
    for i in range(3, 6):
        out += d.hop(Hop(i, i * n, audio[i * n:(i + 1) * n], RATES.sample_rate)).nodes
    assert [nd.dancing for nd in out][-3:] == [True, True, True]
