"""Finding a point again in the next frame: normalised cross-correlation over a search box.

The first half of the paper's tracking step (section 2.3): around the
predicted position of a point in frame i+1, a box of candidate integer
positions is scanned for the best normalised cross-correlation (NCC) with the
point's patch of frame i, and the best one, refined to sub-pixel by a
parabola through its neighbours' scores, is where temporal least squares
matching starts.  :func:`ncc_search` does it for N points in compiled code
(the same score as OpenCV's ``matchTemplate`` with ``TM_CCOEFF_NORMED``, but
for a batch of points without a Python loop); the tests hold it against that
and against a plain numpy reference.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from ..errors import ConfigError, ShapeError, check_array

__all__ = ["BoxSearch", "ncc_search"]


class BoxSearch(NamedTuple):
    """Result of :func:`ncc_search` for N points.

    xy : (N, 2) best position in the search image, sub-pixel (NaN where no
        candidate could be scored)
    score : (N,) its NCC in [-1, 1] (NaN likewise)
    peak : (N,) the second-best score over candidates at least two pixels from the best
        (NaN when there is none): a score close to ``score`` means an ambiguous match
    """

    xy: np.ndarray
    score: np.ndarray
    peak: np.ndarray


@numba.njit(cache=True, nogil=True)
def _search_one(T, S, tx, ty, sx, sy, half, radius, min_std, scores):
    """Scores (2r+1, 2r+1) of the template patch at (tx, ty) against search positions around
    (sx, sy); returns False when the template patch is outside or flat."""
    H, W = T.shape
    HS, WS = S.shape
    if tx - half < 0 or ty - half < 0 or tx + half >= W or ty + half >= H:
        return False
    P = 2 * half + 1
    n = P * P
    mean = 0.0
    for r in range(P):
        for c in range(P):
            mean += T[ty - half + r, tx - half + c]
    mean /= n
    ss = 0.0
    for r in range(P):
        for c in range(P):
            d = T[ty - half + r, tx - half + c] - mean
            ss += d * d
    if ss <= min_std * min_std * n:
        return False
    tnorm = np.sqrt(ss)
    D = 2 * radius + 1
    for i in range(D):
        for j in range(D):
            cy = sy - radius + i
            cx = sx - radius + j
            if cx - half < 0 or cy - half < 0 or cx + half >= WS or cy + half >= HS:
                scores[i, j] = np.nan
                continue
            s1 = 0.0
            s2 = 0.0
            st = 0.0
            for r in range(P):
                for c in range(P):
                    g = S[cy - half + r, cx - half + c]
                    s1 += g
                    s2 += g * g
                    st += (T[ty - half + r, tx - half + c] - mean) * g
            var = s2 - s1 * s1 / n
            if var <= 1e-12:
                scores[i, j] = np.nan
            else:
                scores[i, j] = st / (tnorm * np.sqrt(var))
    return True


@numba.njit(cache=True, nogil=True)
def _parabola(a, b, c):
    """Offset in [-0.5, 0.5] of the vertex of the parabola through (-1, a), (0, b), (1, c)."""
    den = a - 2.0 * b + c
    if not (den < 0.0):
        return 0.0
    off = 0.5 * (a - c) / den
    return min(0.5, max(-0.5, off))


@numba.njit(cache=True, nogil=True)
def _search_batch(T, S, txy, sxy, half, radius, min_std, out_xy, out_score, out_peak):
    D = 2 * radius + 1
    scores = np.empty((D, D))
    for k in range(txy.shape[0]):
        out_xy[k, 0] = np.nan
        out_xy[k, 1] = np.nan
        out_score[k] = np.nan
        out_peak[k] = np.nan
        if not (np.isfinite(txy[k, 0]) and np.isfinite(txy[k, 1]) and np.isfinite(sxy[k, 0])
                and np.isfinite(sxy[k, 1])):
            continue
        tx = int(np.floor(txy[k, 0] + 0.5))
        ty = int(np.floor(txy[k, 1] + 0.5))
        sx = int(np.floor(sxy[k, 0] + 0.5))
        sy = int(np.floor(sxy[k, 1] + 0.5))
        if not _search_one(T, S, tx, ty, sx, sy, half, radius, min_std, scores):
            continue
        bi = -1
        bj = -1
        best = -np.inf
        for i in range(D):
            for j in range(D):
                v = scores[i, j]
                if v == v and v > best:
                    best = v
                    bi = i
                    bj = j
        if bi < 0:
            continue
        second = -np.inf
        for i in range(D):
            for j in range(D):
                v = scores[i, j]
                if v == v and max(abs(i - bi), abs(j - bj)) >= 2 and v > second:
                    second = v
        ox = 0.0
        oy = 0.0
        if 0 < bj < D - 1 and scores[bi, bj - 1] == scores[bi, bj - 1] \
                and scores[bi, bj + 1] == scores[bi, bj + 1]:
            ox = _parabola(scores[bi, bj - 1], best, scores[bi, bj + 1])
        if 0 < bi < D - 1 and scores[bi - 1, bj] == scores[bi - 1, bj] \
                and scores[bi + 1, bj] == scores[bi + 1, bj]:
            oy = _parabola(scores[bi - 1, bj], best, scores[bi + 1, bj])
        # The template's sub-pixel offset carries over: the patch was taken at the
        # rounded position, so the match of the exact point lies as far from the best
        # integer candidate.
        out_xy[k, 0] = sx - radius + bj + ox + (txy[k, 0] - tx)
        out_xy[k, 1] = sy - radius + bi + oy + (txy[k, 1] - ty)
        out_score[k] = best
        if second > -np.inf:
            out_peak[k] = second


def ncc_search(template, search, template_xy, predicted_xy, *, radius: int, patch: int = 13,
               min_contrast: float = 1.0) -> BoxSearch:
    """Best normalised cross-correlation in a box around each predicted position.

    Parameters
    ----------
    template, search : ndarray, shape (HT, WT), (H, W)
        Grey images (any real dtype): frame i and frame i+1 of one camera.
    template_xy : array_like, shape (N, 2)
        The points in ``template``; each patch is taken at the nearest pixel.
    predicted_xy : array_like, shape (N, 2)
        Where each point is expected in ``search``; the box is the integer
        positions within ``radius`` pixels (in x and in y) of the nearest pixel.
    radius : int
        Half the side of the search box, pixels (>= 1).
    patch : int
        Side of the square patch (odd, >= 3).
    min_contrast : float
        Template patches whose grey-level standard deviation is below this are
        not searched (NaN results).

    Returns
    -------
    BoxSearch
        NaN rows where a point's inputs are NaN, its patch leaves the template
        image or is flat, or no candidate lies inside the search image.

    Notes
    -----
    The score is Pearson's correlation of the two patches' grey values (the
    ``TM_CCOEFF_NORMED`` of OpenCV's ``matchTemplate``); the sub-pixel offset is
    the vertex of the parabola through the best score and its two neighbours,
    separately in x and y, clipped to half a pixel.  The cost is
    ``(2 radius + 1)^2 patch^2`` per point, so large motions should come with a
    good prediction rather than a large box.

    Examples
    --------
    >>> rng = np.random.default_rng(1)
    >>> from scipy.ndimage import gaussian_filter
    >>> img = gaussian_filter(rng.normal(128, 40, (60, 80)), 1.2)
    >>> moved = np.roll(img, (2, -5), axis=(0, 1))  # content moves by (-5, +2) in (x, y)
    >>> r = ncc_search(img, moved, [[40.0, 30.0]], [[40.0, 30.0]], radius=6)
    >>> np.round(r.xy[0], 1).tolist(), bool(r.score[0] > 0.99)
    ([35.0, 32.0], True)
    """
    T = np.ascontiguousarray(check_array("template", template, ("H", "W"), dtype=None),
                             dtype=np.float64)
    S = np.ascontiguousarray(check_array("search", search, ("H", "W"), dtype=None),
                             dtype=np.float64)
    txy = np.ascontiguousarray(check_array("template_xy", template_xy, ("N", 2), finite=False))
    pxy = np.ascontiguousarray(check_array("predicted_xy", predicted_xy, ("N", 2), finite=False))
    if txy.shape != pxy.shape:
        raise ShapeError(f"template_xy, predicted_xy: expected equal shapes (N, 2), got "
                         f"{txy.shape} and {pxy.shape}")
    if isinstance(radius, bool) or not isinstance(radius, int | np.integer) or radius < 1:
        raise ConfigError(f"radius: expected an integer >= 1, got {radius!r}")
    if isinstance(patch, bool) or not isinstance(patch, int | np.integer) or patch < 3 \
            or patch % 2 != 1:
        raise ConfigError(f"patch: expected an odd integer >= 3, got {patch!r}")
    N = len(txy)
    xy = np.empty((N, 2))
    score = np.empty(N)
    peak = np.empty(N)
    _search_batch(T, S, txy, pxy, int(patch) // 2, int(radius), float(min_contrast), xy, score,
                  peak)
    return BoxSearch(xy, score, peak)
