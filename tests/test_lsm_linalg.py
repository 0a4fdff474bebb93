"""The small Cholesky factorisation and solves of mocaplab.lsm.linalg against numpy."""

import numpy as np

from mocaplab.lsm.linalg import cholesky, solve, solve_reciprocal


def test_cholesky_and_solves_equal_numpy(rng):
    m = 6
    A = rng.normal(size=(m + 3, m + 3))
    Hm = A @ A.T + np.eye(m + 3)  # only the leading m x m block is factored
    g = rng.normal(size=m)
    L = np.zeros_like(Hm)
    assert cholesky(Hm, L, m, 1e-12)
    assert np.allclose(L[:m, :m], np.linalg.cholesky(Hm[:m, :m]), atol=1e-12)
    x, y = np.empty(m), np.empty(m)
    solve(L, g, x, m)
    solve_reciprocal(L, 1.0 / np.diag(L)[:m], g, y, m)
    expected = np.linalg.solve(Hm[:m, :m], g)
    assert np.allclose(x, expected, rtol=1e-10) and np.allclose(y, expected, rtol=1e-10)


def test_cholesky_refuses_a_near_singular_matrix(rng):
    v = rng.normal(size=(4, 1))
    Hm = v @ v.T + 1e-14 * np.eye(4)  # rank one
    assert not cholesky(Hm, np.zeros((4, 4)), 4, 1e-12)
