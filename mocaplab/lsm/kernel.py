"""The compiled least squares matching kernel (Gruen 1985; the paper, section 2.2).

For every point a template patch around ``template_xy`` is matched into the
search image by an affine geometric transformation (shift, rotation, shear,
scale: 6 parameters) and a radiometric one (offset and gain: 2 parameters),
minimising the sum of squared grey-value differences.  In Gruen's notation,
for each template pixel (x, y) of the patch, relative to its centre::

    g_T(x, y) - e(x, y) = r0 + r1 g_S(a0 + a1 x + a2 y, b0 + b1 x + b2 y)

Iterations use the inverse compositional formulation (Baker & Matthews 2004,
"Lucas-Kanade 20 years on") with the radiometric parameters projected out of
the steepest-descent images (their Part 3, linear appearance variation): the
Hessian is computed once per point from the template and each iteration
resamples only the search patch.  The minimum is that of the least squares
problem above.  Quality measures at the solution: the residuals
``v = g_T - (r0 + r1 g_S)`` give ``sigma0^2 = v^T v / (n - 8)``, and the
shift standard deviations are ``sigma0 sqrt(Q)`` of the normal equations with
the radiometric parameters eliminated (``Q = H^-1`` of the projected
problem, its translation block mapped by the affine part into the search
image), Gruen's ``sigma0 sqrt(Q_a0a0)`` written with template gradients.
With the second-order model, :func:`mocaplab.lsm.quadratic.gauss_newton`
continues from the affine solution.

The reported covariance is widened by the residuals' spatial correlation to
``sigma0^2 C R C^T`` (:mod:`mocaplab.lsm.correlation`: the error
propagation of the linearised estimate ``d = C e`` under correlated errors,
``R`` estimated from the residuals' lag-one correlation).  The model
error the residuals cannot show is added by :func:`mocaplab.lsm.match`'s
round trip, which runs this kernel a second time, the other way.

One point is matched by :func:`_match_point`, a sequence of inlined steps:
:func:`_sample_template`, :func:`_template_statistics`,
:func:`_projected_normal_matrix`, :func:`_iterate` (each step composed by
:func:`_compose`), :func:`_quality` and :func:`_shift_covariance`, then
:func:`_second_order`.  :func:`match_batch` runs it over a batch in
parallel; each thread allocates one :data:`Work` and reuses it for its
points.  Images are cubic B-spline coefficients (:mod:`mocaplab.lsm.spline`).

Nothing raises for a bad point: each gets a reason code (:data:`REASONS`).

The compiled functions are cached on disk, and numba checks only the file
that defines a cached function: ``INLINED_DIGEST`` below ties this file (and
so its cache) to the helpers it inlines from the other modules.
"""

from __future__ import annotations

from collections import namedtuple

import numba
import numpy as np

from ..compiled import FASTMATH
from .correlation import correlated_products, lag_one
from .linalg import cholesky, solve, solve_reciprocal
from .quadratic import SecondOrderWork, gauss_newton, monomials
from .spline import inside, patch_inside, resample, resample_axes, spline_weights, taps_grad

__all__ = ["FLAT", "NOT_CONVERGED", "OK", "OUTSIDE", "REASONS", "ROUND_TRIP", "SCALE", "SHIFT",
           "SINGULAR", "Batch", "Settings", "Work", "match_batch"]

# Numba's disk cache knows only this file: the compiled helpers inlined here from
# correlation.py, linalg.py, quadratic.py, spline.py are not part of its key, so this digest
# of those files (checked by tests/test_compiled_caches.py) changes this file, and so the
# cache, when they change.
INLINED_FROM = ("correlation.py", "linalg.py", "quadratic.py", "spline.py")
INLINED_DIGEST = "cf566446dc288d44"


OK, NOT_CONVERGED, SCALE, SHIFT, OUTSIDE, SINGULAR, FLAT, ROUND_TRIP = range(8)
# ROUND_TRIP is set by mocaplab.lsm.match, not by the kernel: the match back from the search
# image into the template image failed
REASONS = ("converged", "iteration limit", "scale out of range", "shift beyond the search radius",
           "patch left the image", "singular normal equations", "template without texture",
           "no round trip")

Settings = namedtuple("Settings", "half max_iter tol max_shift min_scale max_scale min_contrast quadratic")
Settings.__doc__ = """The tunables of :func:`match_batch` (see :class:`mocaplab.lsm.LSMConfig`).

half : int, the patch is ``2 half + 1`` pixels square
max_iter : int; tol, max_shift, min_scale, max_scale, min_contrast : float
quadratic : bool, continue with the second-order model after the affine solution
"""

Batch = namedtuple("Batch", "template_xy search_xy affine lines")
Batch.__doc__ = """The N points of a batch, C-contiguous float64, free of NaN.

template_xy, search_xy : (N, 2) patch centres and the approximate matches
affine : (N, 4) approximate linear part ``a1, a2, b1, b2``
lines : (N, 3) epipolar lines ``a x + b y + c = 0`` with ``a^2 + b^2 = 1``, or
    zero rows for unconstrained points
"""


Work = namedtuple("Work", "t wk px py sd gs Hm L g Ld dp e4 e5 hs hd wxs ixs rows wts idx cw second")
Work.__doc__ = """Scratch space of one thread for patches of n = P^2 pixels, P = 2 half + 1.

The patch pixels run row by row (y outer, x inner).

t : (n,) template patch
wk : (n,) pixel weights (all 1 without a mask)
px, py : (n,) pixel offsets from the patch centre
sd : (6, n) steepest-descent images (the template gradients wait in rows 4 and 5)
gs : (n,) resampled search patch
Hm, L : (6, 6) projected normal matrix and its Cholesky factor; Ld : (6,) L's reciprocal diagonal
g, dp, e4, e5 : (6,) gradient, update and two columns of the inverse
hs, hd : (P + 2, P) template spline and derivative along the rows (on-grid template)
wxs : (P, 4), ixs : (P,) int, rows : (2 P + 6, P) the separable resampling's weights,
    taps and partial sums
wts : (16, n), idx : (n,) spline weights and tap offsets of every sample
cw : (4, n) the residuals and the shift rows of the estimator for
    :func:`mocaplab.lsm.correlation.correlated_products`
second : :class:`mocaplab.lsm.quadratic.SecondOrderWork`, sharing ``wts``, ``idx`` and ``cw``
"""


@numba.njit(inline="always")
def _allocate_work(half):
    """A :data:`Work` for the patch ``[-half, half]^2``, its pixel offsets and unit weights filled."""
    P = 2 * half + 1
    n = P * P
    t = np.empty(n)
    wk = np.empty(n)
    px = np.empty(n)
    py = np.empty(n)
    sd = np.empty((6, n))
    gs = np.empty(n)
    Hm = np.empty((6, 6))
    L = np.zeros((6, 6))
    g = np.empty(6)
    dp = np.empty(6)
    e4 = np.empty(6)
    e5 = np.empty(6)
    Ld = np.empty(6)
    N14 = np.empty((14, 14))
    L14 = np.zeros((14, 14))
    rhs = np.empty(14)
    sol = np.empty(14)
    q = np.empty(14)
    mono = np.empty((15, n))
    per = np.empty((14, n))
    hs = np.empty((P + 2, P))
    hd = np.empty((P + 2, P))
    wxs = np.empty((P, 4))
    ixs = np.empty(P, np.int64)
    rows = np.empty((2 * P + 6, P))
    wts = np.empty((16, n))
    idx = np.empty(n)
    cw = np.empty((4, n))
    k = 0
    for yy in range(-half, half + 1):
        for xx in range(-half, half + 1):
            px[k] = xx
            py[k] = yy
            wk[k] = 1.0  # overwritten per point when there is a mask
            k += 1
    monomials(half, mono)
    return Work(t, wk, px, py, sd, gs, Hm, L, g, Ld, dp, e4, e5, hs, hd, wxs, ixs, rows, wts, idx, cw,
                SecondOrderWork(mono, per, N14, L14, rhs, sol, q, wts, idx, cw,
                                np.empty((15, 3))))


@numba.njit(inline="always")
def _sample_template(fT, WT, mask, pw, half, tx, ty, w):
    """The template patch at (tx, ty) into ``w.t``, its gradients into ``w.sd[4:6]``, weights into ``w.wk``.

    ``fT`` is the template's coefficient image flattened (width WT); ``mask``
    its pixel weights, or (1, 1) for all ones; ``pw`` the point's own patch
    weights (n,), row by row, multiplying the mask's, or any other length for
    none.
    """
    t, wk, sd, hs, hd, wts, idx = w.t, w.wk, w.sd, w.hs, w.hd, w.wts, w.idx
    n = t.shape[0]
    P = 2 * half + 1
    if tx == np.floor(tx) and ty == np.floor(ty):
        # at whole pixels the spline weights are (1, 4, 1) / 6 and (-1, 0, 1) / 2:
        # along the rows first (hs, hd), then down the columns
        itx = int(tx)
        ity = int(ty)
        for j in range(P + 2):
            b = (ity - half - 1 + j) * WT + itx - half - 1
            for c in range(P):
                le = fT[np.uint64(b + c)]
                mi = fT[np.uint64(b + c + 1)]
                ri = fT[np.uint64(b + c + 2)]
                hs[j, c] = le + 4.0 * mi + ri
                hd[j, c] = ri - le
        k = 0
        for j in range(P):
            for c in range(P):
                a0 = hs[j, c]
                a2 = hs[j + 2, c]
                t[k] = (a0 + 4.0 * hs[j + 1, c] + a2) * (1.0 / 36.0)
                sd[4, k] = (hd[j, c] + 4.0 * hd[j + 1, c] + hd[j + 2, c]) * (1.0 / 12.0)
                sd[5, k] = (a2 - a0) * (1.0 / 12.0)
                k += 1
    else:
        px, py = w.px, w.py
        for k in range(n):
            spline_weights(WT, tx + px[k], ty + py[k], wts, idx, k)
        for k in range(n):
            t[k], sd[4, k], sd[5, k] = taps_grad(fT, WT, wts, idx, k)
    if mask.shape[0] > 1:
        k = 0
        for yy in range(-half, half + 1):
            for xx in range(-half, half + 1):
                wk[k] = mask[int(np.floor(ty + yy + 0.5)), int(np.floor(tx + xx + 0.5))]
                k += 1
        if pw.shape[0] == n:
            for k in range(n):
                wk[k] *= pw[k]
    elif pw.shape[0] == n:
        for k in range(n):
            wk[k] = pw[k]


@numba.njit(inline="always")
def _template_statistics(w, min_contrast):
    """``(textured, sw, nobs, mean, var)`` of the template patch: the weights' sum, the number
    of pixels of positive weight (the observations), weighted mean and square sum.

    Not textured when too few pixels may take part in matching or the
    patch's standard deviation is below ``min_contrast`` (``var`` is then 0
    or not used).
    """
    t, wk = w.t, w.wk
    n = t.shape[0]
    sw = 0.0
    nobs = 0.0
    mean = 0.0
    for k in range(n):
        sw += wk[k]
        mean += wk[k] * t[k]
        if wk[k] > 0.0:
            nobs += 1.0
    if nobs < max(24.0, 0.3 * n) or sw <= 0.0:  # too little of the patch may take part
        return False, sw, nobs, mean, 0.0
    mean /= sw
    var = 0.0
    for k in range(n):
        var += wk[k] * (t[k] - mean) ** 2
    if np.sqrt(var / sw) < min_contrast:
        return False, sw, nobs, mean, var
    return True, sw, nobs, mean, var


@numba.njit(inline="always")
def _projected_normal_matrix(w, sw, mean, var):
    """Steepest-descent images with the appearance projected out, times the weights, into
    ``w.sd``, and their normal matrix into ``w.Hm`` (Baker & Matthews, IC with linear
    appearance variation).

    The template gradients wait in ``w.sd[4]`` and ``w.sd[5]``.  The appearance
    subspace span{1, T} is projected out of the steepest-descent images (gx x,
    gy x, gx y, gy y, gx, gy): their weighted means m and their regressions c on
    the centred template, which is orthogonal to 1, are subtracted.
    """
    t, wk, px, py, sd, Hm = w.t, w.wk, w.px, w.py, w.sd, w.Hm
    n = t.shape[0]
    m0 = m1 = m2 = m3 = m4 = m5 = 0.0
    c0 = c1 = c2 = c3 = c4 = c5 = 0.0
    for k in range(n):
        wt = wk[k]
        x = px[k]
        y = py[k]
        wx = wt * sd[4, k]
        wy = wt * sd[5, k]
        tc = t[k] - mean
        m0 += wx * x
        m1 += wy * x
        m2 += wx * y
        m3 += wy * y
        m4 += wx
        m5 += wy
        c0 += wx * x * tc
        c1 += wy * x * tc
        c2 += wx * y * tc
        c3 += wy * y * tc
        c4 += wx * tc
        c5 += wy * tc
    isw = 1.0 / sw
    ivar = 1.0 / var
    m0, m1, m2, m3, m4, m5 = m0 * isw, m1 * isw, m2 * isw, m3 * isw, m4 * isw, m5 * isw
    c0, c1, c2, c3, c4, c5 = c0 * ivar, c1 * ivar, c2 * ivar, c3 * ivar, c4 * ivar, c5 * ivar
    # projected images, their normal matrix in one pass; sd keeps them times the weights
    h00 = h01 = h02 = h03 = h04 = h05 = h11 = h12 = h13 = h14 = h15 = 0.0
    h22 = h23 = h24 = h25 = h33 = h34 = h35 = h44 = h45 = h55 = 0.0
    for k in range(n):
        wt = wk[k]
        x = px[k]
        y = py[k]
        gx = sd[4, k]
        gy = sd[5, k]
        tc = t[k] - mean
        s0 = gx * x - m0 - c0 * tc
        s1 = gy * x - m1 - c1 * tc
        s2 = gx * y - m2 - c2 * tc
        s3 = gy * y - m3 - c3 * tc
        s4 = gx - m4 - c4 * tc
        s5 = gy - m5 - c5 * tc
        w0, w1, w2, w3, w4, w5 = wt * s0, wt * s1, wt * s2, wt * s3, wt * s4, wt * s5
        h00 += w0 * s0
        h01 += w0 * s1
        h02 += w0 * s2
        h03 += w0 * s3
        h04 += w0 * s4
        h05 += w0 * s5
        h11 += w1 * s1
        h12 += w1 * s2
        h13 += w1 * s3
        h14 += w1 * s4
        h15 += w1 * s5
        h22 += w2 * s2
        h23 += w2 * s3
        h24 += w2 * s4
        h25 += w2 * s5
        h33 += w3 * s3
        h34 += w3 * s4
        h35 += w3 * s5
        h44 += w4 * s4
        h45 += w4 * s5
        h55 += w5 * s5
        sd[0, k] = w0
        sd[1, k] = w1
        sd[2, k] = w2
        sd[3, k] = w3
        sd[4, k] = w4
        sd[5, k] = w5
    Hm[0, 0], Hm[0, 1], Hm[0, 2], Hm[0, 3], Hm[0, 4], Hm[0, 5] = h00, h01, h02, h03, h04, h05
    Hm[1, 1], Hm[1, 2], Hm[1, 3], Hm[1, 4], Hm[1, 5] = h11, h12, h13, h14, h15
    Hm[2, 2], Hm[2, 3], Hm[2, 4], Hm[2, 5] = h22, h23, h24, h25
    Hm[3, 3], Hm[3, 4], Hm[3, 5] = h33, h34, h35
    Hm[4, 4], Hm[4, 5] = h44, h45
    Hm[5, 5] = h55
    for a in range(6):
        for b in range(a):
            Hm[a, b] = Hm[b, a]


@numba.njit(inline="always")
def _compose(d0, d1, d2, d3, d4, d5, A11, A12, A21, A22, cx, cy):
    """The inverse composition ``W <- W o W(dp)^-1`` of the warp ``x' = A x + c`` with an update.

    ``dp = (d0..d5)`` in the order of the steepest-descent images (gx x, gy x,
    gx y, gy y, gx, gy).  Returns ``(ok, A11, A12, A21, A22, cx, cy)``; not ok
    (singular) when the update cannot be inverted.
    """
    m11, m12, m21, m22 = 1.0 + d0, d2, d1, 1.0 + d3
    det = m11 * m22 - m12 * m21
    if abs(det) < 1e-12:
        return False, A11, A12, A21, A22, cx, cy
    i11, i12, i21, i22 = m22 / det, -m12 / det, -m21 / det, m11 / det
    itx = -(i11 * d4 + i12 * d5)
    ity = -(i21 * d4 + i22 * d5)
    nA11 = A11 * i11 + A12 * i21
    nA12 = A11 * i12 + A12 * i22
    nA21 = A21 * i11 + A22 * i21
    nA22 = A21 * i12 + A22 * i22
    ncx = A11 * itx + A12 * ity + cx
    ncy = A21 * itx + A22 * ity + cy
    return True, nA11, nA12, nA21, nA22, ncx, ncy


@numba.njit(inline="always")
def _iterate(f, W, box, cfg, w, A11, A12, A21, A22, cx, cy, line):
    """Inverse compositional iterations from the start ``x' = A x + c``.

    Each step resamples the search patch (separably when the warp has no
    rotation or shear), solves the projected normal equations (factored in
    ``w.L``) for the update and composes it (:func:`_compose`); on an
    epipolar line the update moves the match along the line only.  Returns
    ``(reason, iterations, A11, A12, A21, A22, cx, cy, x0, y0)``: the reason
    code, the warp reached and the start (on the line when one is given).
    ``f`` is the search image's coefficients flattened, W its width, ``box``
    where samples may lie (:func:`mocaplab.lsm.spline.sample_box`).
    """
    la, lb, lc = line
    half = cfg.half
    smin, smax, max_shift, tol = cfg.min_scale, cfg.max_scale, cfg.max_shift, cfg.tol
    t, sd, gs, g, dp, L, Ld, px, py = w.t, w.sd, w.gs, w.g, w.dp, w.L, w.Ld, w.px, w.py
    wts, idx, wxs, ixs, rows = w.wts, w.idx, w.wxs, w.ixs, w.rows
    n = t.shape[0]
    constrained = la * la + lb * lb > 0.5
    if constrained:  # start on the epipolar line
        dist = la * cx + lb * cy + lc
        cx -= la * dist
        cy -= lb * dist
    x0, y0 = cx, cy
    reason = NOT_CONVERGED
    it = 0
    while it < cfg.max_iter:
        it += 1
        if not patch_inside(box, A11, A12, A21, A22, cx, cy, half):
            reason = OUTSIDE
            break
        if not (A12 == 0.0 and A21 == 0.0
                and resample_axes(f, W, A11, A22, cx, cy, half, wxs, ixs, rows, gs)):
            resample(f, W, A11, A12, A21, A22, cx, cy, px, py, wts, idx, gs)
        g0 = g1 = g2 = g3 = g4 = g5 = 0.0
        for k in range(n):
            e = gs[k] - t[k]
            g0 += sd[0, k] * e
            g1 += sd[1, k] * e
            g2 += sd[2, k] * e
            g3 += sd[3, k] * e
            g4 += sd[4, k] * e
            g5 += sd[5, k] * e
        g[0], g[1], g[2], g[3], g[4], g[5] = g0, g1, g2, g3, g4, g5
        solve_reciprocal(L, Ld, g, dp, 6)
        ok, nA11, nA12, nA21, nA22, ncx, ncy = _compose(dp[0], dp[1], dp[2], dp[3], dp[4], dp[5],
                                                        A11, A12, A21, A22, cx, cy)
        if not ok:
            reason = SINGULAR
            break
        if constrained:
            # multiphoto geometric constraint (Gruen & Baltsavias 1988): the match
            # stays on the epipolar line; the update moves it along the line only
            dist = la * ncx + lb * ncy + lc
            ncx -= la * dist
            ncy -= lb * dist
        step2 = (ncx - cx) ** 2 + (ncy - cy) ** 2
        A11, A12, A21, A22, cx, cy = nA11, nA12, nA21, nA22, ncx, ncy
        sa = A11 * A11 + A12 * A12 + A21 * A21 + A22 * A22
        dA = abs(A11 * A22 - A12 * A21)
        disc = np.sqrt(max(sa * sa / 4.0 - dA * dA, 0.0))
        if sa / 2.0 - disc < smin * smin or sa / 2.0 + disc > smax * smax:
            reason = SCALE
            break
        if (cx - x0) ** 2 + (cy - y0) ** 2 > max_shift * max_shift:
            reason = SHIFT
            break
        if step2 < tol * tol:
            reason = OK
            break
    return reason, it, A11, A12, A21, A22, cx, cy, x0, y0


@numba.njit(inline="always")
def _quality(f, W, w, sw, nobs, mean, var, A11, A12, A21, A22, cx, cy):
    """Radiometry by regression (T = r0 + r1 S) at the solution: ``(r0, r1, ncc, sigma0)``.

    Resamples the search patch once more (the caller checks that it is
    inside); ``sigma0^2 = v^T P v / (n - 8)`` of the residuals ``v = T - (r0 +
    r1 S)``, which are left in ``w.cw[2]``, with ``P`` the pixel weights and
    ``n = nobs`` the pixels of positive weight (those that take part).
    """
    t, wk, gs = w.t, w.wk, w.gs
    n = t.shape[0]
    resample(f, W, A11, A12, A21, A22, cx, cy, w.px, w.py, w.wts, w.idx, gs)
    ms = 0.0
    for k in range(n):
        ms += wk[k] * gs[k]
    ms /= sw
    sss = 0.0
    sst = 0.0
    for k in range(n):
        sss += wk[k] * (gs[k] - ms) ** 2
        sst += wk[k] * (gs[k] - ms) * (t[k] - mean)
    r1 = sst / sss if sss > 0 else 1.0
    r0 = mean - r1 * ms
    ncc = sst / np.sqrt(sss * var) if sss > 0 else 0.0
    res = w.cw[2]
    vtv = 0.0
    for k in range(n):
        v = t[k] - (r0 + r1 * gs[k])
        res[k] = v
        vtv += wk[k] * v * v
    return r0, r1, ncc, np.sqrt(vtv / (nobs - 8))


@numba.njit(inline="always")
def _shift_covariance(w, half, A11, A12, A21, A22, line):
    """``(vxx, vxy, vyy)``: the shift covariance of the search position over ``sigma0^2``.

    The shift rows of the projected-out estimator (the radiometric parameters
    eliminated), ``c = (H^-1 SD^T)[4:6]`` of the weighted steepest-descent
    images ``SD`` (``w.sd``), give the template-patch translation's
    covariance ``C R C^T`` under the residuals' spatial correlation ``R``
    (:mod:`mocaplab.lsm.correlation`; the residuals wait in ``w.cw[2]``);
    for white residuals it is Gruen's ``H^-1`` block.  It is mapped by A into
    the search image; along the epipolar line only when one is given.
    """
    la, lb, _ = line
    g, e4, e5, sd, cw = w.g, w.e4, w.e5, w.sd, w.cw
    n = w.t.shape[0]
    P = 2 * half + 1
    for c in range(6):
        g[c] = 1.0 if c == 4 else 0.0
    solve(w.L, g, e4, 6)
    for c in range(6):
        g[c] = 1.0 if c == 5 else 0.0
    solve(w.L, g, e5, 6)
    rx, ry = lag_one(cw[2], w.wk, P)
    a0, a1, a2, a3, a4, a5 = e4[0], e4[1], e4[2], e4[3], e4[4], e4[5]
    b0, b1, b2, b3, b4, b5 = e5[0], e5[1], e5[2], e5[3], e5[4], e5[5]
    for k in range(n):
        s0, s1, s2, s3, s4, s5 = sd[0, k], sd[1, k], sd[2, k], sd[3, k], sd[4, k], sd[5, k]
        cw[0, k] = a0 * s0 + a1 * s1 + a2 * s2 + a3 * s3 + a4 * s4 + a5 * s5
        cw[1, k] = b0 * s0 + b1 * s1 + b2 * s2 + b3 * s3 + b4 * s4 + b5 * s5
    q44, q45, q55 = correlated_products(cw, P, rx, ry)
    vxx = A11 * A11 * q44 + 2 * A11 * A12 * q45 + A12 * A12 * q55
    vyy = A21 * A21 * q44 + 2 * A21 * A22 * q45 + A22 * A22 * q55
    vxy = A11 * A21 * q44 + (A11 * A22 + A12 * A21) * q45 + A12 * A22 * q55
    if la * la + lb * lb > 0.5:
        return _along_line(vxx, vxy, vyy, la, lb)
    return vxx, vxy, vyy


@numba.njit(inline="always")
def _along_line(vxx, vxy, vyy, la, lb):
    """A covariance ``(vxx, vxy, vyy)`` projected on the direction of the line with normal (la, lb)."""
    tx_, ty_ = -lb, la
    along = tx_ * tx_ * vxx + 2 * tx_ * ty_ * vxy + ty_ * ty_ * vyy
    return tx_ * tx_ * along, tx_ * ty_ * along, ty_ * ty_ * along


@numba.njit(inline="always")
def _second_order(f, W, box, cfg, w, nobs, p, x0, y0, line):
    """Continue a converged affine match ``p`` (``a0, a1, a2, b0, b1, b2, r0, r1``) with the
    second-order model.

    Returns ``(reason, p, quadratic, sigma0, cov)``: ``OK`` and the second-order
    solution with the covariance ``(v_a0a0, v_a0b0, v_b0b0)`` of its shift (px^2,
    the residuals' correlation included), or the reason it failed (the rest
    then unused).
    """
    q = w.second.q
    q[:] = 0.0
    q[0], q[1], q[2] = p[0], p[1], p[2]
    q[6], q[7], q[8] = p[3], p[4], p[5]
    q[12], q[13] = p[6], p[7]
    ok2, s0q, cov = gauss_newton(f, W, box, w.t, w.wk, nobs, 4, cfg.tol * 0.1, line, w.second)
    p2 = (q[0], q[1], q[2], q[6], q[7], q[8], q[12], q[13])
    quad = (q[3], q[4], q[5], q[9], q[10], q[11])
    if not ok2:
        return SINGULAR if np.isfinite(s0q) else OUTSIDE, p2, quad, s0q, cov
    if (q[0] - x0) ** 2 + (q[6] - y0) ** 2 > cfg.max_shift * cfg.max_shift:
        return SHIFT, p2, quad, s0q, cov
    return OK, p2, quad, s0q, cov


@numba.njit(cache=True, fastmath=FASTMATH)
def _match_point(T, S, fT, f, tbox, sbox, mask, pw, point, cfg, w):
    """Match one point: ``(reason, iterations, params, quadratic, sigma0, cov, ncc)``.

    ``point`` holds ``(tx, ty, a1, a2, b1, b2, x, y, la, lb, lc)``: the template
    position, the approximate linear part and search position, and the
    epipolar line (zeros for none).  ``T``, ``S`` are the coefficient images
    and ``fT``, ``f`` the same flattened, ``tbox``, ``sbox`` where their samples
    may lie (:func:`mocaplab.lsm.spline.sample_box`); ``mask`` the template
    pixel weights and ``pw`` the point's own patch weights (n,) (any other
    length for none).
    The results are scalars and tuples of them, as one row of
    :class:`mocaplab.lsm.LSMResult` (``params`` of 8, ``quadratic`` of 6); what
    a failed point did not reach is NaN (zero for ``quadratic``).
    """
    nan = np.nan
    zero6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    tx, ty, A11, A12, A21, A22, cx, cy, la, lb, lc = point
    line = (la, lb, lc)
    half = cfg.half
    W = S.shape[1]
    WT = T.shape[1]
    unmatched = (nan, nan, nan, nan, nan, nan, nan, nan)
    nan3 = (nan, nan, nan)
    if not (inside(tbox, tx - half, ty - half) and inside(tbox, tx + half, ty + half)):
        return OUTSIDE, 0, unmatched, zero6, nan, nan3, nan
    _sample_template(fT, WT, mask, pw, half, tx, ty, w)
    textured, sw, nobs, mean, var = _template_statistics(w, cfg.min_contrast)
    if not textured:
        return FLAT, 0, unmatched, zero6, nan, nan3, nan
    _projected_normal_matrix(w, sw, mean, var)
    L, Ld = w.L, w.Ld
    if not cholesky(w.Hm, L, 6, 1e-12):
        return SINGULAR, 0, unmatched, zero6, nan, nan3, nan
    for c in range(6):
        Ld[c] = 1.0 / L[c, c]
    reason, it, A11, A12, A21, A22, cx, cy, x0, y0 = _iterate(f, W, sbox, cfg, w, A11, A12, A21, A22,
                                                             cx, cy, line)
    if reason == OUTSIDE or not patch_inside(sbox, A11, A12, A21, A22, cx, cy, half):
        return OUTSIDE, it, (cx, A11, A12, cy, A21, A22, nan, nan), zero6, nan, nan3, nan
    r0, r1, ncc, s0 = _quality(f, W, w, sw, nobs, mean, var, A11, A12, A21, A22, cx, cy)
    p = (cx, A11, A12, cy, A21, A22, r0, r1)
    vxx, vxy, vyy = _shift_covariance(w, half, A11, A12, A21, A22, line)
    s2 = s0 * s0
    cov = (s2 * vxx, s2 * vxy, s2 * vyy)
    if not (cfg.quadratic and reason == OK):
        return reason, it, p, zero6, s0, cov, ncc
    reason2, p2, quad, s0q, cov2 = _second_order(f, W, sbox, cfg, w, nobs, p, x0, y0, line)
    if reason2 != OK:
        return reason2, it, p, zero6, s0, cov, ncc
    if la * la + lb * lb > 0.5:
        cov2 = _along_line(cov2[0], cov2[1], cov2[2], la, lb)
    return OK, it, p2, quad, s0q, cov2, ncc


@numba.njit(parallel=True, cache=True, fastmath=FASTMATH)
def match_batch(template, search, tbox, sbox, mask, weights, points, cfg, out, chunks):
    """Match a batch of points in parallel, writing the preallocated ``out`` in place.

    Parameters
    ----------
    template, search : ndarray, shape (HT, WT), (H, W)
        Cubic B-spline coefficients (:func:`mocaplab.lsm.spline.prefilter`),
        C-contiguous float64.
    tbox, sbox : tuple of 4 float
        Where the samples of each may lie (:func:`mocaplab.lsm.spline.sample_box`).
    mask : ndarray, shape (HT, WT) or (1, 1)
        Template pixel weights (0 or 1); (1, 1) for all ones.
    weights : ndarray, shape (N, n) or (1, 1)
        Each point's own patch weights in [0, 1] (``n = (2 half + 1)^2``,
        row by row), multiplying the mask's; (1, 1) for none.
    points : Batch
        N points.
    cfg : Settings
    out : LSMResult
        Arrays of N rows (see :class:`mocaplab.lsm.LSMResult`), every row
        written.
    chunks : int
        Parts of the batch run in parallel, each with one scratch space
        (the number of threads: the loop is split statically among them).

    Notes
    -----
    The per-point routine returns its results as scalars: the shared arrays
    are taken out of their tuples once per thread, not per point, which
    spares the reference counting on them that the threads would contend
    for.
    """
    N = points.template_xy.shape[0]
    chunks = max(1, min(N, chunks))
    fT = template.reshape(template.size)
    f = search.reshape(search.size)
    for ch in numba.prange(chunks):
        w = _allocate_work(cfg.half)
        txy, sxy, aff, lines = points.template_xy, points.search_xy, points.affine, points.lines
        oxy, op, oq, os0, ostd, ocov, oncc, oit, orsn = out
        # every chunks-th point: a batch sorted by position (a growth front, a grid) whose
        # hard points cluster stays balanced; contiguous blocks measured no faster
        for i in range(ch, N, chunks):
            point = (txy[i, 0], txy[i, 1], aff[i, 0], aff[i, 1], aff[i, 2], aff[i, 3], sxy[i, 0],
                     sxy[i, 1], lines[i, 0], lines[i, 1], lines[i, 2])
            reason, it, p, q, s0, cov, ncc = _match_point(template, search, fT, f, tbox, sbox, mask,
                                                           weights[min(i, weights.shape[0] - 1)],
                                                           point, cfg, w)
            orsn[i] = reason
            oit[i] = it
            oxy[i, 0], oxy[i, 1] = p[0], p[3]
            op[i, 0], op[i, 1], op[i, 2], op[i, 3] = p[0], p[1], p[2], p[3]
            op[i, 4], op[i, 5], op[i, 6], op[i, 7] = p[4], p[5], p[6], p[7]
            oq[i, 0], oq[i, 1], oq[i, 2], oq[i, 3], oq[i, 4], oq[i, 5] = q
            os0[i] = s0
            ostd[i, 0], ostd[i, 1] = np.sqrt(max(cov[0], 0.0)), np.sqrt(max(cov[2], 0.0))
            ocov[i, 0, 0], ocov[i, 0, 1], ocov[i, 1, 0], ocov[i, 1, 1] = cov[0], cov[1], cov[1], cov[2]
            oncc[i] = ncc
