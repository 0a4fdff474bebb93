"""Least squares matching (Gruen 1985), batched and compiled.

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

Resampling is cubic spline interpolation in float64 (Unser 1999: the images
are prefiltered once into B-spline coefficients, then each sample costs 16
taps; a warp without rotation or shear, as the identity start is, is
resampled separably), with the spline's exact derivative for the gradients.
Texture close to the Nyquist frequency, as sharp video has, needs it: cubic
convolution (Keys) or bilinear interpolation shift such texture by
hundredths of a pixel.

Nothing raises for a bad point: each gets a reason code (:data:`REASONS`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from .errors import ShapeError

__all__ = ["REASONS", "LSMConfig", "LSMResult", "match", "prefilter"]

OK, NOT_CONVERGED, SCALE, SHIFT, OUTSIDE, SINGULAR, FLAT = range(7)
REASONS = ("converged", "iteration limit", "scale out of range", "shift beyond the search radius",
           "patch left the image", "singular normal equations", "template without texture")


@dataclass(frozen=True)
class LSMConfig:
    patch: int = 13              # patch side in pixels (odd)
    max_iter: int = 30           # iteration cap
    tol: float = 0.01            # convergence: shift update below this many pixels
    max_shift: float = 6.0       # divergence: position moved farther than this from the start
    min_scale: float = 0.5       # divergence: singular values of the affine part leave [min, max]
    max_scale: float = 2.0
    min_contrast: float = 1.0    # template standard deviation (grey levels) below which it is flat
    # "affine" (Gruen 1985, 6 geometric parameters) or "quadratic": after the affine
    # solution, Gauss-Newton with second-order terms (12 geometric parameters), which
    # removes the bias of an affine patch on a curved surface
    model: str = "affine"


class LSMResult(NamedTuple):
    """Per point results of :func:`match` (N points).

    xy : (N, 2) matched position in the search image (the template centre mapped)
    params : (N, 8) ``a0, a1, a2, b0, b1, b2, r0, r1`` in Gruen's form
    quadratic : (N, 6) second-order terms ``a3, a4, a5, b3, b4, b5`` of x^2, x y, y^2
        (zero for the affine model)
    sigma0 : (N,) a-posteriori standard deviation of unit weight (grey levels)
    std_xy : (N, 2) standard deviations of the shifts a0, b0 (pixels)
    ncc : (N,) normalised cross-correlation of template and matched patch
    iterations : (N,)
    reason : (N,) 0 converged, else an index into REASONS
    """

    xy: np.ndarray
    params: np.ndarray
    quadratic: np.ndarray
    sigma0: np.ndarray
    std_xy: np.ndarray
    ncc: np.ndarray
    iterations: np.ndarray
    reason: np.ndarray

    @property
    def success(self) -> np.ndarray:
        return self.reason == OK


@numba.njit(inline="always")
def _inside(H, W, x, y):
    return x >= 1.0 and y >= 1.0 and x < W - 3.0 and y < H - 3.0


@numba.njit(inline="always")
def _patch_inside(H, W, A11, A12, A21, A22, cx, cy, half):
    """All samples of the patch are :func:`_inside` (the warp is affine: its corners decide).

    A margin of 1e-9 px keeps the interior samples inside against rounding.
    """
    for sx in (-half, half):
        for sy in (-half, half):
            X = A11 * sx + A12 * sy + cx
            Y = A21 * sx + A22 * sy + cy
            if not (X >= 1.0 + 1e-9 and Y >= 1.0 + 1e-9 and X < W - 3.0 - 1e-9 and Y < H - 3.0 - 1e-9):
                return False
    return True


@numba.njit(inline="always")
def _resample(f, W, A11, A12, A21, A22, cx, cy, px, py, wts, idx, out):
    """Values of the cubic spline at the affinely warped patch pixels (px, py) into ``out``.

    ``f`` is the coefficient image flattened (width W); the caller checks
    :func:`_patch_inside`.  Two passes: the positions, tap offsets and
    weights of all samples first (``idx``, ``wts``: no memory gathers, so the
    compiler vectorises it), then the 16 taps each.  Unsigned offsets spare
    numba's negative-index wraparound, a compare and a select per tap.
    """
    n = px.shape[0]
    Wf = float(W)
    for k in range(n):
        X = A11 * px[k] + A12 * py[k] + cx
        Y = A21 * px[k] + A22 * py[k] + cy
        fx = np.floor(X)
        fy = np.floor(Y)
        u = X - fx
        v = Y - fy
        idx[k] = fy * Wf + fx - (Wf + 1.0)  # the tap at (fx - 1, fy - 1)
        # six times the cubic B-spline weights (1-u)^3, 4 - 6u^2 + 3u^3, ..., u^3 at the
        # fractional offset u; the 36 of both directions comes off at the end
        u2 = u * u
        u3 = u2 * u
        s = 1.0 - u
        w0 = s * s * s
        w1 = 4.0 - 6.0 * u2 + 3.0 * u3
        wts[0, k] = w0
        wts[1, k] = w1
        wts[2, k] = 6.0 - w0 - w1 - u3
        wts[3, k] = u3
        v2 = v * v
        v3 = v2 * v
        s = 1.0 - v
        w0 = s * s * s
        w1 = 4.0 - 6.0 * v2 + 3.0 * v3
        wts[4, k] = w0
        wts[5, k] = w1
        wts[6, k] = 6.0 - w0 - w1 - v3
        wts[7, k] = v3
    Wq = np.uint64(W)
    o1 = np.uint64(1)
    o2 = np.uint64(2)
    o3 = np.uint64(3)
    for k in range(n):
        b0 = np.uint64(int(idx[k]))
        b1 = b0 + Wq
        b2 = b1 + Wq
        b3 = b2 + Wq
        wy0, wy1, wy2, wy3 = wts[4, k], wts[5, k], wts[6, k], wts[7, k]
        c0 = wy0 * f[b0] + wy1 * f[b1] + wy2 * f[b2] + wy3 * f[b3]
        c1 = wy0 * f[b0 + o1] + wy1 * f[b1 + o1] + wy2 * f[b2 + o1] + wy3 * f[b3 + o1]
        c2 = wy0 * f[b0 + o2] + wy1 * f[b1 + o2] + wy2 * f[b2 + o2] + wy3 * f[b3 + o2]
        c3 = wy0 * f[b0 + o3] + wy1 * f[b1 + o3] + wy2 * f[b2 + o3] + wy3 * f[b3 + o3]
        out[k] = (wts[0, k] * c0 + wts[1, k] * c1 + wts[2, k] * c2 + wts[3, k] * c3) * (1.0 / 36.0)


@numba.njit(inline="always")
def _resample_axes(f, W, A11, A22, cx, cy, half, wxs, ixs, rows, out):
    """:func:`_resample` for a warp without rotation or shear (A12 = A21 = 0), separably.

    X depends on the column only and Y on the row only, so the spline is
    evaluated along the rows of coefficients first, then down the columns:
    about a quarter of the work.  False (nothing done) when the patch spans
    more coefficient rows than ``rows`` holds.
    """
    P = 2 * half + 1
    ylo = np.floor(A22 * -half + cy)
    yhi = np.floor(A22 * half + cy)
    rmin = int(min(ylo, yhi)) - 1
    nr = int(max(ylo, yhi)) + 3 - rmin
    if nr > rows.shape[0]:
        return False
    for c in range(P):
        X = A11 * (c - half) + cx
        fx = np.floor(X)
        u = X - fx
        ixs[c] = int(fx) - 1
        u2 = u * u
        u3 = u2 * u
        s = 1.0 - u
        wxs[c, 0] = s * s * s
        wxs[c, 1] = 4.0 - 6.0 * u2 + 3.0 * u3
        wxs[c, 2] = 6.0 - wxs[c, 0] - wxs[c, 1] - u3
        wxs[c, 3] = u3
    for r in range(nr):
        base = (rmin + r) * W
        for c in range(P):
            b = np.uint64(base + ixs[c])
            rows[r, c] = (wxs[c, 0] * f[b] + wxs[c, 1] * f[b + np.uint64(1)]
                          + wxs[c, 2] * f[b + np.uint64(2)] + wxs[c, 3] * f[b + np.uint64(3)])
    k = 0
    for j in range(P):
        Y = A22 * (j - half) + cy
        fy = np.floor(Y)
        v = Y - fy
        v2 = v * v
        v3 = v2 * v
        s = 1.0 - v
        wy0 = s * s * s
        wy1 = 4.0 - 6.0 * v2 + 3.0 * v3
        wy2 = 6.0 - wy0 - wy1 - v3
        r0 = int(fy) - 1 - rmin
        for c in range(P):
            out[k] = (wy0 * rows[r0, c] + wy1 * rows[r0 + 1, c] + wy2 * rows[r0 + 2, c]
                      + v3 * rows[r0 + 3, c]) * (1.0 / 36.0)
            k += 1
    return True


@numba.njit(inline="always")
def _cholesky(Hm, L, m, rtol):
    """Cholesky factor of the leading m x m block of Hm into L.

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
def _solve(L, g, x, m):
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
def _solve_reciprocal(L, Ld, g, x, m):
    """:func:`_solve` with the reciprocals ``Ld`` of L's diagonal: no division on the chain."""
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


@numba.njit(inline="always")
def _spline_weights(W, X, Y, wts, idx, k):
    """Tap offset and weights of the spline at (X, Y) into ``idx[k]`` and ``wts[:, k]``.

    Six times the weights and twice their derivatives, x in rows 0-3 and 8-11,
    y in rows 4-7 and 12-15 (as :func:`_resample`).
    """
    fx = np.floor(X)
    fy = np.floor(Y)
    u = X - fx
    v = Y - fy
    Wf = float(W)
    idx[k] = fy * Wf + fx - (Wf + 1.0)
    for d in range(2):
        t = u if d == 0 else v
        t2 = t * t
        t3 = t2 * t
        s = 1.0 - t
        w0 = s * s * s
        w1 = 4.0 - 6.0 * t2 + 3.0 * t3
        wts[4 * d, k] = w0
        wts[4 * d + 1, k] = w1
        wts[4 * d + 2, k] = 6.0 - w0 - w1 - t3
        wts[4 * d + 3, k] = t3
        d0 = -s * s
        d1 = 3.0 * t2 - 4.0 * t
        wts[8 + 4 * d, k] = d0
        wts[9 + 4 * d, k] = d1
        wts[10 + 4 * d, k] = -d0 - d1 - t2
        wts[11 + 4 * d, k] = t2


@numba.njit(inline="always")
def _taps_grad(f, W, wts, idx, k):
    """Value and gradient of the spline from the taps at ``idx[k]`` (see :func:`_spline_weights`)."""
    b0 = np.uint64(int(idx[k]))
    Wq = np.uint64(W)
    val = 0.0
    gx = 0.0
    gy = 0.0
    for j in range(4):
        b = b0 + np.uint64(j) * Wq
        a0 = f[b]
        a1 = f[b + np.uint64(1)]
        a2 = f[b + np.uint64(2)]
        a3 = f[b + np.uint64(3)]
        row = wts[0, k] * a0 + wts[1, k] * a1 + wts[2, k] * a2 + wts[3, k] * a3
        drow = wts[8, k] * a0 + wts[9, k] * a1 + wts[10, k] * a2 + wts[11, k] * a3
        val += wts[4 + j, k] * row
        gx += wts[4 + j, k] * drow
        gy += wts[12 + j, k] * row
    return val * (1.0 / 36.0), gx * (1.0 / 12.0), gy * (1.0 / 12.0)


@numba.njit(cache=True, fastmath=True)
def _quadratic(f, W, H, t, wk, sw, mono, q, iters, tol, N14, L14, rhs, sol, per, wts, idx, la, lb,
               lc):
    """Gruen's forward Gauss-Newton with a second-order geometric model, from q's start.

    ``q`` (14,) holds ``a0..a5, b0..b5, r0, r1`` with ``x' = a0 + a1 x + a2 y + a3 x^2
    + a4 x y + a5 y^2`` (likewise y'); returns (ok, sigma0, var_a0, var_b0).  ``mono``
    (15, n) holds the monomials x^a y^b (a + b <= 4) of the patch pixels, row
    ``(a + b)(a + b + 1) / 2 + b``: the normal matrix is built from their sums
    weighted by the per-pixel products in ``per`` (14, n), since every entry of
    the geometric blocks is such a monomial times gx^2, gx gy or gy^2.
    """
    n = t.shape[0]
    m = 14
    s0 = np.nan
    for it in range(iters + 1):
        vtv = 0.0
        r0, r1 = q[12], q[13]
        inside = True
        for k in range(n):
            x, y = mono[1, k], mono[2, k]
            X = q[0] + q[1] * x + q[2] * y + q[3] * mono[3, k] + q[4] * mono[4, k] + q[5] * mono[5, k]
            Y = q[6] + q[7] * x + q[8] * y + q[9] * mono[3, k] + q[10] * mono[4, k] + q[11] * mono[5, k]
            inside &= X >= 1.0 and Y >= 1.0 and X < W - 3.0 and Y < H - 3.0
            _spline_weights(W, X, Y, wts, idx, k)
        if not inside:
            return False, s0, np.nan, np.nan
        for k in range(n):
            v, gx, gy = _taps_grad(f, W, wts, idx, k)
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
        for a in range(6):
            ea = (0, 1, 0, 2, 1, 0)[a]
            fa = (0, 0, 1, 0, 1, 2)[a]
            for b in range(a, 6):
                d = ea + fa + (0, 1, 0, 2, 1, 0)[b] + (0, 0, 1, 0, 1, 2)[b]
                row = d * (d + 1) // 2 + fa + (0, 0, 1, 0, 1, 2)[b]
                s_aa = 0.0
                s_ab = 0.0
                s_bb = 0.0
                for k in range(n):
                    mk = mono[row, k]
                    s_aa += per[0, k] * mk
                    s_ab += per[1, k] * mk
                    s_bb += per[2, k] * mk
                N14[a, b] = s_aa
                N14[a, 6 + b] = s_ab
                N14[b, 6 + a] = s_ab
                N14[6 + a, 6 + b] = s_bb
            c0 = c1 = c2 = c3 = c4 = c5 = 0.0
            for k in range(n):
                mk = mono[a, k]
                c0 += per[3, k] * mk
                c1 += per[4, k] * mk
                c2 += per[5, k] * mk
                c3 += per[6, k] * mk
                c4 += per[10, k] * mk
                c5 += per[11, k] * mk
            N14[a, 12] = c0
            N14[6 + a, 12] = c1
            N14[a, 13] = c2
            N14[6 + a, 13] = c3
            rhs[a] = c4
            rhs[6 + a] = c5
        c0 = c1 = c2 = c3 = c4 = 0.0
        for k in range(n):
            c0 += per[7, k]
            c1 += per[8, k]
            c2 += per[9, k]
            c3 += per[12, k]
            c4 += per[13, k]
        N14[12, 12] = c0
        N14[12, 13] = c1
        N14[13, 13] = c2
        rhs[12] = c3
        rhs[13] = c4
        for a in range(m):
            for b in range(a):
                N14[a, b] = N14[b, a]
        s0 = np.sqrt(vtv / (sw - m))
        if not _cholesky(N14, L14, m, 1e-13):
            return False, s0, np.nan, np.nan
        if it == iters:
            break
        _solve(L14, rhs, sol, m)
        for a in range(m):
            q[a] += sol[a]
        if la * la + lb * lb > 0.5:  # keep the centre on the epipolar line
            dist = la * q[0] + lb * q[6] + lc
            q[0] -= la * dist
            q[6] -= lb * dist
        if sol[0] * sol[0] + sol[6] * sol[6] < tol * tol:
            # one more pass for the residuals and the normal matrix at the solution
            iters = it + 1
    # variances of the shifts a0, b0 from Q = N^-1
    for a in range(m):
        rhs[a] = 1.0 if a == 0 else 0.0
    _solve(L14, rhs, sol, m)
    qa = sol[0]
    for a in range(m):
        rhs[a] = 1.0 if a == 6 else 0.0
    _solve(L14, rhs, sol, m)
    qb = sol[6]
    return True, s0, s0 * s0 * qa, s0 * s0 * qb


@numba.njit(cache=True, fastmath=True)
def _lsm_point(T, S, fT, f, Wt, tx, ty, A11, A12, A21, A22, cx, cy, half, max_iter, tol, max_shift,
               smin, smax, min_contrast, quadratic, la, lb, lc, t, wk, px, py, sd, gs, Hm, L, g,
               Ld, dp, e4, e5, N14, L14, rhs, sol, q, mono, per, hs, hd, wxs, ixs, rows, wts, idx, out,
               i):
    """Match one point; writes ``out`` arrays at index i (see :func:`_lsm`)."""
    out_xy, out_p, out_q, out_s0, out_std, out_ncc, out_it, out_reason = out
    n = t.shape[0]
    H, W = S.shape
    HT, WT = T.shape
    out_it[i] = 0
    if not (_inside(HT, WT, tx - half, ty - half) and _inside(HT, WT, tx + half, ty + half)):
        out_reason[i] = OUTSIDE
        return
    # template patch, gradients and steepest-descent images (Baker & Matthews, IC);
    # the gradients wait in sd[4] and sd[5]
    weighted = Wt.shape[0] > 1
    on_grid = tx == np.floor(tx) and ty == np.floor(ty)
    itx = int(tx)
    ity = int(ty)
    P = 2 * half + 1
    if on_grid:
        # at whole pixels the spline weights are (1, 4, 1) / 6 and (-1, 0, 1) / 2:
        # along the rows first (hs, hd), then down the columns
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
        for k in range(n):
            _spline_weights(WT, tx + px[k], ty + py[k], wts, idx, k)
        for k in range(n):
            t[k], sd[4, k], sd[5, k] = _taps_grad(fT, WT, wts, idx, k)
    if weighted:
        k = 0
        for yy in range(-half, half + 1):
            for xx in range(-half, half + 1):
                wk[k] = Wt[int(np.floor(ty + yy + 0.5)), int(np.floor(tx + xx + 0.5))]
                k += 1
    sw = 0.0
    mean = 0.0
    for k in range(n):
        sw += wk[k]
        mean += wk[k] * t[k]
    if sw < max(24.0, 0.3 * n):  # too little of the patch is where matching is allowed
        out_reason[i] = FLAT
        return
    mean /= sw
    var = 0.0
    for k in range(n):
        var += wk[k] * (t[k] - mean) ** 2
    if np.sqrt(var / sw) < min_contrast:
        out_reason[i] = FLAT
        return
    # project the appearance subspace span{1, T} out of the steepest-descent images
    # (gx x, gy x, gx y, gy y, gx, gy): subtract their weighted means m and their
    # regressions c on the centred template, which is orthogonal to 1
    m0 = m1 = m2 = m3 = m4 = m5 = 0.0
    c0 = c1 = c2 = c3 = c4 = c5 = 0.0
    for k in range(n):
        w = wk[k]
        x = px[k]
        y = py[k]
        wx = w * sd[4, k]
        wy = w * sd[5, k]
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
        w = wk[k]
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
        w0, w1, w2, w3, w4, w5 = w * s0, w * s1, w * s2, w * s3, w * s4, w * s5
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
    if not _cholesky(Hm, L, 6, 1e-12):
        out_reason[i] = SINGULAR
        return
    for c in range(6):
        Ld[c] = 1.0 / L[c, c]
    constrained = la * la + lb * lb > 0.5
    if constrained:  # start on the epipolar line
        dist = la * cx + lb * cy + lc
        cx -= la * dist
        cy -= lb * dist
    x0, y0 = cx, cy
    reason = NOT_CONVERGED
    it = 0
    while it < max_iter:
        it += 1
        if not _patch_inside(H, W, A11, A12, A21, A22, cx, cy, half):
            reason = OUTSIDE
            break
        if not (A12 == 0.0 and A21 == 0.0
                and _resample_axes(f, W, A11, A22, cx, cy, half, wxs, ixs, rows, gs)):
            _resample(f, W, A11, A12, A21, A22, cx, cy, px, py, wts, idx, gs)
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
        _solve_reciprocal(L, Ld, g, dp, 6)
        # inverse composition W <- W o W(dp)^-1
        m11, m12, m21, m22 = 1.0 + dp[0], dp[2], dp[1], 1.0 + dp[3]
        det = m11 * m22 - m12 * m21
        if abs(det) < 1e-12:
            reason = SINGULAR
            break
        i11, i12, i21, i22 = m22 / det, -m12 / det, -m21 / det, m11 / det
        itx = -(i11 * dp[4] + i12 * dp[5])
        ity = -(i21 * dp[4] + i22 * dp[5])
        nA11 = A11 * i11 + A12 * i21
        nA12 = A11 * i12 + A12 * i22
        nA21 = A21 * i11 + A22 * i21
        nA22 = A21 * i12 + A22 * i22
        ncx = A11 * itx + A12 * ity + cx
        ncy = A21 * itx + A22 * ity + cy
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
    out_it[i] = it
    out_reason[i] = reason
    out_xy[i, 0] = cx
    out_xy[i, 1] = cy
    out_p[i, 0] = cx
    out_p[i, 1] = A11
    out_p[i, 2] = A12
    out_p[i, 3] = cy
    out_p[i, 4] = A21
    out_p[i, 5] = A22
    if reason == OUTSIDE:
        return
    # quality at the solution: resample once more, radiometry by regression (T = r0 + r1 S)
    if not _patch_inside(H, W, A11, A12, A21, A22, cx, cy, half):
        out_reason[i] = OUTSIDE
        return
    _resample(f, W, A11, A12, A21, A22, cx, cy, px, py, wts, idx, gs)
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
    out_p[i, 6] = r0
    out_p[i, 7] = r1
    out_ncc[i] = sst / np.sqrt(sss * var) if sss > 0 else 0.0
    vtv = 0.0
    for k in range(n):
        v = t[k] - (r0 + r1 * gs[k])
        vtv += wk[k] * v * v
    s0 = np.sqrt(vtv / (sw - 8))
    out_s0[i] = s0
    # shift covariance: sigma0^2 H^-1 of the projected-out problem (the radiometric
    # parameters eliminated), template-patch translation mapped by A into the search image
    for c in range(6):
        g[c] = 1.0 if c == 4 else 0.0
    _solve(L, g, e4, 6)
    for c in range(6):
        g[c] = 1.0 if c == 5 else 0.0
    _solve(L, g, e5, 6)
    q44, q45, q55 = e4[4], e4[5], e5[5]
    vxx = A11 * A11 * q44 + 2 * A11 * A12 * q45 + A12 * A12 * q55
    vyy = A21 * A21 * q44 + 2 * A21 * A22 * q45 + A22 * A22 * q55
    vxy = A11 * A21 * q44 + (A11 * A22 + A12 * A21) * q45 + A12 * A22 * q55
    if constrained:
        # only the component along the line is estimated: project the covariance
        tx_, ty_ = -lb, la
        along = tx_ * tx_ * vxx + 2 * tx_ * ty_ * vxy + ty_ * ty_ * vyy
        vxx = tx_ * tx_ * along
        vyy = ty_ * ty_ * along
    out_std[i, 0] = s0 * np.sqrt(max(vxx, 0.0))
    out_std[i, 1] = s0 * np.sqrt(max(vyy, 0.0))
    if quadratic and reason == OK:
        q[:] = 0.0
        q[0], q[1], q[2] = cx, A11, A12
        q[6], q[7], q[8] = cy, A21, A22
        q[12], q[13] = r0, r1
        ok2, s0q, va, vb = _quadratic(f, W, H, t, wk, sw, mono, q, 4, tol * 0.1, N14, L14, rhs, sol,
                                      per, wts, idx, la, lb, lc)
        if not ok2:
            out_reason[i] = SINGULAR if np.isfinite(s0q) else OUTSIDE
            return
        if (q[0] - x0) ** 2 + (q[6] - y0) ** 2 > max_shift * max_shift:
            out_reason[i] = SHIFT
            return
        out_xy[i, 0] = q[0]
        out_xy[i, 1] = q[6]
        out_p[i, 0], out_p[i, 1], out_p[i, 2] = q[0], q[1], q[2]
        out_p[i, 3], out_p[i, 4], out_p[i, 5] = q[6], q[7], q[8]
        out_p[i, 6], out_p[i, 7] = q[12], q[13]
        out_q[i, 0], out_q[i, 1], out_q[i, 2] = q[3], q[4], q[5]
        out_q[i, 3], out_q[i, 4], out_q[i, 5] = q[9], q[10], q[11]
        out_s0[i] = s0q
        if not constrained:
            out_std[i, 0] = np.sqrt(max(va, 0.0))
            out_std[i, 1] = np.sqrt(max(vb, 0.0))


@numba.njit(parallel=True, cache=True, fastmath=True)
def _lsm(T, S, Wt, txy, sxy, aff, lines, half, max_iter, tol, max_shift, smin, smax,
         min_contrast, quadratic, out_xy, out_p, out_q, out_s0, out_std, out_ncc, out_it, out_reason):
    N = txy.shape[0]
    n = (2 * half + 1) * (2 * half + 1)
    chunks = min(N, 64)
    out = (out_xy, out_p, out_q, out_s0, out_std, out_ncc, out_it, out_reason)
    fT = T.reshape(T.size)
    f = S.reshape(S.size)
    for ch in numba.prange(chunks):
        # scratch space once per chunk, not per point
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
        hs = np.empty((2 * half + 3, 2 * half + 1))
        hd = np.empty((2 * half + 3, 2 * half + 1))
        wxs = np.empty((2 * half + 1, 4))
        ixs = np.empty(2 * half + 1, np.int64)
        rows = np.empty((4 * half + 8, 2 * half + 1))
        wts = np.empty((16, n))
        idx = np.empty(n)
        k = 0
        for yy in range(-half, half + 1):
            for xx in range(-half, half + 1):
                px[k] = xx
                py[k] = yy
                for d in range(5):
                    for b in range(d + 1):
                        mono[d * (d + 1) // 2 + b, k] = float(xx) ** (d - b) * float(yy) ** b
                wk[k] = 1.0  # overwritten per point when there is a mask
                k += 1
        # every chunks-th point: each thread gets a sample of the whole batch, so a batch
        # sorted by position (a growth front, a grid) whose hard points cluster stays
        # balanced; contiguous blocks measured no faster from shared cache lines
        for i in range(ch, N, chunks):
            _lsm_point(T, S, fT, f, Wt, txy[i, 0], txy[i, 1], aff[i, 0], aff[i, 1], aff[i, 2],
                       aff[i, 3], sxy[i, 0], sxy[i, 1], half, max_iter, tol, max_shift, smin,
                       smax, min_contrast, quadratic, lines[i, 0], lines[i, 1], lines[i, 2], t,
                       wk, px, py, sd, gs, Hm, L, g, Ld, dp, e4, e5, N14, L14, rhs, sol, q, mono, per, hs,
                       hd, wxs, ixs, rows, wts, idx, out, i)


@numba.njit(cache=True)
def _spline_columns(a, c0, c1, z, horizon):
    """In place: cubic B-spline coefficients down columns c0..c1 of a, mirror boundaries.

    The recursive filter of Unser (1999): a causal pass initialised over the
    mirrored signal, then an anticausal one; the rows are swept as vectors.
    """
    H = a.shape[0]
    if H == 1:
        return
    # causal initialisation over the mirrored signal
    zk = z
    for k in range(1, min(horizon, H)):
        for j in range(c0, c1):
            a[0, j] += zk * a[k, j]
        zk *= z
    for r in range(1, H):
        for j in range(c0, c1):
            a[r, j] += z * a[r - 1, j]
    end = z / (z * z - 1.0)
    for j in range(c0, c1):
        a[H - 1, j] = end * (a[H - 1, j] + z * a[H - 2, j])
    for r in range(H - 2, -1, -1):
        for j in range(c0, c1):
            a[r, j] = z * (a[r + 1, j] - a[r, j])
    for r in range(H):
        for j in range(c0, c1):
            a[r, j] *= 6.0


@numba.njit(parallel=True, cache=True)
def _filter_columns(a, z, horizon):
    block = 64
    nb = (a.shape[1] + block - 1) // block
    for b in numba.prange(nb):
        _spline_columns(a, b * block, min(a.shape[1], (b + 1) * block), z, horizon)


@numba.njit(parallel=True, cache=True)
def _filter_rows(a, z, horizon):
    H, W = a.shape
    block = 8
    for b in numba.prange((H + block - 1) // block):
        r0 = b * block
        m = min(H, r0 + block) - r0
        t = np.empty((W, m))  # the block transposed: its rows become columns
        for c in range(W):
            for r in range(m):
                t[c, r] = a[r0 + r, c]
        _spline_columns(t, 0, m, z, horizon)
        for r in range(m):
            for c in range(W):
                a[r0 + r, c] = t[c, r]


def _spline_filter(a):
    """In place: cubic B-spline coefficients of a 2-D float64 array, rows then columns.

    Both passes run the recursion across many lines at once (whole rows for
    the columns, transposed blocks of 8 rows for the rows).
    """
    z = np.sqrt(3.0) - 2.0
    horizon = int(np.ceil(np.log(1e-12) / np.log(abs(z))))
    _filter_rows(a, z, horizon)
    _filter_columns(a, z, horizon)


def prefilter(image) -> np.ndarray:
    """Cubic B-spline coefficients of an image (float64), the form :func:`match` samples.

    Separable recursive filtering (Unser, "Splines: a perfect fit for signal
    and image processing", 1999) with mirror boundaries, as
    ``scipy.ndimage.spline_filter(image, 3, mode="mirror")`` computes it.
    Pass the result with ``prefiltered=True`` to reuse it across calls
    (tracking matches one frame many times).
    """
    a = np.array(image, dtype=np.float64, order="C", copy=True)
    if a.ndim != 2:
        raise ShapeError(f"image: expected a 2-D image, got shape {a.shape}")
    _spline_filter(a)
    return a


def _finite_rows(a) -> np.ndarray:
    """Rows of a (N, k) array free of NaN and inf, column by column (numpy reduces short rows slowly)."""
    ok = np.isfinite(a[:, 0])
    for j in range(1, a.shape[1]):
        ok &= np.isfinite(a[:, j])
    return ok


def match(template, search, template_xy, search_xy, *, affine=None, epipolar=None,
          template_mask=None, config: LSMConfig = LSMConfig(),
          prefiltered: bool = False) -> LSMResult:
    """Match N template points into the search image by least squares.

    Parameters
    ----------
    template, search : ndarray, shape (H, W)
        Grey images (any real dtype; converted to float64 once).
    template_xy : array_like, shape (N, 2)
        Patch centres in the template image (sub-pixel allowed).
    search_xy : array_like, shape (N, 2)
        Approximate positions in the search image.
    affine : array_like, shape (N, 4), optional
        Approximate linear part ``(a1, a2, b1, b2)`` (default identity), e.g.
        from a matched neighbour.
    epipolar : array_like, shape (N, 3), optional
        Lines ``a x + b y + c = 0`` (``a^2 + b^2 = 1``) in the search image
        that the matches must lie on (the multiphoto geometric constraint of
        Gruen & Baltsavias 1988; :func:`mocaplab.geometry.epipolar_tangents`
        computes them from a rig).  Constrained matches report the shift
        precision along the line only.
    template_mask : ndarray of bool, shape (H, W), optional
        Template pixels that may take part in matching (e.g. the person): a
        patch that straddles the silhouette is matched on the person alone
        (weighted least squares with weights 0 outside the mask).
    config : LSMConfig
    prefiltered : bool
        The images are already :func:`prefilter` output.

    Returns
    -------
    LSMResult

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> from scipy.ndimage import gaussian_filter, shift
    >>> img = gaussian_filter(rng.normal(128, 40, (80, 80)), 1.5)
    >>> moved = shift(img, (0.3, -0.7), order=3)  # content moves by (-0.7, +0.3) in (x, y)
    >>> r = match(img, moved, [[40.0, 40.0]], [[40.0, 40.0]])
    >>> bool(r.success[0]), np.round(r.xy[0] - 40.0, 1).tolist()
    (True, [-0.7, 0.3])
    """
    if prefiltered:
        T = np.ascontiguousarray(template, dtype=np.float64)
        S = np.ascontiguousarray(search, dtype=np.float64)
    else:
        T = prefilter(template)
        S = T if search is template else prefilter(search)
    if T.ndim != 2 or S.ndim != 2:
        raise ShapeError(f"template, search: expected 2-D images, got {T.shape} and {S.shape}")
    txy = np.ascontiguousarray(template_xy, dtype=np.float64).reshape(-1, 2)
    sxy = np.ascontiguousarray(search_xy, dtype=np.float64).reshape(-1, 2)
    if txy.shape != sxy.shape:
        raise ShapeError(f"template_xy, search_xy: expected equal shapes (N, 2), got "
                         f"{txy.shape} and {sxy.shape}")
    N = len(txy)
    if affine is None:
        aff = np.tile([1.0, 0.0, 0.0, 1.0], (N, 1))
    else:
        aff = np.ascontiguousarray(affine, dtype=np.float64).reshape(-1, 4)
        if len(aff) != N:
            raise ShapeError(f"affine: expected shape ({N}, 4), got {aff.shape}")
    if config.patch % 2 != 1 or config.patch < 5:
        raise ValueError(f"config.patch: expected an odd size >= 5, got {config.patch}")
    finite = _finite_rows(txy) & _finite_rows(sxy) & _finite_rows(aff)
    out_xy = np.full((N, 2), np.nan)
    out_p = np.full((N, 8), np.nan)
    out_q = np.zeros((N, 6))
    out_s0 = np.full(N, np.nan)
    out_std = np.full((N, 2), np.nan)
    out_ncc = np.full(N, np.nan)
    out_it = np.zeros(N, np.int32)
    out_reason = np.full(N, OUTSIDE, np.int32)
    if epipolar is None:
        lines = np.zeros((N, 3))
    else:
        lines = np.ascontiguousarray(epipolar, dtype=np.float64).reshape(-1, 3)
        if len(lines) != N:
            raise ShapeError(f"epipolar: expected shape ({N}, 3), got {lines.shape}")
        norm = np.hypot(lines[:, 0], lines[:, 1])
        finite &= _finite_rows(lines) & (norm > 0)
        lines = lines / np.where(norm > 0, norm, 1.0)[:, None]
    if template_mask is None:
        Wt = np.ones((1, 1))
    else:
        Wt = np.ascontiguousarray(template_mask, dtype=np.float64)
        if Wt.shape != T.shape:
            raise ShapeError(f"template_mask: expected shape {T.shape}, got {Wt.shape}")
    if config.model not in ("affine", "quadratic"):
        raise ValueError(f"config.model: expected 'affine' or 'quadratic', got {config.model!r}")
    outs = (out_xy, out_p, out_q, out_s0, out_std, out_ncc, out_it, out_reason)
    args = (config.patch // 2, config.max_iter, config.tol, config.max_shift, config.min_scale,
            config.max_scale, config.min_contrast, config.model == "quadratic")
    if finite.all():
        _lsm(T, S, Wt, txy, sxy, aff, lines, *args, *outs)
    elif finite.any():
        idx = np.nonzero(finite)[0]
        o = [a[idx] for a in outs]
        _lsm(T, S, Wt, txy[idx], sxy[idx], aff[idx], lines[idx], *args, *o)
        for full, part in zip(outs, o, strict=True):
            full[idx] = part
    return LSMResult(*outs)
