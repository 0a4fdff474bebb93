"""Cubic B-spline images for least squares matching (the paper, section 2.2).

Least squares matching resamples the search patch at sub-pixel positions in
every iteration.  It does so by cubic spline interpolation in float64
(Unser, "Splines: a perfect fit for signal and image processing", 1999): an
image is prefiltered once into B-spline coefficients (:func:`prefilter`), then
each sample costs 16 taps, and the spline's exact derivative gives the
gradients.  Texture close to the Nyquist frequency, as sharp video has,
needs it: cubic convolution (Keys) or bilinear interpolation shift such
texture by hundredths of a pixel.

Besides :func:`prefilter`, the module holds the compiled sampling helpers
that the kernels inline (:func:`resample`, :func:`resample_axes`,
:func:`spline_weights`, :func:`taps_grad`).  They read the coefficient image
flattened row by row, of width ``W``.

Convention: a sample at (x, y) (x = column, the centre of pixel [0, 0] at
(0, 0)) reads the coefficients of columns ``floor(x) - 1 .. floor(x) + 2``
and rows ``floor(y) - 1 .. floor(y) + 2``; :func:`inside` is where all 16 are
in the image.  The weights are kept six times the B-spline's (and the
derivative weights twice the derivative's), the factors coming off once at
the end.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from ..errors import ConfigError, ShapeError, check_array

__all__ = ["MARGIN", "Prefiltered", "as_prefiltered", "inside", "patch_inside", "prefilter",
           "prefilter_region", "resample", "resample_axes", "sample_box", "spline_weights", "taps_grad"]

_POLE = np.sqrt(3.0) - 2.0  # the pole z of the cubic B-spline's recursive filter (Unser 1999)
# Columns and rows of image around a region that its prefilter also reads: the recursive
# filter's response to the signal k pixels away falls as |z|^k, below 1e-14 here, so that
# the region's coefficients equal the whole image's to about 1e-11 grey levels
MARGIN = int(np.ceil(np.log(1e-14) / np.log(abs(_POLE))))


@numba.njit(inline="always")
def inside(box, x, y):
    """The 4 x 4 taps of a sample at (x, y) lie in the valid coefficients ``box`` (:func:`sample_box`)."""
    return x >= box[0] and y >= box[1] and x < box[2] and y < box[3]


@numba.njit(inline="always")
def patch_inside(box, A11, A12, A21, A22, cx, cy, half):
    """All samples of the patch are :func:`inside` (the warp is affine: its corners decide).

    The patch is the square ``[-half, half]^2`` mapped by ``x' = A x + c``.
    A margin of 1e-9 px keeps the interior samples inside against rounding.
    """
    for sx in (-half, half):
        for sy in (-half, half):
            X = A11 * sx + A12 * sy + cx
            Y = A21 * sx + A22 * sy + cy
            if not (X >= box[0] + 1e-9 and Y >= box[1] + 1e-9 and X < box[2] - 1e-9
                    and Y < box[3] - 1e-9):
                return False
    return True


@numba.njit(inline="always")
def resample(f, W, A11, A12, A21, A22, cx, cy, px, py, wts, idx, out):
    """Values of the cubic spline at the affinely warped patch pixels (px, py) into ``out``.

    ``f`` is the coefficient image flattened (width W); the caller checks
    :func:`patch_inside`.  Two passes: the positions, tap offsets and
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
def resample_axes(f, W, A11, A22, cx, cy, half, wxs, ixs, rows, out):
    """:func:`resample` for a warp without rotation or shear (A12 = A21 = 0), separably.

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
def spline_weights(W, X, Y, wts, idx, k):
    """Tap offset and weights of the spline at (X, Y) into ``idx[k]`` and ``wts[:, k]``.

    Six times the weights and twice their derivatives, x in rows 0-3 and 8-11,
    y in rows 4-7 and 12-15 (as :func:`resample`).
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
def taps_grad(f, W, wts, idx, k):
    """Value and gradient of the spline from the taps at ``idx[k]`` (see :func:`spline_weights`)."""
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
    """In place: :func:`_spline_columns` over blocks of 64 columns in parallel."""
    block = 64
    nb = (a.shape[1] + block - 1) // block
    for b in numba.prange(nb):
        _spline_columns(a, b * block, min(a.shape[1], (b + 1) * block), z, horizon)


@numba.njit(parallel=True, cache=True)
def _filter_rows(a, z, horizon):
    """In place: the filter along the rows, over transposed blocks of 8 rows in parallel."""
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


def prefilter(image) -> np.ndarray:
    """Cubic B-spline coefficients of an image (float64), the form :func:`mocaplab.lsm.match` samples.

    Separable recursive filtering (Unser 1999) with mirror boundaries, as
    ``scipy.ndimage.spline_filter(image, 3, mode="mirror")`` computes it:
    rows first, then columns, each pass running the recursion across many
    lines at once.  Pass the result with ``prefiltered=True`` to
    :func:`mocaplab.lsm.match` to reuse it across calls (tracking matches one
    frame many times).

    Parameters
    ----------
    image : array_like, shape (H, W)
        Grey image of any real dtype.

    Returns
    -------
    ndarray, shape (H, W)
        The coefficients (a new C-contiguous float64 array).

    Examples
    --------
    >>> from scipy.ndimage import spline_filter
    >>> img = np.random.default_rng(0).normal(100.0, 20.0, (30, 40))
    >>> bool(np.allclose(prefilter(img), spline_filter(img, 3, mode="mirror")))
    True
    """
    a = np.array(check_array("image", image, ("H", "W"), dtype=None), dtype=np.float64, order="C",
                 copy=True)
    return _prefilter_in_place(a)


def _prefilter_in_place(a: np.ndarray) -> np.ndarray:
    """:func:`prefilter` of a C-contiguous float64 array, in place; returns it."""
    z = _POLE
    horizon = int(np.ceil(np.log(1e-12) / np.log(abs(z))))
    _filter_rows(a, z, horizon)
    _filter_columns(a, z, horizon)
    return a


class Prefiltered(NamedTuple):
    """Cubic B-spline coefficients of a region of an image, for :func:`mocaplab.lsm.match`.

    Made by :func:`prefilter_region`; passed to :func:`mocaplab.lsm.match` as
    the template or search image, it is reused across calls (tracking
    matches one frame many times, a few points at a time).  Matching reads
    only the coefficients of ``valid``: a patch whose taps leave it is
    ``OUTSIDE``.

    coef : ndarray, shape (h, w)
        The coefficients of the image pixels ``[x0, x0 + w) x [y0, y0 + h)``,
        C-contiguous float64.
    origin : (int, int)
        ``(x0, y0)``, the image pixel of ``coef[0, 0]``.
    valid : (int, int, int, int)
        ``(x0, y0, x1, y1)``: the image pixels ``[x0, x1) x [y0, y1)`` whose
        coefficients equal the whole image's :func:`prefilter` (to 1e-11 grey
        levels; :data:`MARGIN` pixels of the image around them were read).
    shape : (int, int)
        ``(H, W)`` of the whole image.
    """

    coef: np.ndarray
    origin: tuple[int, int]
    valid: tuple[int, int, int, int]
    shape: tuple[int, int]


def prefilter_region(image, region=None) -> Prefiltered:
    """Cubic B-spline coefficients of a region of an image: :func:`prefilter` over the region alone.

    The recursive filter runs over the region and :data:`MARGIN` pixels of
    the image around it (fewer where the image ends), so that the
    coefficients of the region are those of the whole image's prefilter
    (Unser 1999, mirror boundaries at the image's border) to 1e-11 grey
    levels: on a large image with few points it costs a fraction of the
    whole prefilter.

    Parameters
    ----------
    image : array_like, shape (H, W)
        Grey image of any real dtype.
    region : (int, int, int, int), optional
        ``(x0, y0, x1, y1)``: the pixels ``[x0, x1) x [y0, y1)`` wanted,
        clipped to the image (default the whole image);
        :func:`mocaplab.lsm.template_region` and
        :func:`mocaplab.lsm.search_region` give the regions a batch of points
        needs.

    Returns
    -------
    Prefiltered

    Raises
    ------
    ShapeError
        ``image`` is not two-dimensional.
    ConfigError
        ``region`` is not four integers or does not overlap the image.

    Examples
    --------
    >>> img = np.random.default_rng(0).normal(100.0, 20.0, (300, 400))
    >>> part = prefilter_region(img, (150, 100, 200, 140))
    >>> x0, y0 = part.origin
    >>> inner = part.coef[100 - y0:140 - y0, 150 - x0:200 - x0]
    >>> bool(np.abs(inner - prefilter(img)[100:140, 150:200]).max() < 1e-11)
    True
    """
    img = check_array("image", image, ("H", "W"), dtype=None)
    H, W = img.shape
    if region is None:
        region = (0, 0, W, H)
    try:
        x0, y0, x1, y1 = (int(v) for v in region)
    except (TypeError, ValueError):
        raise ConfigError(f"region: expected four integers (x0, y0, x1, y1), got {region!r}") from None
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    if x0 >= x1 or y0 >= y1:
        raise ConfigError(f"region: expected (x0, y0, x1, y1) with x0 < x1, y0 < y1 overlapping the "
                          f"{W} x {H} image, got {tuple(region)!r}")
    cx0, cy0 = max(x0 - MARGIN, 0), max(y0 - MARGIN, 0)
    cx1, cy1 = min(x1 + MARGIN, W), min(y1 + MARGIN, H)
    a = np.array(img[cy0:cy1, cx0:cx1], dtype=np.float64, order="C", copy=True)
    return Prefiltered(_prefilter_in_place(a), (cx0, cy0), (x0, y0, x1, y1), (H, W))


def as_prefiltered(name: str, value) -> Prefiltered:
    """``value`` (a :class:`Prefiltered`) checked, or a :class:`ShapeError` naming ``name``."""
    coef = np.ascontiguousarray(check_array(f"{name}.coef", value.coef, ("h", "w")))
    (ox, oy), (x0, y0, x1, y1), (H, W) = value.origin, value.valid, value.shape
    h, w = coef.shape
    if not (0 <= ox <= x0 < x1 <= ox + w <= W and 0 <= oy <= y0 < y1 <= oy + h <= H):
        raise ShapeError(f"{name}: expected coefficients of shape (h, w) at origin (x0, y0) that "
                         f"cover valid within the image shape, got coef {coef.shape}, origin "
                         f"{value.origin}, valid {value.valid}, shape {value.shape}")
    return Prefiltered(coef, (int(ox), int(oy)), (int(x0), int(y0), int(x1), int(y1)),
                       (int(H), int(W)))


def sample_box(p: Prefiltered) -> tuple[float, float, float, float]:
    """``(xlo, ylo, xhi, yhi)``: where a sample's 4 x 4 taps lie in ``p.valid``, in ``p.coef``'s pixels.

    A sample at (x, y) of ``p.coef`` is :func:`inside` when ``xlo <= x <
    xhi`` and ``ylo <= y < yhi``; for a whole image of (H, W) pixels the box
    is ``(1, 1, W - 3, H - 3)``.
    """
    (ox, oy), (x0, y0, x1, y1) = p.origin, p.valid
    return (float(x0 - ox) + 1.0, float(y0 - oy) + 1.0, float(x1 - ox) - 3.0, float(y1 - oy) - 3.0)
