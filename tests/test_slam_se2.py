import math

import numpy as np
import pytest

from daslam.slam import se2


def test_compose_inverse_between_roundtrip():
    a, b = (1.0, 2.0, 0.5), (-0.3, 0.7, 2.9)
    ab = se2.compose(a, b)
    assert np.allclose(se2.to_matrix(ab), se2.to_matrix(a) @ se2.to_matrix(b))
    assert np.allclose(se2.between(a, ab), b)
    assert np.allclose(se2.compose(a, se2.inverse(a)), (0, 0, 0), atol=1e-12)
    assert np.allclose(se2.from_matrix(se2.to_matrix(b)), b)
    assert se2.wrap(3 * math.pi) == pytest.approx(-math.pi)
    assert se2.yaw_from_quat(*se2.quat_z(1.2)) == pytest.approx(1.2)


def test_transform_points_and_adjoint():
    p = (1.0, -1.0, math.pi / 2)
    pts = np.array([[1.0, 0.0], [0.0, 2.0]])
    assert np.allclose(se2.transform_points(p, pts), [[1.0, 0.0], [-1.0, -1.0]])
    # Ad(p) xi == log(p exp(xi) p^-1) for a small twist
    xi = np.array([1e-4, -2e-4, 3e-4])
    small = (xi[0], xi[1], xi[2])
    conj = se2.compose(se2.compose(p, small), se2.inverse(p))
    assert np.allclose(se2.adjoint(p) @ xi, conj, atol=1e-7)
