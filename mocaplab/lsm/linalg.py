"""Small dense linear algebra for the matching kernels, compiled inline.

The normal equations of least squares matching (Gruen 1985; the paper,
section 2.2) are 6 x 6 (the affine model with the radiometric parameters
projected out) or 14 x 14 (the second-order model).  Systems that small are
solved in place by a Cholesky factorisation and two triangular solves on
preallocated scratch arrays, with no allocation and no call into LAPACK per
point.  Only the lower triangle of a factor is written and read.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["cholesky", "solve", "solve_reciprocal"]


@numba.njit(inline="always")
def cholesky(Hm, L, m, rtol):
    """Cholesky factor of the leading m x m block of Hm into L (lower triangle).

    False when a pivot falls below ``rtol`` times the trace (not positive
    definite enough to trust).
    """
    tr = 0.0
    for a in range(m):
        tr += Hm[a, a]
    for j in range(m):
        d = Hm[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if d <= rtol * tr:
            return False
        L[j, j] = np.sqrt(d)
        for i in range(j + 1, m):
            v = Hm[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v / L[j, j]
    return True


@numba.njit(inline="always")
def solve(L, g, x, m):
    """``x = (L L^T)^-1 g`` for the factor L of :func:`cholesky` (forward, then back substitution)."""
    for i in range(m):
        v = g[i]
        for k in range(i):
            v -= L[i, k] * x[k]
        x[i] = v / L[i, i]
    for i in range(m - 1, -1, -1):
        v = x[i]
        for k in range(i + 1, m):
            v -= L[k, i] * x[k]
        x[i] = v / L[i, i]


@numba.njit(inline="always")
def solve_reciprocal(L, Ld, g, x, m):
    """:func:`solve` with the reciprocals ``Ld`` of L's diagonal: no division on the chain."""
    for i in range(m):
        v = g[i]
        for k in range(i):
            v -= L[i, k] * x[k]
        x[i] = v * Ld[i]
    for i in range(m - 1, -1, -1):
        v = x[i]
        for k in range(i + 1, m):
            v -= L[k, i] * x[k]
        x[i] = v * Ld[i]
