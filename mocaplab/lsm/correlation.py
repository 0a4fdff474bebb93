"""Shift covariance of least squares matching under spatially correlated residuals.

The shift sigma of Gruen (1985), ``sigma0 sqrt(Q_a0a0)``, holds when the
grey-value errors are independent from pixel to pixel.  Real image errors
are not: interpolation, optical blur, demosaicing, compression and a
geometric model that does not quite fit the surface leave residuals that
are smooth over a few pixels, and the matcher then claims several times
more precision than it has.

Convention: the patch pixels run row by row (y outer, x inner), ``P`` to a
row, as the kernels' patches do.

Derivation
----------
At the solution the shift estimate is linear in the grey-value errors
``e`` (n,): ``d = C e`` with ``C = (A^T W A)^-1 A^T W`` restricted to its
two shift rows ``c_x, c_y`` (n,), ``A`` the design matrix and ``W`` the
pixel weights.  With errors of covariance ``sigma^2 R`` (``R`` their
correlation matrix) the law of error propagation gives

    Sigma_d = sigma^2 C R C^T,        (Sigma_d)_ab = sigma^2 c_a^T R c_b,

(Koch 1999, *Parameter Estimation and Hypothesis Testing in Linear Models*,
2nd ed., the law of error propagation applied to the least squares
estimate), which for ``R = I`` is Gruen's ``sigma^2 Q`` of the shifts.
The factor ``c_a^T R c_a / c_a^T c_a`` is the number of observations over
the effective number of independent ones for that shift; for the mean of
the patch (``c = 1 / n``) it is the effective sample size of correlated
data, ``n / n_eff = sum_d rho(d) (1 - |d| / n)`` (Bretherton, Widmann,
Dymnikov, Wallace & Blade 1999, "The effective number of spatial degrees
of freedom of a time-varying field", J. Climate 12).

``R`` is estimated from the residuals ``v`` of the patch itself.  Their
correlations one pixel apart along x and along y (:func:`lag_one`) fix a
separable Gaussian correlation function ``rho(dx, dy) = r_x^(dx^2)
r_y^(dy^2)``, which is positive definite for any ``r`` in [0, 1), so that
``C R C^T`` is a covariance; it is exact for white noise blurred by a
Gaussian (sigma ``s`` gives ``r = exp(-1 / (4 s^2))``) and a one-number
description of the smoothness of anything else.  Negative lag-one
correlations (noise that alternates from pixel to pixel, or sampling
scatter about zero of white residuals) are taken as zero: the covariance
is never made smaller than Gruen's, and stays Gruen's for white noise.
With ``R`` separable, ``R c`` is two one-dimensional convolutions of the
patch image ``c`` (:func:`correlated_products`), truncated at :data:`LAGS`
pixels.
"""

from __future__ import annotations

import numba

__all__ = ["LAGS", "MAX_R", "correlated_products", "lag_one"]

LAGS = 4      # correlation truncated beyond this many pixels (rho(5) < 0.01 for r <= 0.83)
# (:func:`_smooth` unrolls its four taps)
MAX_R = 0.95  # lag-one correlations above this are taken as this (r^(d^2) then still decays)


@numba.njit(inline="always")
def lag_one(v, wk, P):
    """``(r_x, r_y)``: the correlation of the residuals ``v`` (n,) one pixel apart along x and y.

    ``r = sum v_k v_l / sum (v_k^2 + v_l^2) / 2`` over the pairs of
    neighbouring patch pixels that both have weight ``wk`` (n,) > 0, in [0,
    :data:`MAX_R`] (negative values are taken as 0).
    """
    nx = dx = ny = dy = 0.0
    for j in range(P):
        for i in range(P):
            k = j * P + i
            if wk[k] <= 0.0:
                continue
            if i + 1 < P and wk[k + 1] > 0.0:
                nx += v[k] * v[k + 1]
                dx += 0.5 * (v[k] * v[k] + v[k + 1] * v[k + 1])
            if j + 1 < P and wk[k + P] > 0.0:
                ny += v[k] * v[k + P]
                dy += 0.5 * (v[k] * v[k] + v[k + P] * v[k + P])
    rx = min(max(nx / dx, 0.0), MAX_R) if dx > 0.0 else 0.0
    ry = min(max(ny / dy, 0.0), MAX_R) if dy > 0.0 else 0.0
    return rx, ry


@numba.njit(inline="always")
def _smooth(c, P, rx, ry, tmp, out):
    """``out = R c`` for the separable Gaussian correlation of :func:`lag_one`'s ``(rx, ry)``.

    ``c``, ``tmp``, ``out`` are (n,) patch images; pixels beyond the patch
    count as zero.
    """
    kx1, ky1 = rx, ry
    kx2, ky2 = rx ** 4, ry ** 4
    kx3, ky3 = rx ** 9, ry ** 9
    kx4, ky4 = rx ** 16, ry ** 16
    for j in range(P):
        b = j * P
        for i in range(P):
            s = c[b + i]
            for d, f in ((1, kx1), (2, kx2), (3, kx3), (4, kx4)):
                if i - d >= 0:
                    s += f * c[b + i - d]
                if i + d < P:
                    s += f * c[b + i + d]
            tmp[b + i] = s
    for j in range(P):
        for i in range(P):
            s = tmp[j * P + i]
            for d, f in ((1, ky1), (2, ky2), (3, ky3), (4, ky4)):
                if j - d >= 0:
                    s += f * tmp[(j - d) * P + i]
                if j + d < P:
                    s += f * tmp[(j + d) * P + i]
            out[j * P + i] = s


@numba.njit(inline="always")
def correlated_products(cw, P, rx, ry):
    """``(m_xx, m_xy, m_yy)``: ``c_a^T R c_b`` of the shift rows ``c_x = cw[0]``, ``c_y = cw[1]``.

    ``cw`` is (4, n) scratch: rows 0 and 1 hold ``c_x`` and ``c_y`` (the
    shift estimate's weights of the pixel errors, see the module's
    derivation), rows 2 and 3 are overwritten.  Multiplied by ``sigma^2``
    the result is the shift covariance under the correlation ``R`` of
    ``(rx, ry)``.
    """
    n = cw.shape[1]
    ca, cb, tmp, rc = cw[0], cw[1], cw[2], cw[3]
    if rx == 0.0 and ry == 0.0:
        mxx = mxy = myy = 0.0
        for k in range(n):
            mxx += ca[k] * ca[k]
            mxy += ca[k] * cb[k]
            myy += cb[k] * cb[k]
        return mxx, mxy, myy
    _smooth(ca, P, rx, ry, tmp, rc)
    mxx = mxy = 0.0
    for k in range(n):
        mxx += ca[k] * rc[k]
        mxy += cb[k] * rc[k]
    _smooth(cb, P, rx, ry, tmp, rc)
    myy = 0.0
    for k in range(n):
        myy += cb[k] * rc[k]
    return mxx, mxy, myy
