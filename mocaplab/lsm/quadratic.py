"""The second-order geometric model of least squares matching (the paper, section 2.2).

An affine patch (Gruen 1985) is exact for a plane seen by two cameras; on a
curved surface the mapping between the views bends across the patch, and
the affine solution is biased by about the curvature times the patch's
second moment.  After the affine solution of :mod:`mocaplab.lsm.kernel`,
:func:`gauss_newton` adds the second-order terms::

    x' = a0 + a1 x + a2 y + a3 x^2 + a4 x y + a5 y^2
    y' = b0 + b1 x + b2 y + b3 x^2 + b4 x y + b5 y^2

and solves Gruen's observation equations ``g_T(x, y) - e(x, y) = r0 + r1
g_S(x', y')`` for all 14 parameters by forward-additive Gauss-Newton, with
the cubic spline of :mod:`mocaplab.lsm.spline` for the values and gradients
of the search image.  ``(x, y)`` are template pixels relative to the patch
centre.
"""

from __future__ import annotations

from collections import namedtuple

import numba
import numpy as np

from ..compiled import FASTMATH
from .correlation import correlated_products, lag_one
from .linalg import cholesky, solve
from .spline import inside, spline_weights, taps_grad

__all__ = ["SecondOrderWork", "gauss_newton", "monomials"]

# Numba's disk cache knows only this file: the compiled helpers inlined here from
# correlation.py, linalg.py, spline.py are not part of its key, so this digest of those files (checked by
# tests/test_compiled_caches.py) changes this file, and so the cache, when they change.
INLINED_FROM = ("correlation.py", "linalg.py", "spline.py")
INLINED_DIGEST = "06c47f9a85f84aa9"


SecondOrderWork = namedtuple("SecondOrderWork", "mono per N L rhs sol q wts idx cw G")
SecondOrderWork.__doc__ = """Scratch space of :func:`gauss_newton` for patches of n pixels.

mono : (15, n) the monomials ``x^a y^b`` (a + b <= 4) of the patch pixels, row
    ``(a + b)(a + b + 1) / 2 + b``
per : (14, n) per-pixel products that the normal matrix sums
N, L : (14, 14) normal matrix and its Cholesky factor
rhs, sol : (14,) right-hand side and solution
q : (14,) the parameters ``a0..a5, b0..b5, r0, r1``: the start in, the solution out
wts, idx : (16, n), (n,) spline weights and tap offsets (may be shared with other kernels)
cw : (4, n) scratch of :func:`mocaplab.lsm.correlation.correlated_products` (may be shared)
G : (15, 3) the sums of the monomials times the geometric products (see :func:`_normal_sums`)
"""


@numba.njit(inline="always")
def monomials(half, mono):
    """The monomials of the patch ``[-half, half]^2`` into ``mono`` (15, n) (see :class:`SecondOrderWork`).

    The pixels run row by row (y outer, x inner), as the template patch does.
    """
    k = 0
    for yy in range(-half, half + 1):
        for xx in range(-half, half + 1):
            for d in range(5):
                for b in range(d + 1):
                    mono[d * (d + 1) // 2 + b, k] = float(xx) ** (d - b) * float(yy) ** b
            k += 1


@numba.njit(inline="always")
def _dots3(A, ra, B, rb0, rb1, rb2, n):
    """``(A[ra] . B[rb0], A[ra] . B[rb1], A[ra] . B[rb2])`` over the first ``n`` columns.

    Each sum runs in four interleaved lanes (columns k, k + 1, k + 2, k + 3),
    added pairwise at the end: a fixed order the compiler may vectorise
    without reassociating (the kernels do not allow it, see
    :data:`mocaplab.compiled.FASTMATH`); one chain per sum would wait on
    every addition.
    """
    a0 = a1 = a2 = a3 = 0.0
    b0 = b1 = b2 = b3 = 0.0
    c0 = c1 = c2 = c3 = 0.0
    n4 = n - n % 4
    for k in range(0, n4, 4):
        m0, m1, m2, m3 = A[ra, k], A[ra, k + 1], A[ra, k + 2], A[ra, k + 3]
        a0 += B[rb0, k] * m0
        a1 += B[rb0, k + 1] * m1
        a2 += B[rb0, k + 2] * m2
        a3 += B[rb0, k + 3] * m3
        b0 += B[rb1, k] * m0
        b1 += B[rb1, k + 1] * m1
        b2 += B[rb1, k + 2] * m2
        b3 += B[rb1, k + 3] * m3
        c0 += B[rb2, k] * m0
        c1 += B[rb2, k + 1] * m1
        c2 += B[rb2, k + 2] * m2
        c3 += B[rb2, k + 3] * m3
    for k in range(n4, n):
        mk = A[ra, k]
        a0 += B[rb0, k] * mk
        b0 += B[rb1, k] * mk
        c0 += B[rb2, k] * mk
    return (a0 + a1) + (a2 + a3), (b0 + b1) + (b2 + b3), (c0 + c1) + (c2 + c3)


@numba.njit(inline="always")
def _normal_sums(mono, per, n, N14, rhs, G):
    """The upper triangle of the normal matrix ``N14`` and the right-hand side ``rhs`` from the
    per-pixel products ``per`` (see :func:`gauss_newton`).

    An entry of the geometric blocks is the sum of a monomial times gx^2, gx gy
    or gy^2, and the 21 pairs of the six monomials of degree <= 2 have the 15
    monomials of degree <= 4 as their products: those 45 sums (``G``, (15, 3))
    fill all 63 entries.
    """
    for r in range(15):
        G[r, 0], G[r, 1], G[r, 2] = _dots3(mono, r, per, 0, 1, 2, n)
    for a in range(6):
        ea = (0, 1, 0, 2, 1, 0)[a]
        fa = (0, 0, 1, 0, 1, 2)[a]
        for b in range(a, 6):
            d = ea + fa + (0, 1, 0, 2, 1, 0)[b] + (0, 0, 1, 0, 1, 2)[b]
            row = d * (d + 1) // 2 + fa + (0, 0, 1, 0, 1, 2)[b]
            N14[a, b] = G[row, 0]
            N14[a, 6 + b] = G[row, 1]
            N14[b, 6 + a] = G[row, 1]
            N14[6 + a, 6 + b] = G[row, 2]
        c0, c1, c2 = _dots3(mono, a, per, 3, 4, 5, n)
        c3, c4, c5 = _dots3(mono, a, per, 6, 10, 11, n)
        N14[a, 12] = c0
        N14[6 + a, 12] = c1
        N14[a, 13] = c2
        N14[6 + a, 13] = c3
        rhs[a] = c4
        rhs[6 + a] = c5
    c0, c1, c2 = _dots3(mono, 0, per, 7, 8, 9, n)
    c3, c4, _ = _dots3(mono, 0, per, 12, 13, 13, n)
    N14[12, 12] = c0
    N14[12, 13] = c1
    N14[13, 13] = c2
    rhs[12] = c3
    rhs[13] = c4


@numba.njit(cache=True, fastmath=FASTMATH)
def gauss_newton(f, W, box, t, wk, sw, iters, tol, line, work):
    """Gruen's forward Gauss-Newton with the second-order geometric model, from ``work.q``'s start.

    Parameters
    ----------
    f : ndarray, shape (H * W,)
        Spline coefficients of the search image, flattened row by row.
    W : int
        The search image's width.
    box : tuple of 4 float
        Where samples may lie (:func:`mocaplab.lsm.spline.sample_box`).
    t : ndarray, shape (n,)
        The template patch (row by row, as ``work.mono``).
    wk : ndarray, shape (n,)
        Pixel weights (0 or 1), summing to ``sw``.
    iters : int
        Iteration cap.
    tol : float
        Convergence: shift update below this many pixels (one more pass then
        evaluates the residuals and the normal matrix at the solution).
    line : tuple of 3 float
        ``(a, b, c)`` of an epipolar line ``a x + b y + c = 0`` (``a^2 + b^2 =
        1``) that keeps the centre on it, or zeros for none.
    work : SecondOrderWork
        ``work.q`` holds ``a0..a5, b0..b5, r0, r1``: the start in, the solution out.

    Returns
    -------
    ok : bool
        False when the patch left the image (``sigma0`` NaN) or the normal
        equations are singular.
    sigma0 : float
        A-posteriori standard deviation of unit weight (grey levels).
    cov : tuple of 3 float
        ``(v_a0a0, v_a0b0, v_b0b0)``, the covariance of the shift ``(a0, b0)``
        (px^2): ``sigma0^2 C R C^T`` of the shift rows ``C`` of ``N^-1 A^T W``
        and the residuals' spatial correlation ``R``
        (:mod:`mocaplab.lsm.correlation`); ``sigma0^2 N^-1`` for white
        residuals.

    Notes
    -----
    The normal matrix is built from sums of the monomials weighted by the
    per-pixel products in ``work.per``, since every entry of the geometric
    blocks is such a monomial times gx^2, gx gy or gy^2.
    """
    mono, per, N14, L14, rhs, sol, q = work.mono, work.per, work.N, work.L, work.rhs, work.sol, work.q
    wts, idx = work.wts, work.idx
    la, lb, lc = line
    n = t.shape[0]
    m = 14
    s0 = np.nan
    for it in range(iters + 1):
        vtv = 0.0
        r0, r1 = q[12], q[13]
        within = True
        for k in range(n):
            x, y = mono[1, k], mono[2, k]
            X = q[0] + q[1] * x + q[2] * y + q[3] * mono[3, k] + q[4] * mono[4, k] + q[5] * mono[5, k]
            Y = q[6] + q[7] * x + q[8] * y + q[9] * mono[3, k] + q[10] * mono[4, k] + q[11] * mono[5, k]
            within &= inside(box, X, Y)
            spline_weights(W, X, Y, wts, idx, k)
        if not within:
            return False, s0, (np.nan, np.nan, np.nan)
        for k in range(n):
            v, gx, gy = taps_grad(f, W, wts, idx, k)
            w = wk[k]
            b0 = r1 * gx
            b1 = r1 * gy
            res = t[k] - (r0 + r1 * v)
            wb0 = w * b0
            wb1 = w * b1
            per[0, k] = wb0 * b0
            per[1, k] = wb0 * b1
            per[2, k] = wb1 * b1
            per[3, k] = wb0
            per[4, k] = wb1
            per[5, k] = wb0 * v
            per[6, k] = wb1 * v
            per[7, k] = w
            per[8, k] = w * v
            per[9, k] = w * v * v
            per[10, k] = wb0 * res
            per[11, k] = wb1 * res
            per[12, k] = w * res
            per[13, k] = w * v * res
            vtv += w * res * res
        _normal_sums(mono, per, n, N14, rhs, work.G)
        for a in range(m):
            for b in range(a):
                N14[a, b] = N14[b, a]
        s0 = np.sqrt(vtv / (sw - m))
        if not cholesky(N14, L14, m, 1e-13):
            return False, s0, (np.nan, np.nan, np.nan)
        if it == iters:
            break
        solve(L14, rhs, sol, m)
        for a in range(m):
            q[a] += sol[a]
        if la * la + lb * lb > 0.5:  # keep the centre on the epipolar line
            dist = la * q[0] + lb * q[6] + lc
            q[0] -= la * dist
            q[6] -= lb * dist
        if sol[0] * sol[0] + sol[6] * sol[6] < tol * tol:
            # one more pass for the residuals and the normal matrix at the solution
            iters = it + 1
    # the shift rows of N^-1 A^T W, pixel by pixel, from the products in per
    cw = work.cw
    P = int(np.sqrt(n) + 0.5)
    for r in range(2):
        for a in range(m):
            rhs[a] = 1.0 if a == 6 * r else 0.0
        solve(L14, rhs, sol, m)
        for k in range(n):
            c = sol[12] * per[7, k] + sol[13] * per[8, k]
            for j in range(6):
                c += (sol[j] * per[3, k] + sol[6 + j] * per[4, k]) * mono[j, k]
            cw[r, k] = c
    for k in range(n):
        cw[2, k] = per[12, k]
    rx, ry = lag_one(cw[2], wk, P)
    mxx, mxy, myy = correlated_products(cw, P, rx, ry)
    s2 = s0 * s0
    return True, s0, (s2 * mxx, s2 * mxy, s2 * myy)
