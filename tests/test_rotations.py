import cv2
import numpy as np
import pytest

from mocaplab.errors import ShapeError
from mocaplab.rotations import check_rotation, matrix_from_rotvec, rotvec_from_matrix, skew


def test_rotvec_round_trip(rng):
    rv = rng.normal(size=(1000, 3))
    rv *= (rng.uniform(0, np.pi - 1e-3, 1000) / np.linalg.norm(rv, axis=1))[:, None]
    R = matrix_from_rotvec(rv)
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.allclose(rotvec_from_matrix(R), rv, atol=1e-9)


def test_rotvec_near_zero_and_pi():
    for angle in (0.0, 1e-10, np.pi, np.pi - 1e-9):
        rv = np.array([0.6, -0.8, 0.0]) * angle
        back = rotvec_from_matrix(matrix_from_rotvec(rv))
        assert np.allclose(matrix_from_rotvec(back), matrix_from_rotvec(rv), atol=1e-8)


def test_rotation_matches_opencv(rng):

    rv = rng.normal(size=3)
    assert np.allclose(matrix_from_rotvec(rv), cv2.Rodrigues(rv)[0], atol=1e-12)


def test_skew_is_the_cross_product(rng):
    v, w = rng.normal(size=(2, 10, 3))
    assert np.allclose(skew(v) @ w[..., None], np.cross(v, w)[..., None])


def test_check_rotation_rejects_scaled_and_reflected_matrices():
    R = matrix_from_rotvec([0.1, 0.2, 0.3])
    assert check_rotation("R", R) is not None
    with pytest.raises(ShapeError, match="R: expected rotation"):
        check_rotation("R", R * 1.01)
    with pytest.raises(ShapeError, match="det"):
        check_rotation("R", -R)
    with pytest.raises(ShapeError, match=r"R: expected shape \(\.\.\., 3, 3\)"):
        rotvec_from_matrix(np.eye(4))
