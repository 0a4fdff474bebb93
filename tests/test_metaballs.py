import numpy as np
import pytest

from mocaplab.body.metaballs import Metaballs, field, field_derivatives
from mocaplab.body.skeleton import default_skeleton
from mocaplab.errors import ShapeError
from mocaplab.rotations import matrix_from_rotvec


def random_balls(rng, parts=3, per=3):
    M = parts * per
    return Metaballs(np.repeat(np.arange(parts), per), rng.normal(0, 0.1, (M, 3)),
                     matrix_from_rotvec(rng.normal(0, 1, (M, 3))),
                     rng.uniform(0.03, 0.12, (M, 3)), np.where(np.arange(M) % per == 0, 1.0, 0.5))


def transforms(rng, parts=3):
    T = np.tile(np.eye(4), (parts, 1, 1))
    T[:, :3, :3] = matrix_from_rotvec(rng.normal(0, 1, (parts, 3)))
    T[:, :3, 3] = rng.normal(0, 0.2, (parts, 3))
    return T


def reference_field(balls, X, T):
    """Eq. 4-8 written plainly, one primitive at a time."""
    F = np.zeros(len(X))
    for i in range(len(balls)):
        R = T[balls.part[i], :3, :3] @ balls.axes[i]
        c = T[balls.part[i], :3, :3] @ balls.centre[i] + T[balls.part[i], :3, 3]
        for n, x in enumerate(X):
            q = R.T @ (x - c)
            d = sum((q[k] / balls.radii[i, k]) ** 2 for k in range(3))
            F[n] += balls.weight[i] * np.exp(-2.0 * d)
    return F


def test_field_equals_the_plain_formula(rng):
    balls, T = random_balls(rng), transforms(rng)
    X = rng.normal(0, 0.25, (40, 3))
    assert np.allclose(field(balls, X, T), reference_field(balls, X, T), rtol=1e-12)
    # an isolated unit primitive at its centre has the field of its weight
    one = Metaballs(np.array([0]), np.zeros((1, 3)), np.eye(3)[None], np.ones((1, 3)),
                    np.array([1.0]))
    assert np.isclose(field(one, np.zeros((1, 3)), np.eye(4)[None])[0], 1.0)
    assert np.isclose(field(one, [[1.0, 0, 0]], np.eye(4)[None])[0], np.exp(-2.0))


def test_gradient_and_radius_derivatives_match_finite_differences(rng):
    balls, T = random_balls(rng), transforms(rng)
    X = rng.normal(0, 0.2, (25, 3))
    F, G, D = field_derivatives(balls, X, T, radius_derivatives=True)
    assert np.allclose(F, field(balls, X, T))  # the same field with or without derivatives
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        num = (field(balls, X + e, T) - field(balls, X - e, T)) / (2 * h)
        assert np.allclose(G[:, k], num, atol=1e-7)
    for i in range(len(balls)):
        for k in range(3):
            r = balls.radii.copy()
            r[i, k] += h
            up = field(balls.with_radii(r), X, T)
            r[i, k] -= 2 * h
            down = field(balls.with_radii(r), X, T)
            assert np.allclose(D[:, i, k], (up - down) / (2 * h), atol=1e-6)
    assert np.abs(D).max() > 1e-3  # the derivatives are not trivially zero


def test_fields_of_one_part(rng):
    balls, T = random_balls(rng), transforms(rng)
    X = rng.normal(0, 0.2, (10, 3))
    total = field(balls, X, T)
    parts = sum(field(balls, X, T, parts=[p]) for p in range(3))
    assert np.allclose(total, parts)
    D = field_derivatives(balls, X, T, parts=[1], radius_derivatives=True).radii
    assert np.all(D[:, balls.part != 1] == 0) and np.any(D[:, balls.part == 1] != 0)


def test_shapes_are_checked():
    with pytest.raises(ShapeError, match="radii"):
        Metaballs(np.array([0]), np.zeros((1, 3)), np.eye(3)[None], np.ones((2, 3)), np.ones(1))


def test_field_moves_with_the_skeleton(rng):
    sk = default_skeleton()
    p = sk.part_index("thigh_l")
    balls = Metaballs(np.array([p]), np.array([[0.0, 0.0, -0.2]]), np.eye(3)[None],
                      np.array([[0.07, 0.07, 0.15]]), np.array([1.0]))
    th = sk.state_from_dict({"knee_l_flex": 0.5, "hip_l_flex": 0.4})
    T = sk.part_transforms(th)
    centre = T[p, :3, :3] @ balls.centre[0] + T[p, :3, 3]
    assert np.isclose(field(balls, centre[None], T)[0], 1.0)
