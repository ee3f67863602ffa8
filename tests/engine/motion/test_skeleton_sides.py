"""THE side check: which Dance with Melody chain is the dancer's left (the data do not say).

Forward is found twice, independently of any side labels: from the feet (ankle -> toe) and from
the knees (a bent knee sits ahead of the line from hip to ankle). The two agree on real dances.
With y up in a right-handed frame the dancer's left is up x forward, and the joints named left_*
(chains 12-15 and 16-20 of the source) lie on that side. The foot point farther from the ankle is
the toe (source joint 11 / 20), the nearer one the heel (10 / 19).

Handedness itself cannot be read off a skeleton (a mirrored dancer is as plausible as the real
one); the check assumes the published frame is right-handed, as the project's files state.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from engine.motion.skeleton import DWM_SKELETON, DWM_SOURCE_INDEX, Skeleton, facing_direction, left_vector

S = DWM_SKELETON
EXTRA_PERFORMANCES = ("DANCE_T_5", "DANCE_W_12")  # beside the small library's waltz, rumba and cha-cha
KNEE_BENT_M = 0.06  # a knee this far (horizontally) off its hip-ankle line is clearly bent


def J(name: str) -> int:
    return S.index(name)


def knee_forward(world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the horizontal offset of the more bent knee from its hip-ankle line (T, 3), and
    whether that knee is clearly bent (T,)."""
    offs = []
    for side in ("left", "right"):
        h, k, a = (world[:, J(f"{side}_{n}")] for n in ("hip", "knee", "ankle"))
        d = a - h
        t = ((k - h) * d).sum(axis=1, keepdims=True) / np.maximum((d * d).sum(axis=1, keepdims=True), 1e-12)
        off = k - (h + t * d)
        off[:, 1] = 0.0
        offs.append(off)
    off = np.where((np.linalg.norm(offs[0], axis=1) >= np.linalg.norm(offs[1], axis=1))[:, None], offs[0], offs[1])
    return off, np.linalg.norm(off, axis=1) > KNEE_BENT_M


def lateral(world: np.ndarray) -> np.ndarray:
    """(T, 3) from the right hip and shoulder to the left ones (by the skeleton's names)."""
    return (world[:, J("left_hip")] + world[:, J("left_shoulder")]
            - world[:, J("right_hip")] - world[:, J("right_shoulder")])


@pytest.fixture(scope="module")
def dances(small_library, dwm_dir: Callable[[str], Path]) -> dict[str, np.ndarray]:
    """name -> (T, 21, 3) world positions in metres, y up, for five real performances."""
    from stream.storage.importers.dwm import read_performance

    out = {n: j + r[:, None, :] for n, j, r in zip(small_library.names, small_library.joints, small_library.root,
                                                   strict=True)}
    for name in EXTRA_PERFORMANCES:
        out[name] = read_performance(dwm_dir(name)).world()
    return out


# ------------------------------------------------------------------ the helpers on a made-up figure


def standing_figure(forward: np.ndarray) -> np.ndarray:
    """One frame of DWM_SKELETON standing, facing ``forward`` (horizontal), left = up x forward."""
    up = np.array([0.0, 1.0, 0.0])
    f = forward / np.linalg.norm(forward)
    left = np.cross(up, f)
    p = {"pelvis": 1.0 * up, "head_a": 1.55 * up, "head_b": 1.65 * up}
    for side, s in (("left", 1.0), ("right", -1.0)):
        x = s * left
        p[f"{side}_shoulder"] = 1.4 * up + 0.2 * x
        p[f"{side}_elbow"] = 1.15 * up + 0.25 * x
        p[f"{side}_wrist"] = 0.9 * up + 0.25 * x
        p[f"{side}_hand"] = 0.8 * up + 0.25 * x
        p[f"{side}_hip"] = 0.95 * up + 0.1 * x
        p[f"{side}_knee"] = 0.5 * up + 0.1 * x + 0.03 * f
        p[f"{side}_ankle"] = 0.08 * up + 0.1 * x
        p[f"{side}_heel"] = 0.02 * up + 0.1 * x - 0.04 * f
        p[f"{side}_toe"] = 0.02 * up + 0.1 * x + 0.15 * f
    return np.stack([p[n] for n in S.joint_names])[None]


@pytest.mark.parametrize("forward", [(0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (-0.6, 0.0, 0.8)])
def test_facing_and_left_on_a_standing_figure(forward):
    fwd = np.array(forward)
    fig = standing_figure(fwd)
    f = facing_direction(fig, S)
    np.testing.assert_allclose(f[0], fwd / np.linalg.norm(fwd), atol=1e-12)
    left = left_vector(f)
    assert (lateral(fig) * left).sum() > 0
    off, bent = knee_forward(fig)
    assert (off[0] * f[0]).sum() > 0


def test_left_of_facing_plus_z_is_plus_x():
    """Right-handed, y up: someone facing +z (towards a viewer looking down -z) has their left at +x."""
    np.testing.assert_allclose(left_vector(np.array([[0.0, 0.0, 1.0]])), [[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(left_vector(np.array([[1.0, 0.0, 0.0]])), [[0.0, 0.0, -1.0]])


def test_skeleton_is_a_mirror_pair():
    assert S.n_joints == 21 and len(DWM_SOURCE_INDEX) == 21
    assert S.joint_names[S.root] == "pelvis"
    for name in S.joint_names:
        if name.startswith("left_"):
            twin = "right_" + name[5:]
            lp, rp = S.joint_names[S.parents[J(name)]], S.joint_names[S.parents[J(twin)]]
            assert lp.replace("left_", "right_") == rp, (name, lp, rp)
    assert isinstance(Skeleton.from_json(S.to_json()), Skeleton) and Skeleton.from_json(S.to_json()) == S


# ------------------------------------------------------------------ on the real dances


def test_y_is_up(dances):
    for name, w in dances.items():
        head, pelvis = w[:, J("head_b"), 1], w[:, J("pelvis"), 1]
        feet = np.minimum(w[:, J("left_ankle"), 1], w[:, J("right_ankle"), 1])
        assert np.mean((head > pelvis) & (pelvis > feet)) > 0.99, name


def test_feet_and_knees_agree_on_forward(dances):
    for name, w in dances.items():
        feet = facing_direction(w, S)
        knee, bent = knee_forward(w)
        assert bent.mean() > 0.2, f"{name}: too few bent-knee frames to judge"
        agree = ((knee * feet).sum(axis=1) > 0)[bent].mean()
        assert agree > 0.9, f"{name}: feet and knees agree on forward in only {agree:.0%} of bent-knee frames"


def test_joints_named_left_are_on_the_dancers_left(dances):
    for name, w in dances.items():
        lat = lateral(w)
        by_feet = ((lat * left_vector(facing_direction(w, S))).sum(axis=1) > 0).mean()
        assert by_feet > 0.9, f"{name}: left_* on the left (forward from the feet) in only {by_feet:.0%} of frames"
        knee, bent = knee_forward(w)
        by_knees = ((lat * left_vector(knee)).sum(axis=1) > 0)[bent].mean()
        assert by_knees > 0.9, f"{name}: left_* on the left (forward from the knees) in only {by_knees:.0%}"


def test_the_toe_is_farther_from_the_ankle_than_the_heel(dances):
    for name, w in dances.items():
        for side in ("left", "right"):
            ankle = w[:, J(f"{side}_ankle")]
            heel = np.linalg.norm(w[:, J(f"{side}_heel")] - ankle, axis=1)
            toe = np.linalg.norm(w[:, J(f"{side}_toe")] - ankle, axis=1)
            # the foot points are noisy (heel 11-14 cm, toe 16-19 cm from the ankle, about 2 cm jitter)
            assert np.mean(toe > heel) > 0.75, (name, side)
            assert np.median(toe) > np.median(heel) + 0.02, (name, side)
