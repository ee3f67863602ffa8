"""Joins: a switch's offset decaying on a Hermite curve along the bones (none stretches), and the yaw lining clips up.

Offsetting every joint's position by its own decaying offset (position inertialization) moves the joints
of one limb by different amounts: for the third of a second the offset lasts, the limb's bones are longer
or shorter than the rig's, and putting that pose on the rig (the rotations the stream sends) swings the
hand or the foot by up to a third of a metre in one frame. Here the offset is a rotation of each bone
(from the parent joint to the child): at the switch each bone points where the old motion's bone would
point next, and that rotation decays to none, with its rate, over the blend; the pose is rebuilt from the
root outwards with the new motion's own bone lengths, so every frame is a pose the rig can take.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def inertial_weights(n: int, b: int) -> tuple[np.ndarray, np.ndarray]:
    """Decay of a switch's offset over the n frames of a node: (h0 (n,), h1 (n,)).

    An offset x0 (metres) changing at v0 (metres per frame) at frame 0 is x0 h0[i] + v0 h1[i] at frame
    i: the cubic Hermite curve from (x0, v0) to value and slope 0 at frame b (b = 0: no offset; frames
    i >= b carry none). h0 = 2s^3 - 3s^2 + 1, h1 = b (s^3 - 2s^2 + s), s = i / b.
    """
    h0, h1 = np.zeros(n), np.zeros(n)
    b = min(int(b), n)
    if b > 0:
        s = np.arange(b) / b
        h0[:b] = 2 * s**3 - 3 * s**2 + 1
        h1[:b] = b * (s**3 - 2 * s**2 + s)
    return h0, h1


def floor_lift(low: np.ndarray, src_low: np.ndarray, prev_low: float, h0: np.ndarray) -> np.ndarray:
    """(n,) metres to raise a switch's frames by, so that the blend puts no joint further below the floor (y = 0)
    than the motions it joins go: low (n,) the lowest joint's height of the blended frames; src_low (n,) the new
    source motion's, capped at 0 (above the floor it may blend down to it); prev_low the old motion's last. The
    allowed depth starts at the lower of the two motions' and follows the switch's decay h0 (n,) to the
    source's, so the lift is 0 where the blend stays above it and never jumps at the switch."""
    allowed = src_low + h0 * np.minimum(prev_low - src_low, 0.0)
    return np.maximum(allowed - low, 0.0)


def inertial_offset(off: np.ndarray, rate: np.ndarray, h0: np.ndarray, h1: np.ndarray) -> np.ndarray:
    """(n, ...) offsets from a switch's offset ``off`` (...) and its rate ``rate`` (... per frame).

    Per component the rate is clamped so that the offset's size never grows and never overshoots
    zero (on the Hermite curve that means b * rate / off within [-3, 0]; b = len of the non-zero h0):
    the old motion's momentum carries on where it heads towards the new motion, and a foot that was
    going down fast is not driven on through the floor.
    """
    b = int(np.count_nonzero(h0))
    if b == 0:
        return np.zeros(h0.shape + off.shape)
    m = rate * b
    m = np.where(off > 0, np.clip(m, -3 * off, 0.0), np.clip(m, 0.0, -3 * off))
    shape = (-1,) + (1,) * off.ndim
    return h0.reshape(shape) * off + h1.reshape(shape) * (m / b)


def _rotvec_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 3) the rotation vector (axis * angle) turning directions ``a`` onto ``b`` (..., 3) the short way
    (zero for a zero-length or opposite-degenerate pair)."""
    na = np.linalg.norm(a, axis=-1, keepdims=True)
    nb = np.linalg.norm(b, axis=-1, keepdims=True)
    ua = np.divide(a, na, out=np.zeros_like(a), where=na > 1e-9)
    ub = np.divide(b, nb, out=np.zeros_like(b), where=nb > 1e-9)
    axis = np.cross(ua, ub)
    s = np.linalg.norm(axis, axis=-1, keepdims=True)
    c = np.sum(ua * ub, axis=-1, keepdims=True)
    angle = np.arctan2(s, c)
    return np.divide(axis, s, out=np.zeros_like(axis), where=s > 1e-12) * angle


def _rotate(v: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Vectors ``v`` (..., 3) rotated by rotation vectors ``r`` (..., 3) (Rodrigues)."""
    angle = np.linalg.norm(r, axis=-1, keepdims=True)
    k = np.divide(r, angle, out=np.zeros_like(r), where=angle > 1e-12)
    c, s = np.cos(angle), np.sin(angle)
    return v * c + np.cross(k, v) * s + k * np.sum(k * v, axis=-1, keepdims=True) * (1.0 - c)


def _bones(pose: np.ndarray, parents: Sequence[int]) -> np.ndarray:
    """(..., J, 3) each joint's vector from its parent (the root's: zero)."""
    p = np.asarray([max(q, 0) for q in parents])
    b = pose - pose[..., p, :]
    b[..., [j for j, q in enumerate(parents) if q < 0], :] = 0.0
    return b


def _rebuild(bones: np.ndarray, parents: Sequence[int], root: np.ndarray, order: Sequence[int]) -> np.ndarray:
    """Joints from bone vectors (..., J, 3), the root joint at ``root`` (..., 3), parents before children."""
    out = np.empty_like(bones)
    for j in order:
        q = parents[j]
        out[..., j, :] = root if q < 0 else out[..., q, :] + bones[..., j, :]
    return out


def topological(parents: Sequence[int]) -> list[int]:
    """Joint indices with every parent before its children."""
    order: list[int] = []
    placed: set[int] = set()
    while len(order) < len(parents):
        for j, q in enumerate(parents):
            if j not in placed and (q < 0 or q in placed):
                order.append(j)
                placed.add(j)
    return order


def bone_inertialization(new: np.ndarray, last: np.ndarray, last_vel: np.ndarray, parents: Sequence[int],
                         h0: np.ndarray, h1: np.ndarray, order: Sequence[int] | None = None) -> np.ndarray:
    """(n, J, 3) root-relative joints: the new motion ``new`` (n, J, 3) joined to the old one, whose last frame
    was ``last`` (J, 3) moving at ``last_vel`` (J, 3) per frame, by bone rotations that decay with the Hermite
    weights (h0, h1) of ``inertial_weights``.

    At frame 0 each bone points where the old motion's would next (``last + last_vel``) and turns at the old
    motion's rate; the offset rotation (per bone: its angle and its rate, clamped per component so it never
    grows or overshoots, as inertial_offset does) decays to none at the end of the blend. The root joint stays
    where the new motion has it; each bone's length starts at the old motion's last (its extrapolation would
    stretch a bone that turns fast) and goes over to the new
    motion's with the same weights (on a rig of fixed bones nothing changes). Frames past the blend are ``new``
    exactly."""
    n = new.shape[0]
    b = int(np.count_nonzero(h0))
    if b == 0 or n == 0:
        return new.copy()
    order = topological(parents) if order is None else order
    bn = _bones(new, parents)  # (n, J, 3)
    target = _bones(last + last_vel, parents)  # where the old bones would point next
    before = _bones(last, parents)
    r0 = _rotvec_between(bn[0], target)  # (J, 3) offset at the switch
    w_old = _rotvec_between(before, target)  # the old bones' rotation per frame
    w_new = _rotvec_between(bn[0], bn[1]) if n > 1 else np.zeros_like(r0)
    off = inertial_offset(r0, w_old - w_new, h0, h1)  # (n, J, 3)
    k = min(b, n)
    turned = _rotate(bn[:k], off[:k])
    length = np.linalg.norm(bn[:k], axis=-1, keepdims=True)
    want = length + h0[:k, None, None] * (np.linalg.norm(before, axis=-1, keepdims=True)[None] - length[:1])
    turned = turned * np.divide(want, length, out=np.ones_like(length), where=length > 1e-9)
    out = new.copy()
    root = [j for j, q in enumerate(parents) if q < 0][0]
    out[:k] = _rebuild(turned, parents, new[:k, root], order)
    return out


def yaw_matrix(theta: np.ndarray) -> np.ndarray:
    """(...,) angles -> (..., 3, 3) rotations about y: x' = c x + s z, z' = -s x + c z."""
    c, s = np.cos(theta), np.sin(theta)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def yaw_rotate(p: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Poses p (K, J, 3) each turned about y by its angle theta (K,): ``yaw_matrix(theta)`` applied, written out
    (the same numbers as the matrix product, bit for bit, at a tenth of einsum's time for K = 512)."""
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    x, z = p[..., 0], p[..., 2]
    out = np.empty(p.shape, np.result_type(p, c))
    out[..., 0] = c * x + s * z
    out[..., 1] = p[..., 1]
    out[..., 2] = -s * x + c * z
    return out


def best_yaw(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Yaw that best maps poses p (..., J, 3) onto q (J, 3) in least squares (about the y axis)."""
    a = (q[..., 0] * p[..., 0] + q[..., 2] * p[..., 2]).sum(-1)
    b = (q[..., 0] * p[..., 2] - q[..., 2] * p[..., 0]).sum(-1)
    return np.arctan2(b, a)
