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
import numpy as np

__all__ = ["LAGS", "MAX_R", "correlated_products", "lag_one", "padded_scratch"]

LAGS = 4      # correlation truncated beyond this many pixels (rho(5) < 0.01 for r <= 0.83)
# (:func:`correlated_products` unrolls its four taps)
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
def padded_scratch(P):
    """Zeroed scratch of :func:`correlated_products` for patches of P x P pixels: (4, (P + 2 LAGS)^2)."""
    Q = P + 2 * LAGS
    return np.zeros((4, Q * Q))


@numba.njit(inline="always")
def _lag_weights(r):
    """``r^(d^2)`` for the lags d = 1..4 (:data:`LAGS`), by products."""
    r2 = r * r
    r4 = r2 * r2
    r8 = r4 * r4
    return r, r4, r8 * r, r8 * r8


@numba.njit(inline="always")
def correlated_products(cw, P, rx, ry, pad):
    """``(m_xx, m_xy, m_yy)``: ``c_a^T R c_b`` of the shift rows ``c_x = cw[0]``, ``c_y = cw[1]``.

    ``cw`` is (4, n) scratch: rows 0 and 1 hold ``c_x`` and ``c_y`` (the
    shift estimate's weights of the pixel errors, see the module's
    derivation).  ``pad`` is :func:`padded_scratch`.  Multiplied by
    ``sigma^2`` the result is the shift covariance under the correlation
    ``R`` of ``(rx, ry)``.

    ``R c`` is the separable convolution of the patch image ``c`` by
    ``r^(d^2)`` along x, then along y, the patch padded by :data:`LAGS`
    zeros on every side (``Q`` pixels to a padded row) that stand for the
    pixels beyond it: no test per tap, and the loops vectorise.  The
    padding of ``pad`` is never written, so it stays zero from call to call.
    """
    n = P * P
    ca, cb = cw[0], cw[1]
    if rx == 0.0 and ry == 0.0:
        mxx = mxy = myy = 0.0
        for k in range(n):
            mxx += ca[k] * ca[k]
            mxy += ca[k] * cb[k]
            myy += cb[k] * cb[k]
        return mxx, mxy, myy
    Q = P + 2 * LAGS
    pa, pb, ta, tb = pad[0], pad[1], pad[2], pad[3]
    for j in range(P):
        b = (j + LAGS) * Q + LAGS
        for i in range(P):
            pa[b + i] = ca[j * P + i]
            pb[b + i] = cb[j * P + i]
    lo = LAGS * Q  # the patch's rows, padding columns included
    hi = (LAGS + P) * Q
    f1, f2, f3, f4 = _lag_weights(rx)
    for k in range(lo, hi):
        ta[k] = (pa[k] + f1 * (pa[k - 1] + pa[k + 1]) + f2 * (pa[k - 2] + pa[k + 2])
                 + f3 * (pa[k - 3] + pa[k + 3]) + f4 * (pa[k - 4] + pa[k + 4]))
        tb[k] = (pb[k] + f1 * (pb[k - 1] + pb[k + 1]) + f2 * (pb[k - 2] + pb[k + 2])
                 + f3 * (pb[k - 3] + pb[k + 3]) + f4 * (pb[k - 4] + pb[k + 4]))
    f1, f2, f3, f4 = _lag_weights(ry)
    q1, q2, q3, q4 = Q, 2 * Q, 3 * Q, 4 * Q
    mxx = mxy = myy = 0.0
    for k in range(lo, hi):
        ra = (ta[k] + f1 * (ta[k - q1] + ta[k + q1]) + f2 * (ta[k - q2] + ta[k + q2])
              + f3 * (ta[k - q3] + ta[k + q3]) + f4 * (ta[k - q4] + ta[k + q4]))
        rb = (tb[k] + f1 * (tb[k - q1] + tb[k + q1]) + f2 * (tb[k - q2] + tb[k + q2])
              + f3 * (tb[k - q3] + tb[k + q3]) + f4 * (tb[k - q4] + tb[k + q4]))
        mxx += pa[k] * ra
        mxy += pb[k] * ra
        myy += pb[k] * rb
    return mxx, mxy, myy
