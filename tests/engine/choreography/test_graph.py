"""The Dynamic Graph: expiry, the node cost of eq. (4)-(7) on hand-built nodes, blending and the root.

Most tests use a hand-built ClipIndex (a few clips of a 3-joint figure with chosen poses, beats,
styles and densities) and a stub in place of the models whose style s_m and tempo-density T_m are
read from the mel window the test feeds, so every cost term can be worked out by hand. Joints lie in
the x-y plane with x > 0, so the best-fit yaw the engine applies before L_T is always 0 and L_T is
the plain joint distance. Blending and root tests run on real library motion (the tiny library)
with random-weight models.
"""

from __future__ import annotations

import dataclasses
from typing import cast

import numpy as np
import pytest
from conftest import dance_array

from engine.choreography.choreographer import Choreographer, EngineConfig, Node, Segment
from engine.choreography.clipindex import ClipIndex
from engine.config import RATES
from engine.models.bundle import ModelBundle
from engine.motion.skeleton import Skeleton

FPS = RATES.motion_fps  # 20 frames per node
F = RATES.clip_frames  # 160
MID = F // 4  # no-retempo takes source frames 40..119
STYLE_DIM = 32


# ------------------------------------------------------------------------------ hand-built pieces
class StubModels:
    """Stands in for ModelBundle: s_m is row 0 of the mel window (first 32 bands), T_m row 1 (first
    80 bands), the predicted beat count row 2 band 0; the figure is a root with a hand and a foot on it."""

    skeleton = Skeleton("stub", ("root", "hand", "foot"), (-1, 0, 0))

    def music_style_and_beats(self, mel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return mel[:, 0, :STYLE_DIM].astype(np.float32), mel[:, 2, 0].astype(np.float32)

    def music_density(self, mel: np.ndarray) -> np.ndarray:
        return mel[:, 1, : RATES.window_frames].astype(np.float32)


def window(s_m: np.ndarray, density: np.ndarray | None = None, beats: float = 8.0) -> np.ndarray:
    """A mel window that makes StubModels report s_m, T_m = density and a beat count."""
    w = np.zeros((RATES.window_mel, RATES.n_mels), np.float32)
    w[0, :STYLE_DIM] = s_m
    w[1, : RATES.window_frames] = 0.5 if density is None else density
    w[2, 0] = beats
    return w


def hand_index(n_clips: int = 6, seed: int = 0, beats: list[list[int]] | None = None,
               style: np.ndarray | None = None, root_speed: float = 0.0,
               root_height: np.ndarray | None = None, same_pose: bool = False, ground: bool = True) -> ClipIndex:
    """Clips of a 3-joint figure (root, 'hand', 'foot') in the x-y plane with x > 0.

    beats[c]: motion-beat source frames of clip c; style (C, 32); every root walks along +x at
    root_speed metres per frame at height root_height[c]; ``ground`` False: no ground lift (the heights danced
    as recorded)."""
    rng = np.random.default_rng(seed)
    t = np.arange(F) / FPS
    joints = np.zeros((n_clips, F, 3, 3), np.float32)
    for c in range(n_clips):
        f, ph = (1.0, 0.0) if same_pose else (0.5 + rng.random(), 6 * rng.random())
        joints[c, :, 1, 0] = 0.4 + 0.15 * np.sin(2 * np.pi * f * t + ph)
        joints[c, :, 1, 1] = 0.5 + 0.2 * np.cos(2 * np.pi * f * t + ph)
        joints[c, :, 2, 0] = 0.2 + 0.1 * np.cos(2 * np.pi * 0.7 * f * t + ph)
        joints[c, :, 2, 1] = -0.8 + 0.05 * np.sin(2 * np.pi * f * t)
    heights = np.full(n_clips, 0.9) if root_height is None else np.asarray(root_height, np.float64)
    root = np.zeros((n_clips, F, 3), np.float32)
    root[:, :, 0] = root_speed * np.arange(F)
    root[:, :, 1] = heights[:, None]
    if beats is None:
        beats = [sorted(rng.choice(np.arange(2, F - 2), size=14, replace=False).tolist()) for _ in range(n_clips)]
    mask = np.zeros((n_clips, F), np.int32)
    for c, b in enumerate(beats):
        mask[c, b] = 1
    beat_cum = np.concatenate([np.zeros((n_clips, 1), np.int32), np.cumsum(mask, axis=1, dtype=np.int32)], axis=1)
    if style is None:
        style = rng.normal(size=(n_clips, STYLE_DIM)).astype(np.float32)
    return ClipIndex.from_clips(joints, root, style=np.asarray(style, np.float32),
                     density=rng.random((n_clips, F)).astype(np.float32),
                     mid_beats=mask[:, MID: MID + RATES.window_frames].sum(axis=1).astype(np.float32),
                     beat_cum=beat_cum, clip_perf=np.zeros(n_clips, np.int64), clip_start=np.arange(n_clips),
                     names=["hand"], **({} if ground else {"frame_lift": np.zeros(n_clips * F, np.float32)}))


def blocks(ix: ClipIndex) -> tuple[np.ndarray, np.ndarray]:
    """(joints (C, F, J, 3), root (C, F, 3)): every clip's frames as blocks (a copy; small indexes only)."""
    i = ix.clip_first[:, None] + np.arange(ix.clip_len)
    return ix.frames[i], ix.frame_root[i]


PAPER = {"lambda_repeat": 0.0, "max_recent_share": 1.0, "max_per_performance": 1.0, "lambda_still": 0.0}
"""The variety terms (engine.choreography.variety) and the stillness term (engine.choreography.stillness) off: the
paper's eq. (1) and eq. (4) exactly."""


def engine(ix: ClipIndex, **cfg: object) -> Choreographer:
    """The engine over a hand-made index, the paper's costs unless ``cfg`` sets the variety terms."""
    return Choreographer(ix, cast(ModelBundle, StubModels()), EngineConfig(**{**PAPER, **cfg}))  # type: ignore[arg-type]


def sigmoid(x: float) -> float:
    return 1.0 / (1.0 + np.exp(-x))


# ------------------------------------------------------------------------- reference node cost
def node_beats(ix: ClipIndex, seg: Segment, k: int, a: int) -> np.ndarray:
    """Frames (0..19) of node a of candidate k that carry a source motion beat: frame i has one when
    a source beat lies in (p[i-1], p[i]] for the rounded warped source frames p (p[-1] = p[0]-1 at a=0)."""
    src = np.flatnonzero(np.diff(ix.beat_cum[seg.clips[k]]))  # the clip's beat frames
    p = np.rint(seg.pos[k]).astype(int)
    out = []
    for i in range(FPS):
        f = a * FPS + i
        lo = p[f - 1] if f > 0 else p[0] - 1
        if np.any((src > lo) & (src <= p[f])):
            out.append(i)
    return np.array(out, int)


def frame_at(ix: ClipIndex, clip: int, pos: float) -> np.ndarray:
    i0 = int(np.floor(pos))
    i1 = min(i0 + 1, F - 1)
    w = pos - i0
    return ix.joints_at(clip, i0) * (1 - w) + ix.joints_at(clip, i1) * w


def reference_costs(ix: ClipIndex, cfg: EngineConfig, segs: list[Segment], t: int, s_m: np.ndarray,
                    prev: Node | None) -> list[tuple[float, int, int, int]]:
    """(cost, segment t, node index, clip) of every active node at time t, eq. (4)-(7) as documented."""
    out = []
    ages = (0,) if cfg.variant == "motion-graph" else (0, 1, 2, 3)
    for seg in segs:
        a = t - seg.t
        if a not in ages:
            continue
        for k, clip in enumerate(seg.clips):
            first = frame_at(ix, int(clip), float(seg.pos[k, a * FPS]))
            l_t = 0.0 if prev is None else float(np.linalg.norm(first - prev.local[-1]))
            if cfg.variant == "motion-graph":
                out.append((cfg.lambda_t * l_t, seg.t, a, int(clip)))
                continue
            l_s = float(np.linalg.norm(ix.style[clip] - s_m))
            l_c = 1.0
            if prev is not None and prev.segment_t == seg.t and prev.clip == clip and prev.node_index == a - 1:
                b = node_beats(ix, seg, k, a)
                first_beat = int(b[0]) if b.size else FPS
                last_beat = int(prev.beats[-1]) if prev.beats.size else -FPS
                v = first_beat + FPS - last_beat
                l_c = sigmoid((20 - v) / 5)
            out.append((cfg.lambda_s * l_s + cfg.lambda_c * l_c + cfg.lambda_t * l_t, seg.t, a, int(clip)))
    return out


# ---------------------------------------------------------------------------------- the tests
def test_first_node_has_no_transition_cost() -> None:
    """At t = 0: L_T = 0 and L_C = 1 for every node, so the cost is lambda_s L_S + lambda_c."""
    ix = hand_index()
    s_m = ix.style[3] + 0.25
    for lam_t in (0.0, 2.0, 1e6):
        chor = engine(ix, k=6, variant="no-retempo", lambda_s=1.0, lambda_c=0.5, lambda_t=lam_t)
        node = chor.step(window(s_m))
        dist = np.linalg.norm(ix.style - s_m, axis=1)
        assert node.clip == 3
        assert node.cost == pytest.approx(float(dist.min()) + 0.5, rel=1e-6)
        assert (node.t, node.segment_t, node.node_index) == (0, 0, 0)


def test_style_cost_is_the_style_distance() -> None:
    """With only lambda_s, the cost is ||S_d - s_m|| of the chosen node (eq. 5)."""
    ix = hand_index()
    s_m = np.random.default_rng(1).normal(size=STYLE_DIM)
    chor = engine(ix, k=6, variant="no-retempo", lambda_s=1.5, lambda_c=0.0, lambda_t=0.0)
    node = chor.step(window(s_m))
    d = np.linalg.norm(ix.style - s_m, axis=1)
    assert node.clip == int(np.argmin(d))
    assert node.cost == pytest.approx(1.5 * float(d.min()), rel=1e-6)


@pytest.mark.parametrize("beats0,v", [
    ([45, 52, 66, 75], 6 + 20 - 12),  # last beat of node 0 at frame 12, first of node 1 at 6
    ([41, 59, 60, 70], 0 + 20 - 19),  # beats just either side of the boundary
    ([45, 90], 20 + 20 - 5),  # node 1 has no beat: its first beat counts as frame 20
    ([65, 70], 5 + 20 + 20),  # node 0 has no beat: its last beat counts as frame -20
    ([10, 150], 20 + 20 + 20),  # neither has one
])
def test_completeness_of_a_continuation(beats0: list[int], v: int) -> None:
    """Continuing the same warped segment: L_C = Sigmoid((20 - V) / 5), V the frame distance from the
    previous node's last beat to this node's first beat in the concatenated 2 s (eq. 6)."""
    ix = hand_index(beats=[beats0] + [[30, 70, 100]] * 5)
    chor = engine(ix, k=6, variant="no-retempo", lambda_s=0.0, lambda_c=1.0, lambda_t=0.0)
    n0 = chor.step(window(ix.style[0]))
    assert n0.clip == 0  # all nodes cost 1 at t = 0; the first selected (closest style) wins
    n1 = chor.step(window(ix.style[0]))
    assert (n1.clip, n1.segment_t, n1.node_index) == (0, 0, 1)
    assert n1.cost == pytest.approx(sigmoid((20 - v) / 5), rel=1e-6)


def test_completeness_of_a_switch_is_one() -> None:
    """Any node that does not continue the previous node's segment has L_C = 1."""
    style = np.zeros((4, STYLE_DIM), np.float32)
    for c in range(4):
        style[c, c] = 5.0
    ix = hand_index(n_clips=4, style=style)
    chor = engine(ix, k=4, variant="no-retempo", lambda_s=1.0, lambda_c=1.0, lambda_t=0.0)
    n0 = chor.step(window(style[0]))
    n1 = chor.step(window(style[2]))  # the style changes: continuing clip 0 costs ||s0 - s2|| > 7
    assert n0.clip == 0 and n1.clip == 2
    assert n1.cost == pytest.approx(1.0, rel=1e-6)  # L_S = 0, L_C = 1
    # a switch to another clip of the previous node's own segment is a switch too
    chor = engine(ix, k=4, variant="no-retempo", lambda_s=1.0, lambda_c=1.0, lambda_t=0.0)
    chor.step(window(style[0]))
    n1 = chor.step(window(style[1]))
    assert n1.clip == 1 and n1.segment_t == 0 and n1.cost == pytest.approx(1.0, rel=1e-6)


def test_transition_cost_is_the_joint_distance() -> None:
    """With only lambda_t, the cost at t > 0 is ||last frame of x_{t-1} - first frame of x_t|| (eq. 7)."""
    ix = hand_index()
    chor = engine(ix, k=6, variant="no-retempo", lambda_s=0.0, lambda_c=0.0, lambda_t=1.0)
    prev = chor.step(window(ix.style[0]))
    node = chor.step(window(ix.style[0]))
    # every candidate's first frame: segment 0 node 1 starts at source frame 60, segment 1 node 0 at 40
    first = np.concatenate([blocks(ix)[0][:, MID + FPS], blocks(ix)[0][:, MID]])
    d = np.linalg.norm((first - prev.local[-1]).reshape(first.shape[0], -1), axis=1)
    assert node.cost == pytest.approx(float(d.min()), rel=1e-5)
    assert node.cost > 0


@pytest.mark.parametrize("variant", ["choreograph", "no-retempo", "motion-graph"])
def test_chosen_node_is_the_argmin_of_the_documented_cost(variant: str) -> None:
    rng = np.random.default_rng(11)
    ix = hand_index(n_clips=6, seed=4)
    cfg = EngineConfig(k=5, variant=variant, lambda_s=0.3, lambda_c=1.0, lambda_t=2.0, **PAPER)  # type: ignore[arg-type]
    chor = Choreographer(ix, cast(ModelBundle, StubModels()), cfg)
    prev: Node | None = None
    kinds = set()
    for t in range(10):
        s_m = ix.style[rng.integers(0, 6)] + 0.5 * rng.normal(size=STYLE_DIM)
        node = chor.step(window(s_m, rng.random(RATES.window_frames)))
        ref = reference_costs(ix, cfg, list(chor.segments), t, s_m, prev)
        assert node.candidates == len(ref)
        best = min(ref)
        assert node.cost == pytest.approx(best[0], rel=1e-5, abs=1e-6)
        assert (node.segment_t, node.node_index, node.clip) == best[1:]
        kinds.add("continue" if prev is not None and node.segment_t == prev.segment_t and node.clip == prev.clip
                  else "switch")
        prev = node
    if variant != "motion-graph":
        assert kinds == {"continue", "switch"}  # the run exercised both cases of eq. (6)


def test_warped_positions_of_the_variants() -> None:
    ix = hand_index()
    chor = engine(ix, k=6, variant="no-retempo")
    chor.step(window(ix.style[0]))
    np.testing.assert_array_equal(chor.segments[0].pos, np.broadcast_to(MID + np.arange(80.0), (6, 80)))
    chor = engine(ix, k=6, variant="choreograph")
    chor.step(window(ix.style[0], np.linspace(0.2, 0.8, 80)))
    steps = np.diff(chor.segments[0].pos, axis=1)
    assert (steps >= 0.5).all() and (steps <= 2.0).all()


@pytest.mark.parametrize("variant,ages", [("choreograph", {0, 1, 2, 3}), ("no-retempo", {0, 1, 2, 3}),
                                          ("random", {0, 1, 2, 3}), ("motion-graph", {0})])
def test_graph_expiry(variant: str, ages: set[int]) -> None:
    """Nothing inserted before t-3 is ever kept or considered; the motion graph considers only t."""
    ix = hand_index(n_clips=6, seed=2)
    chor = engine(ix, k=4, variant=variant, lambda_t=0.01)
    seen: list[tuple[int, list[int], list[int]]] = []
    choose = chor._choose

    def spy(t: int, s_m: np.ndarray, fit: np.ndarray | None = None) -> Node:
        seen.append((t, [s.t for s in chor.segments], [s.t for s in chor.active_segments()]))
        return choose(t, s_m, fit)

    chor._choose = spy  # type: ignore[method-assign]
    rng = np.random.default_rng(0)
    chosen_ages = set()
    for t in range(14):
        node = chor.step(window(rng.normal(size=STYLE_DIM), rng.random(80)))
        assert node.t == t
        assert node.segment_t + node.node_index == t
        assert t - node.segment_t in ages
        chosen_ages.add(t - node.segment_t)
        assert node.candidates == 4 * len([a for a in ages if a <= t])
        assert all(t - 3 <= s.t <= t for s in chor.segments)
        assert chor.n_graph_nodes == 4 * min(t + 1, 4) <= 4 * chor.k  # never more than 4K nodes
    for t, kept, active in seen:
        assert kept == list(range(max(0, t - 3), t + 1))
        assert set(active) == {t - a for a in ages if a <= t}
    if variant != "motion-graph":
        assert len(chosen_ages) > 1  # the run did use stored later nodes of earlier segments


def test_random_variant_ignores_costs_but_is_seeded() -> None:
    ix = hand_index(n_clips=6)

    def run(seed: int) -> list[tuple[int, int, int]]:
        chor = engine(ix, k=3, variant="random", seed=seed)
        return [(n.segment_t, n.node_index, n.clip) for n in (chor.step(window(ix.style[0])) for _ in range(8))]

    assert run(1) == run(1)
    assert run(1) != run(2)


def test_k_is_clamped_to_the_library() -> None:
    ix = hand_index(n_clips=3)
    chor = engine(ix, k=512)
    assert chor.k == 3
    node = chor.step(window(ix.style[0]))
    assert node.candidates == 3 and chor.segments[0].clips.shape == (3,)


# -------------------------------------------------------------------------------------- the root
def test_root_decays_towards_the_origin() -> None:
    """Clips that all walk forward at v m/frame: without decay the dancer would walk away (v per
    frame for ever); with root_tau_s the distance tends to v / (1 - leak) = v * tau * fps."""
    v, tau = 0.02, 3.0
    ix = hand_index(n_clips=3, root_speed=v, same_pose=True)
    far = engine(ix, k=3, variant="no-retempo", root_tau_s=0.0)
    near = engine(ix, k=3, variant="no-retempo", root_tau_s=tau)
    x_far = np.concatenate([far.step(window(ix.style[0])).root for _ in range(40)])[:, 0]
    x_near = np.concatenate([near.step(window(ix.style[0])).root for _ in range(40)])[:, 0]
    assert x_far[-1] == pytest.approx(v * x_far.shape[0], rel=0.02)  # walked on: 16 m in 40 s
    bound = v * tau * FPS  # 1.2 m
    assert x_near.max() <= bound + 1e-6
    assert x_near[-1] == pytest.approx(bound, rel=0.02)


def test_root_height_is_continuous_at_a_switch() -> None:
    """Two clips with the same pose whose roots are recorded at different heights (0.9 m and 0.6 m):
    a switch between them must not move the whole body 30 cm in one frame; like the joints, the
    root height is inertialized: it continues the old height (and its rate) at the switch and reaches
    the new clip's height after inertia_s, never faster than the Hermite decay's steepest step."""
    style = np.zeros((2, STYLE_DIM), np.float32)
    style[0, 0] = style[1, 1] = 5.0
    ix = hand_index(n_clips=2, style=style, root_height=np.array([0.9, 0.6]), same_pose=True, ground=False)
    chor = engine(ix, k=2, variant="no-retempo", lambda_t=0.0, inertia_s=0.3)
    nodes = [chor.step(window(style[0])), chor.step(window(style[1])), chor.step(window(style[1]))]
    assert [n.clip for n in nodes] == [0, 1, 1]
    world = np.concatenate([n.world for n in nodes])
    root_y = np.concatenate([n.root for n in nodes])[:, 1]
    b = round(0.3 * FPS)
    assert root_y[FPS] == pytest.approx(0.9, abs=1e-6)  # the old height, still (its rate was 0)
    np.testing.assert_allclose(root_y[FPS + b:], 0.6, atol=1e-6)  # the new clip's height from inertia_s on
    step_y = np.abs(np.diff(world[:, :, 1], axis=0)).max()
    # the clip's own vertical joint motion (pure clip-1 frames), the steepest step of the 0.3 m decay
    # (1.5 x0 / b) and the decay of the joints' own offset at the switch (the old motion carried on one
    # frame: 2 cm here, the two clips being at other phases of the same motion)
    own = np.abs(np.diff(nodes[2].world[:, :, 1], axis=0)).max()
    assert step_y <= own + 0.3 * 1.5 / b + 0.02, f"the body drops {step_y:.3f} m in one frame at the switch"
    hard = engine(ix, k=2, variant="no-retempo", lambda_t=0.0, inertia_s=0.0)
    unblended = np.concatenate([hard.step(window(style[0])).world, hard.step(window(style[1])).world])
    assert np.abs(np.diff(unblended[:, :, 1], axis=0)).max() > 0.25  # the drop the inertialization removes


def test_clips_recorded_on_other_floors_are_danced_on_one() -> None:
    """The same two clips, their floors 10 cm apart (the foot's lowest point 0.15 m and 0.05 m above y = 0): with
    the ground lift (engine.motion.ground) every second's lowest point is on y = 0 in both, so the switch moves
    the body by no more than the clip's own motion; without it the second clip stands 10 cm lower."""
    style = np.zeros((2, STYLE_DIM), np.float32)
    style[0, 0] = style[1, 1] = 5.0
    heights = np.array([1.0, 0.9])  # the foot at -0.8 - 0.05 .. -0.8 + 0.05 below the root
    for ground, gap in ((True, 0.0), (False, 0.1)):
        ix = hand_index(n_clips=2, style=style, root_height=heights, same_pose=True, ground=ground)
        chor = engine(ix, k=2, variant="no-retempo", lambda_t=0.0, inertia_s=0.3)
        nodes = [chor.step(window(style[s])) for s in (0, 1, 1)]
        assert [n.clip for n in nodes] == [0, 1, 1]
        low = [float(n.world[:, :, 1].min()) for n in nodes]
        assert low[0] - low[2] == pytest.approx(gap, abs=0.01)
        if ground:
            np.testing.assert_allclose(low, 0.0, atol=0.01)


def test_inertial_weights() -> None:
    """The Hermite decay: full offset and no rate at frame 0, rate ~1 per frame from the velocity
    term, value and slope 0 at frame b and nothing after; b = 0 is a hard switch."""
    from engine.choreography.blend import inertial_weights

    h0, h1 = inertial_weights(FPS, 6)
    assert h0[0] == 1.0 and h1[0] == 0.0
    assert h1[1] - h1[0] == pytest.approx(1 - 2 / 6 + 1 / 36)  # d/di of h1 at 0 is 1
    assert (np.diff(h0[:7]) <= 0).all() and (h1[:6] >= 0).all()
    assert (h0[6:] == 0).all() and (h1[6:] == 0).all()
    assert h0[5] < 0.08 and h1[5] < 0.15  # reaching 0 with zero slope
    h0, h1 = inertial_weights(FPS, 0)
    assert not h0.any() and not h1.any()
    h0, _ = inertial_weights(FPS, 50)  # at most one node
    assert h0[-1] > 0 and h0.shape == (FPS,)


def test_inertialization_keeps_pose_and_velocity_continuous_at_a_switch() -> None:
    """A switch between two moving clips: the first frame after it continues the old motion (each bone turned
    on by the old motion's last step, at its old length), the velocity changes little, the offset to the new clip
    is gone after
    inertia_s (the output is then the new clip, as after a hard switch), and the root's horizontal
    step and height go on without a jump."""
    style = np.zeros((2, STYLE_DIM), np.float32)
    style[0, 0] = style[1, 1] = 5.0
    ix = hand_index(n_clips=2, style=style, root_speed=0.02, root_height=np.array([0.9, 0.7]), seed=3, ground=False)
    runs = {}
    for s in (0.0, 0.3):
        chor = engine(ix, k=2, variant="no-retempo", lambda_t=0.0, inertia_s=s, root_tau_s=0.0)
        runs[s] = [chor.step(window(style[0])), chor.step(window(style[1])), chor.step(window(style[1]))]
    hard, soft = runs[0.0], runs[0.3]
    assert [n.clip for n in soft] == [0, 1, 1] == [n.clip for n in hard]
    local = np.concatenate([n.local for n in soft]).astype(np.float64)
    v_prev = local[FPS - 1] - local[FPS - 2]
    # switches turn bones (here root -> hand and root -> foot): the first frame's bones point where the old
    # motion's would next, as long as the old motion's last
    bones = local[:, 1:] - local[:, :1]
    ahead = (local[FPS - 1] + v_prev)[1:] - (local[FPS - 1] + v_prev)[:1]
    unit = bones[FPS] / np.linalg.norm(bones[FPS], axis=-1, keepdims=True)
    np.testing.assert_allclose(unit, ahead / np.linalg.norm(ahead, axis=-1, keepdims=True), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(bones[FPS], axis=-1), np.linalg.norm(bones[FPS - 1], axis=-1),
                               atol=1e-6)
    hard_local = np.concatenate([n.local for n in hard])
    pop = np.abs(hard_local[FPS] - local[FPS - 1] - v_prev).max()  # what a hard switch changes in one frame
    assert pop > 0.2
    # the velocity nearly goes on: its change into the switch frame and the next is a small part of the pop
    for f in (FPS, FPS + 1):
        assert np.abs(local[f] - 2 * local[f - 1] + local[f - 2]).max() < 0.25 * pop
    b = round(0.3 * FPS)
    np.testing.assert_allclose(local[FPS + b:], hard_local[FPS + b:], atol=1e-9)
    assert np.abs(local[FPS + b - 1] - hard_local[FPS + b - 1]).max() < 0.1 * np.abs(local[FPS] - hard_local[FPS]).max()
    root = np.concatenate([n.root for n in soft])
    steps = np.diff(root, axis=0)
    np.testing.assert_allclose(steps[FPS - 1, [0, 2]], steps[FPS - 2, [0, 2]], atol=1e-9)  # horizontal: no jump
    assert root[FPS, 1] == pytest.approx(0.9, abs=1e-6)  # height: the old one, continued (its rate was 0)
    assert np.abs(np.diff(root[:, 1])).max() <= 0.2 * 1.5 / b + 1e-6  # the 0.2 m step spread over inertia_s
    np.testing.assert_allclose(root[FPS + b:, 1], 0.7, atol=1e-6)


@pytest.mark.parametrize("slope,start", [(0.5, 40), (2.0, 0)])
def test_root_velocity_follows_the_warp_across_node_boundaries(slope: float, start: int) -> None:
    """A clip walking at v m/frame, warped uniformly at ``slope`` source frames per output frame,
    continued over three nodes: the root must move slope * v every frame, also into the first
    frame of each following node (the warped previous frame is pos[a*20 - 1], not pos[a*20] - 1)."""
    v = 0.02
    ix = hand_index(n_clips=1, root_speed=v, same_pose=True)
    q = np.interp(start + slope * np.arange(80), np.arange(F), ix.density[0])  # T_m: the clip's own T_d, warped
    # the paper's warper (the DTW path itself) plays this exactly uniformly; the engine's fitted map leans
    # to the clip's own speed at its free ends
    paper_warp = {"warp_equal_frames": False, "warp_step_penalty": 0.0, "warp_smooth": 0.0, "warp_steady": 0.0}
    chor = engine(ix, k=1, variant="choreograph", root_tau_s=0.0, **paper_warp)
    nodes = [chor.step(window(ix.style[0], q)) for _ in range(3)]
    assert [(n.segment_t, n.node_index) for n in nodes] == [(0, 0), (0, 1), (0, 2)]
    np.testing.assert_allclose(np.diff(chor.segments[0].pos[0, :60]), slope)
    steps = np.diff(np.concatenate([n.root for n in nodes])[:, 0])
    bad = np.flatnonzero(np.abs(steps - slope * v) > 1e-3 * v) + 1
    assert bad.size == 0, f"root steps of {np.round(steps[bad - 1] / v, 2)} v (expected {slope} v) at frames {bad}"


# ----------------------------------------------------------------- real motion (tiny library)
def clicks(seconds: float, bpm: float = 120.0, seed: int = 0) -> np.ndarray:
    """(N,) mono float32 at the engine rate: noise bursts on every beat."""
    sr = RATES.sample_rate
    rng = np.random.default_rng(seed)
    y = rng.normal(0, 0.01, int(sr * seconds)).astype(np.float32)
    for b in np.arange(0, seconds, 60.0 / bpm):
        i = int(b * sr)
        y[i: i + 800] += rng.normal(0, 0.5, len(y[i: i + 800])).astype(np.float32)
    return y


@pytest.fixture(scope="module")
def clicks30() -> np.ndarray:
    return clicks(30.0)


def switch_frames(nodes: list[Node]) -> list[int]:
    """First frames of nodes that do not continue the previous node (another segment or clip)."""
    return [n.t * FPS for p, n in zip(nodes, nodes[1:], strict=False)
            if (n.segment_t, n.clip) != (p.segment_t, p.clip)]


def test_inertialization_removes_the_pop_at_a_switch(tiny_index, random_models, clicks30) -> None:
    """Real motion, 30 s with switches: with inertialization every joint moves into a switch frame nearly by its
    step into the frame before, where a hard switch changes it by the pose difference, and every bone keeps its
    length on the rig; after inertia_s the two runs are the same motion."""
    runs = {}
    for s in (0.0, EngineConfig.inertia_s):
        chor = Choreographer(tiny_index, random_models, EngineConfig(k=16, inertia_s=s, lambda_s=0.2, **PAPER))  # type: ignore[arg-type]
        runs[s] = dance_array(chor, clicks30)
    hard, soft = runs[0.0], runs[EngineConfig.inertia_s]
    blend = round(EngineConfig.inertia_s * FPS)
    # inertialization changes neither the choice of nodes nor their last frames
    assert [(n.segment_t, n.clip) for n in hard.nodes] == [(n.segment_t, n.clip) for n in soft.nodes]
    sw = switch_frames(hard.nodes)
    assert len(sw) >= 2, "the run needs switches to test blending"

    def pops(world: np.ndarray) -> np.ndarray:  # largest change of a joint's velocity into each switch frame
        w = world.astype(np.float64)
        return np.array([np.linalg.norm(w[f] - 2 * w[f - 1] + w[f - 2], axis=1).max() for f in sw])

    p_hard, p_soft = pops(hard.world), pops(soft.world)
    # switches turn bones (blend.py): the first frame goes on along each bone's old turn, keeping the bones'
    # lengths, so a joint's velocity changes a little at the switch (exactly 0 only for offsets added to joints,
    # which pull them off the rig); measured 0.02-0.23 of a hard switch's change, median 0.025
    assert (p_soft < 0.25 * p_hard).all() and np.median(p_soft / p_hard) < 0.05, (p_soft, p_hard)
    parents = random_models.skeleton.parents
    bone = [j for j, q in enumerate(parents) if q >= 0]

    def lengths(world: np.ndarray) -> np.ndarray:
        return np.linalg.norm(world[:, bone] - world[:, [parents[j] for j in bone]], axis=-1)

    # the blend keeps each bone about as long as the clips have it (it goes over from the old clip's length to the
    # new one's, which warping between frames changes by a few cm; measured at most 2.9 cm, where offsets added
    # to the joints stretched bones by up to 24-32 cm)
    assert np.abs(lengths(soft.world) - lengths(hard.world)).max() < 0.05
    assert np.median(p_hard) > 0.05  # the pops a hard switch makes: the test sees them
    # away from the switches the two runs are the same motion
    far = np.ones(hard.world.shape[0], bool)
    for f in sw:
        far[f: f + blend] = False
    np.testing.assert_allclose(soft.world[far] - soft.root[far, None], hard.world[far] - hard.root[far, None],
                               atol=1e-5)


@pytest.mark.parametrize("variant,slope", [("no-retempo", 1.0), ("choreograph", 2.0)])
def test_root_is_continuous_when_switching_clips(tiny_index, random_models, clicks30, variant: str,
                                                 slope: float) -> None:
    """No root jump at a clip switch larger than the largest per-frame root motion of the (warped) source."""
    chor = Choreographer(tiny_index, random_models, EngineConfig(k=16, variant=variant, lambda_s=0.2))
    res = dance_array(chor, clicks30)
    sw = [n.t * FPS for p, n in zip(res.nodes, res.nodes[1:], strict=False) if n.clip != p.clip]
    assert sw, "the run needs clip switches"
    src_step = np.linalg.norm(np.diff(blocks(tiny_index)[1], axis=1), axis=2).max() * slope
    step = np.linalg.norm(np.diff(res.root, axis=0), axis=1)
    assert max(step[f - 1] for f in sw) <= src_step
    assert step.max() <= src_step + 1e-6


def test_dancer_stays_near_the_origin(tiny_index, random_models) -> None:
    """Two minutes of dancing: the horizontal root stays within v_max * tau * fps of the origin
    (the bound of the decay) and, in practice, within a few metres."""
    cfg = EngineConfig(k=8, variant="no-retempo", lambda_s=0.2)
    chor = Choreographer(tiny_index, random_models, cfg)
    res = dance_array(chor, clicks(120.0, bpm=100.0, seed=1))
    dist = np.linalg.norm(res.root[:, [0, 2]], axis=1)
    v = np.linalg.norm(np.diff(blocks(tiny_index)[1][..., [0, 2]], axis=1), axis=2).max()
    assert dist.max() <= v * cfg.root_tau_s * FPS
    assert dist.max() <= 4.0
    assert np.isfinite(res.world).all()


def test_a_fast_clip_is_not_played_faster_than_its_family_moves() -> None:
    """clip_max_rate: the family's fastest (p99.9) over each clip's own fast frames (p99), in [1, 2]; the engine
    warps each candidate within it, so a music that asks for 2x plays a fast clip at most at its bound."""
    from engine.choreography.clipindex import clip_max_rate

    ix = hand_index(n_clips=4, seed=5)
    frames = ix.frames.copy()
    c = 3  # clip 3's hand moves four times as fast as recorded elsewhere
    f0 = int(ix.clip_first[c])
    frames[f0: f0 + F, 1] = frames[f0, 1] + 4.0 * (frames[f0: f0 + F, 1] - frames[f0, 1])
    rate = clip_max_rate(frames, ix.clip_first, F, FPS, ["ballroom"] * 4)
    assert rate.shape == (4,) and np.all((rate >= 1.0) & (rate <= 2.0))
    assert rate[c] == pytest.approx(1.0, abs=0.05) and rate[:c].min() > 1.5
    # in the engine: with the bounds, clip 3 is never played faster than recorded; without them it would be
    args = dict(style=ix.style, density=ix.density, mid_beats=ix.mid_beats, beat_cum=ix.beat_cum,
                clip_perf=ix.clip_perf, clip_start=ix.clip_start, names=ix.names, family=["ballroom"] * 4)
    roots = np.stack([ix.clip_root(i) for i in range(4)])
    bounded = ClipIndex.from_clips(frames.reshape(4, F, 3, 3), roots, **args)
    free = ClipIndex.from_clips(frames.reshape(4, F, 3, 3), roots, max_rate=np.full(4, 2.0), **args)
    np.testing.assert_allclose(bounded.max_rate, rate)
    fastest = {}
    for name, index in (("bounded", bounded), ("free", free)):
        chor = engine(index, k=4, variant="choreograph")
        chor.step(window(ix.style[0], np.linspace(0.2, 0.8, 80)))
        seg = chor.segments[0]
        fastest[name] = float(np.diff(seg.pos[list(seg.clips).index(c)]).max())
    assert fastest["bounded"] <= rate[c] + 1e-6 and fastest["free"] > rate[c] + 0.03, fastest


def test_variety_keeps_one_performance_from_taking_the_dance() -> None:
    """Clips of three performances, the music's style exactly clip 0's: the paper's costs keep dancing
    performance 0; with the variety terms (the defaults) no performance makes more than half of 40 nodes, and
    the extra cost of a node is lambda_repeat times its performance's recent share."""
    style = np.zeros((6, STYLE_DIM), np.float32)
    style[:, 0] = [0.0, 3.0, 3.0, 0.5, 3.0, 3.0]
    ix = dataclasses.replace(hand_index(6, style=style), clip_perf=np.arange(6) % 3, names=["a", "b", "c"])
    paper = engine(ix, k=6, variant="no-retempo")
    varied = engine(ix, k=6, variant="no-retempo", **{k: getattr(EngineConfig(), k) for k in PAPER})
    counts = {}
    for name, chor in (("paper", paper), ("varied", varied)):
        perfs = [int(ix.clip_perf[chor.step(window(style[0])).clip]) for _ in range(40)]
        counts[name] = np.bincount(perfs, minlength=3) / 40
    assert counts["paper"].max() > 0.9
    assert counts["varied"].max() <= 0.5 and (counts["varied"] > 0).sum() >= 2
    share = varied.recent.share(ix.clip_perf)
    assert share.max() > 0 and np.allclose(varied.recent.share(np.array([0, 1, 2])).sum(), share[:3].sum())


def test_floor_lift_allows_the_lower_motion_at_the_switch_and_the_source_after() -> None:
    """floor_lift: the allowed depth decays with h0 from the lower of the two motions to the source's (capped at
    the floor); frames above it are not moved."""
    from engine.choreography.blend import floor_lift, inertial_weights

    h0, _ = inertial_weights(20, 6)
    src = np.full(20, -0.02)  # the new motion's toe 2 cm into the floor, as recorded
    low = np.full(20, -0.08)  # the blend takes it to 8 cm
    lift = floor_lift(low, src, -0.05, h0)  # the old motion's last frame stood 5 cm in
    assert lift[0] == pytest.approx(0.03)  # at the switch: down to the old motion's -0.05
    np.testing.assert_allclose(lift[6:], 0.06)  # once the switch has decayed: down to the source's -0.02
    assert np.all(np.diff(lift) >= -1e-12)  # no jump, no step back
    np.testing.assert_array_equal(floor_lift(np.zeros(20), src, -0.05, h0), np.zeros(20))  # above it: unmoved


def test_a_switch_takes_no_joint_further_below_the_floor_than_its_motions(tiny_index, random_models,
                                                                           clicks30) -> None:
    """Every frame of a dance: the lowest joint is no lower than the floor, the source motion's lowest joint there
    and the previous node's last frame allow (a continuing node plays its source as recorded)."""
    from engine.models.warper import sample_frames

    cfg = EngineConfig(k=16, lambda_s=0.2, **PAPER)  # type: ignore[arg-type]
    res = dance_array(Choreographer(tiny_index, random_models, cfg), clicks30)
    nodes, prev_low = 0, None
    for nd in res.nodes:
        src = sample_frames(tiny_index.clip_joints(nd.clip).astype(np.float64), nd.source_pos)
        src_root = sample_frames(tiny_index.clip_root(nd.clip).astype(np.float64), nd.source_pos)
        src_low = np.minimum(src_root[:, 1] + src[:, :, 1].min(axis=1), 0.0)
        low = nd.world[:, :, 1].min(axis=1)
        floor = src_low if prev_low is None else np.minimum(src_low, prev_low)
        assert np.all(low >= floor - 1e-4), (nd.t, float((floor - low).max()))
        nodes += prev_low is not None
        prev_low = float(low[-1])
    assert nodes > 10
