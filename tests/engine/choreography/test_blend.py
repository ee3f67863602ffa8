"""The joins' geometry (engine.choreography.blend): yaw turns written out as the matrix product they stand for."""

from __future__ import annotations

import numpy as np

from engine.choreography.blend import best_yaw, yaw_matrix, yaw_rotate


def test_yaw_rotate_is_the_yaw_matrix_product_bit_for_bit() -> None:
    rng = np.random.default_rng(7)
    for dtype in (np.float64, np.float32):
        p = rng.normal(size=(64, 21, 3)).astype(dtype)
        theta = rng.uniform(-np.pi, np.pi, 64)
        np.testing.assert_array_equal(yaw_rotate(p, theta), np.einsum("kij,kpj->kpi", yaw_matrix(theta), p))


def test_best_yaw_undoes_a_turn() -> None:
    rng = np.random.default_rng(8)
    q = rng.normal(size=(21, 3))
    theta = np.array([0.3, -2.0, 1.4])
    turned = yaw_rotate(np.broadcast_to(q, (3, 21, 3)), -theta)
    np.testing.assert_allclose(best_yaw(turned, q), theta, atol=1e-9)


def test_a_node_continues_only_the_next_node_of_its_candidate() -> None:
    """Node.continues: same segment, same clip, the next of the segment's nodes; anything else is a join."""
    from engine.choreography.nodes import Node

    def node(t: int, clip: int, seg: int, a: int) -> Node:
        z = np.zeros((20, 3, 3))
        return Node(t, z, z, z[:, 0], np.zeros(0, np.int64), clip, seg, a, 0.0, 1, np.zeros(20))

    prev = node(5, 7, 4, 1)
    assert node(6, 7, 4, 2).continues(prev)
    assert not node(6, 8, 4, 2).continues(prev)  # another clip
    assert not node(6, 7, 5, 1).continues(prev)  # the same clip warped in a newer segment
    assert not node(6, 7, 4, 1).continues(prev)  # the same node again
    assert not node(6, 7, 4, 3).continues(prev)  # a node skipped
