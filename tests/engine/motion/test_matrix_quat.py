"""matrix_quat gives scipy's Rotation.from_matrix(...).as_quat() bit for bit (serving imports no scipy.spatial)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from engine.motion.bones import matrix_quat


def test_matches_scipy_bit_for_bit() -> None:
    r = Rotation.random(5000, random_state=7).as_matrix()
    edge = Rotation.from_rotvec([[np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi], [0, 0, 0], [1e-9, 0, 0]]).as_matrix()
    nearly = r[:200] * (1 + 1e-7)  # not orthogonal: replaced by the nearest rotation first, as scipy does
    m = np.concatenate([r, edge, nearly])
    np.testing.assert_array_equal(matrix_quat(m), Rotation.from_matrix(m).as_quat())


def test_refuses_reflections() -> None:
    with pytest.raises(ValueError, match="determinant"):
        matrix_quat(np.diag([1.0, 1.0, -1.0])[None])
