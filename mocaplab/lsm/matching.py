"""Least squares matching of a batch of points: :func:`match` (the paper, section 2.2).

The surface measurement of the paper (section 2.2) matches a 13 x 13
template patch of the centre image into each search image by the adaptive
least squares method (Gruen 1985): an affine geometric transformation and
an offset and gain of the grey levels.  :func:`match` does that for N
points at once in compiled code (:mod:`mocaplab.lsm.kernel`, the inverse
compositional formulation of Baker & Matthews 2004), on cubic B-spline
images (Unser 1999, :mod:`mocaplab.lsm.spline`), optionally with the
second-order geometric model of :mod:`mocaplab.lsm.quadratic` and the
multiphoto geometric constraint (an epipolar line per point, Gruen &
Baltsavias 1988).

Nothing raises for a bad point: each gets a reason code
(:data:`~mocaplab.lsm.kernel.REASONS`); only bad input raises, as a
:mod:`mocaplab.errors` type.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from ..errors import ConfigError, ShapeError, check_array
from .kernel import OK, OUTSIDE, ROUND_TRIP, Batch, Settings, match_batch
from .spline import Prefiltered, as_prefiltered, prefilter_region, sample_box

__all__ = ["LSMConfig", "LSMResult", "match", "search_region", "template_region"]


@dataclass(frozen=True)
class LSMConfig:
    patch: int = 13              # patch side in pixels (odd)
    max_iter: int = 30           # iteration cap
    tol: float = 0.01            # convergence: shift update below this many pixels
    max_shift: float = 6.0       # divergence: position moved farther than this from the start
    min_scale: float = 0.5       # divergence: singular values of the affine part leave [min, max]
    max_scale: float = 2.0
    min_contrast: float = 1.0    # template standard deviation (grey levels) below which it is flat
    # "quadratic" or "affine" (Gruen 1985, 6 geometric parameters).  "quadratic": after
    # the affine solution, Gauss-Newton with second-order terms (12 geometric parameters),
    # which removes the bias of an affine patch on a curved surface.  The default
    # because on the studio's true correspondences it halves the error (median 0.11 vs
    # 0.22 px, interior 0.066 vs 0.143 px) and its covariance is the more honest
    # (empirical over predicted sigma 3.5 vs 6.0 on all body points, 1.6 vs 4.0 in the
    # interior), at about 3 times the affine time per point
    model: str = "quadratic"
    # match every converged point back, from the search image into the template image, and
    # add the round trip's miss to its covariance as a model error (see match); a point whose
    # match back fails is ROUND_TRIP.  Empirical over predicted sigma on the studio body's true
    # correspondences (second order; all / interior / near contours): 3.55 / 1.61 / 3.96
    # without, 1.30 / 0.89 / 1.35 with; photo-textured studio 2.04 / 0.79 / 3.58 and
    # 1.23 / 0.87 / 1.34.  It doubles the time per point
    round_trip: bool = True

    def __post_init__(self):
        for name in ("tol", "max_shift", "min_scale", "max_scale", "min_contrast"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) \
                    or v < 0 or (name != "min_contrast" and v == 0):
                raise ConfigError(f"config.{name}: expected a finite positive number, got {v!r}")
        if not self.min_scale < self.max_scale:
            raise ConfigError(f"config.min_scale, max_scale: expected min < max, got "
                              f"{self.min_scale!r}, {self.max_scale!r}")
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, int) \
                or self.max_iter < 1:
            raise ConfigError(f"config.max_iter: expected an integer >= 1, got {self.max_iter!r}")
        if not isinstance(self.round_trip, bool):
            raise ConfigError(f"config.round_trip: expected True or False, got {self.round_trip!r}")


class LSMResult(NamedTuple):
    """Per point results of :func:`match` (N points).

    xy : (N, 2) matched position in the search image (the template centre mapped)
    params : (N, 8) ``a0, a1, a2, b0, b1, b2, r0, r1`` in Gruen's form
    quadratic : (N, 6) second-order terms ``a3, a4, a5, b3, b4, b5`` of x^2, x y, y^2
        (zero for the affine model)
    sigma0 : (N,) a-posteriori standard deviation of unit weight (grey levels)
    std_xy : (N, 2) standard deviations of the matched position (pixels), the square
        roots of ``cov_xy``'s diagonal
    cov_xy : (N, 2, 2) covariance of the matched position (pixels^2): Gruen's
        ``sigma0^2 Q`` of the shifts widened by the residuals' spatial correlation
        (:mod:`mocaplab.lsm.correlation`); of rank one along the line for
        epipolar-constrained matches
    ncc : (N,) normalised cross-correlation of template and matched patch
    iterations : (N,)
    reason : (N,) 0 converged, else an index into REASONS
    """

    xy: np.ndarray
    params: np.ndarray
    quadratic: np.ndarray
    sigma0: np.ndarray
    std_xy: np.ndarray
    cov_xy: np.ndarray
    ncc: np.ndarray
    iterations: np.ndarray
    reason: np.ndarray

    @property
    def success(self) -> np.ndarray:
        return self.reason == OK


def _finite_rows(a) -> np.ndarray:
    """Rows of a (N, k) array free of NaN and inf, column by column (numpy reduces short rows slowly)."""
    ok = np.isfinite(a[:, 0])
    for j in range(1, a.shape[1]):
        ok &= np.isfinite(a[:, j])
    return ok


def _empty_result(N: int) -> LSMResult:
    """An :class:`LSMResult` of N points that were not matched (reason ``OUTSIDE``)."""
    return LSMResult(np.full((N, 2), np.nan), np.full((N, 8), np.nan), np.zeros((N, 6)),
                     np.full(N, np.nan), np.full((N, 2), np.nan), np.full((N, 2, 2), np.nan),
                     np.full(N, np.nan),
                     np.zeros(N, np.int32), np.full(N, OUTSIDE, np.int32))


def _settings(config: LSMConfig) -> Settings:
    """The kernel's settings from a config, or a :class:`ConfigError`."""
    if config.patch % 2 != 1 or config.patch < 5:
        raise ConfigError(f"config.patch: expected an odd size >= 5, got {config.patch}")
    if config.model not in ("affine", "quadratic"):
        raise ConfigError(f"config.model: expected 'affine' or 'quadratic', got {config.model!r}")
    return Settings(config.patch // 2, config.max_iter, config.tol, config.max_shift,
                    config.min_scale, config.max_scale, config.min_contrast,
                    config.model == "quadratic")


def template_region(template_xy, *, config: LSMConfig = LSMConfig()) -> tuple[int, int, int, int]:
    """The template pixels the patches of a batch read: ``(x0, y0, x1, y1)`` for :func:`prefilter_region`.

    Parameters
    ----------
    template_xy : array_like, shape (N, 2)
        Patch centres (rows with NaN are left out).
    config : LSMConfig

    Returns
    -------
    (int, int, int, int)
        The pixels ``[x0, x1) x [y0, y1)`` (not clipped to the image) that
        hold every patch's 4 x 4 spline taps; ``(0, 0, 0, 0)`` when no row is
        finite.
    """
    txy = check_array("template_xy", template_xy, ("N", 2))
    txy = txy[_finite_rows(txy)]
    if len(txy) == 0:
        return (0, 0, 0, 0)
    half = _settings(config).half
    lo = np.floor(txy.min(axis=0)).astype(int) - half - 2
    hi = np.floor(txy.max(axis=0)).astype(int) + half + 5
    return (int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]))


def search_region(search_xy, *, affine=None, epipolar=None,
                  config: LSMConfig = LSMConfig()) -> tuple[int, int, int, int]:
    """The search pixels that matching a batch may read: ``(x0, y0, x1, y1)`` for :func:`prefilter_region`.

    Every start (moved onto its epipolar line when one is given) with a
    reach of ``config.max_shift`` (farther the match fails by ``SHIFT``), the
    patch's half diagonal scaled by ``config.max_scale`` or the start's
    larger linear part (beyond it by ``SCALE``), a patch side more for the
    second-order terms and the spline's taps.  Matching from a
    :func:`prefilter_region` of this region gives the whole image's results
    (to rounding), except that a point which fails by ``SHIFT`` or ``SCALE``
    with a last step out of the region is reported ``OUTSIDE``.

    Parameters
    ----------
    search_xy : array_like, shape (N, 2)
        Approximate positions (rows with NaN are left out).
    affine : array_like, shape (N, 4), optional
        Approximate linear parts ``(a1, a2, b1, b2)`` (default identity).
    epipolar : array_like, shape (N, 3), optional
        Lines ``a x + b y + c = 0`` the matches are kept on.
    config : LSMConfig

    Returns
    -------
    (int, int, int, int)
        The pixels ``[x0, x1) x [y0, y1)`` (not clipped to the image);
        ``(0, 0, 0, 0)`` when no row is finite.
    """
    sxy = check_array("search_xy", search_xy, ("N", 2))
    N = len(sxy)
    aff = None if affine is None else check_array("affine", affine, (N, 4))
    lines = None if epipolar is None else check_array("epipolar", epipolar, (N, 3))
    return _search_region(sxy, aff, lines, _settings(config))


def _search_region(sxy, aff, lines, settings: Settings) -> tuple[int, int, int, int]:
    """:func:`search_region` of checked arrays (``aff``, ``lines`` None or (N, 4), (N, 3))."""
    ok = _finite_rows(sxy)
    scale = settings.max_scale
    if aff is not None:
        ok &= _finite_rows(aff)
        a = aff[ok]
        if len(a):  # the largest singular value of each start's linear part
            sq = np.sum(a * a, axis=1) / 2.0
            det = a[:, 0] * a[:, 3] - a[:, 1] * a[:, 2]
            smax = np.sqrt(sq + np.sqrt(np.maximum(sq * sq - det * det, 0.0)))
            scale = max(scale, float(smax.max()))
    xy = sxy
    if lines is not None:
        norm = np.hypot(lines[:, 0], lines[:, 1])
        ok &= _finite_rows(lines) & (norm > 0)
        n = lines / np.where(norm > 0, norm, 1.0)[:, None]
        dist = np.sum(n[:, :2] * sxy, axis=1) + n[:, 2]
        xy = sxy - n[:, :2] * dist[:, None]
    xy = xy[ok]
    if len(xy) == 0:
        return (0, 0, 0, 0)
    half = settings.half
    reach = settings.max_shift + scale * half * np.sqrt(2.0) + 2 * half + 4
    lo = np.floor(xy.min(axis=0) - reach).astype(int)
    hi = np.ceil(xy.max(axis=0) + reach).astype(int) + 1
    return (int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]))


def _coefficients(name: str, image, prefiltered: bool, region) -> Prefiltered:
    """The image argument ``name`` of :func:`match` as :class:`Prefiltered` coefficients.

    A :class:`Prefiltered` as it is; with ``prefiltered`` an array of a
    whole image's coefficients; else an image, prefiltered over ``region``
    (a callable giving the region, called only then).
    """
    if isinstance(image, Prefiltered):
        return as_prefiltered(name, image)
    if prefiltered:
        coef = np.ascontiguousarray(check_array(name, image, ("H", "W"), finite=True))
        H, W = coef.shape
        return Prefiltered(coef, (0, 0), (0, 0, W, H), (H, W))
    img = check_array(name, image, ("H", "W"), dtype=None)
    x0, y0, x1, y1 = region()
    H, W = img.shape
    if max(x0, 0) >= min(x1, W) or max(y0, 0) >= min(y1, H):
        x0, y0, x1, y1 = 0, 0, 1, 1  # no point is inside: a corner, where every sample is outside
    out = prefilter_region(img, (x0, y0, x1, y1))
    if not np.isfinite(out.coef).all():  # a NaN pixel spreads over its whole row and column
        raise ShapeError(f"{name}: expected finite grey values, got NaN or infinite pixels "
                         "where the points are")
    return out


def match(template, search, template_xy, search_xy, *, affine=None, epipolar=None,
          template_mask=None, config: LSMConfig = LSMConfig(),
          prefiltered: bool = False, weights=None) -> LSMResult:
    """Match N template points into the search image by least squares.

    Parameters
    ----------
    template, search : ndarray, shape (HT, WT), (H, W), or Prefiltered
        Grey images (any real dtype), prefiltered here over the region the
        points need (:func:`template_region`, :func:`search_region`); or
        :func:`prefilter_region` coefficients made once and reused across
        calls (a patch whose taps leave their ``valid`` region is
        ``OUTSIDE``).
    template_xy : array_like, shape (N, 2)
        Patch centres in the template image (sub-pixel allowed).
    search_xy : array_like, shape (N, 2)
        Approximate positions in the search image.
    affine : array_like, shape (N, 4), optional
        Approximate linear part ``(a1, a2, b1, b2)`` (default identity), e.g.
        from a matched neighbour.
    epipolar : array_like, shape (N, 3), optional
        Lines ``a x + b y + c = 0`` in the search image that the matches must
        lie on (the multiphoto geometric constraint of Gruen & Baltsavias
        1988; :func:`mocaplab.geometry.epipolar_tangents` computes them from a
        rig); normalised here to ``a^2 + b^2 = 1``.  Constrained matches
        report the shift precision along the line only.
    template_mask : ndarray of bool, shape (HT, WT), optional
        Template pixels that may take part in matching (e.g. the person): a
        patch that straddles the silhouette is matched on the person alone
        (weighted least squares with weights 0 outside the mask).
    config : LSMConfig
    prefiltered : bool
        The image arrays are already the whole images' :func:`prefilter`
        output.
    weights : array_like, shape (N, P, P), optional
        Each point's own weights of its template patch's pixels, ``P =
        config.patch``, in [0, 1]: ``weights[i, r, c]`` is that of the pixel
        ``(c - P // 2, r - P // 2)`` from the patch centre, multiplied with
        ``template_mask``'s.  The observation equations are weighted
        (Gruen 1985, the weight matrix ``P`` of ``A^T P A``): a pixel of
        weight 0 takes no part in the normal equations, in ``sigma0`` or in
        the covariance, whose degrees of freedom count the pixels of positive
        weight less the 8 parameters; e.g. 0 on the pixels of another
        surface, so that a patch at an occluding contour is matched on its
        own surface.  A patch left with fewer than ``max(24, 0.3 P^2)`` such
        pixels is ``FLAT``.  Meant for 0/1 weights (or a taper): the
        residuals' correlation model takes the weighted pixels' errors to be
        of one variance.

    Returns
    -------
    LSMResult
        N rows; a row with NaN in its inputs (or a zero line) is not matched
        (reason ``OUTSIDE``).  With ``config.round_trip`` a converged match
        whose match back fails is ``ROUND_TRIP``.

    Raises
    ------
    ShapeError
        An array argument of the wrong shape, or ``weights`` outside [0, 1]
        or not finite.
    ConfigError
        An even or too small ``config.patch``, or an unknown ``config.model``.

    Notes
    -----
    **The round trip** (``config.round_trip``, the default).  The residuals
    of a match show the image noise and their correlation, but not a model
    error that the least squares fit absorbs: a patch across a depth edge or
    bent more than its model allows converges off the truth with small
    residuals.  Such an error is seldom the same both ways, so every
    converged match is matched back: the search patch at the match becomes
    the template, the template point (with the inverse of the linear part
    ``A``) the start, and the template's pixel weights are carried over to
    the pixels that map onto them.  The miss ``m`` of the match back, mapped
    into the search image, ``d = A m`` (its component along the line for a
    constrained match), is one sample of the model error, and the covariance
    becomes ``cov_xy + d d^T``.  This is the left-right consistency check of
    stereo matching (Fua 1993) and the forward-backward error of tracking
    (Kalal, Mikolajczyk & Matas 2010) turned into a variance.  Were the
    errors both ways independent and alike, ``E[d d^T]`` would be twice the
    model error's covariance; where they are shared (both ways follow the
    nearer surface at an edge) ``d`` misses them.  The factor 1 is the
    studio's calibration: on its body's true correspondences the empirical
    over predicted sigma of the second-order matches, all / interior / near
    contours, goes from 3.55 / 1.61 / 3.96 to 1.30 / 0.89 / 1.35 (photo
    textures: 2.04 / 0.79 / 3.58 to 1.23 / 0.87 / 1.34; ``mocaplab bench
    lsm``).  It costs a second match per point.

    Tracking matches a frame many times, a few points at a time: prefilter
    each image once with :func:`prefilter_region` (over the region all its
    points need, or the whole image) and pass the :class:`Prefiltered`
    coefficients to every call.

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
    txy = np.ascontiguousarray(check_array("template_xy", template_xy, ("N", 2)))
    sxy = np.ascontiguousarray(check_array("search_xy", search_xy, ("N", 2)))
    if txy.shape != sxy.shape:
        raise ShapeError(f"template_xy, search_xy: expected equal shapes (N, 2), got "
                         f"{txy.shape} and {sxy.shape}")
    N = len(txy)
    if affine is None:
        aff = np.tile([1.0, 0.0, 0.0, 1.0], (N, 1))
    else:
        aff = np.ascontiguousarray(check_array("affine", affine, (N, 4)))
    settings = _settings(config)
    finite = _finite_rows(txy) & _finite_rows(sxy) & _finite_rows(aff)
    if epipolar is None:
        lines = np.zeros((N, 3))
    else:
        lines = np.ascontiguousarray(check_array("epipolar", epipolar, (N, 3)))
        norm = np.hypot(lines[:, 0], lines[:, 1])
        finite &= _finite_rows(lines) & (norm > 0)
        lines = lines / np.where(norm > 0, norm, 1.0)[:, None]
    # the match back searches the template image around the template points
    T = _coefficients("template", template, prefiltered,
                      lambda: (_search_region(txy[finite], None, None, settings) if config.round_trip
                               else template_region(txy[finite], config=config)))
    S = _coefficients("search", search, prefiltered,
                      lambda: _search_region(sxy[finite], aff[finite],
                                             None if epipolar is None else lines[finite], settings))
    if template_mask is None:
        mask = np.ones((1, 1))
    else:
        mask = check_array("template_mask", template_mask, T.shape)
        (ox, oy), (h, w) = T.origin, T.coef.shape
        mask = np.ascontiguousarray(mask[oy:oy + h, ox:ox + w])
    pw = np.ones((1, 1))
    if weights is not None:
        P = config.patch
        pw = check_array("weights", weights, (N, P, P), finite=True)
        if pw.size and not (pw.min() >= 0.0 and pw.max() <= 1.0):
            raise ShapeError(f"weights: expected pixel weights in [0, 1], got values in "
                             f"[{pw.min():g}, {pw.max():g}]")
        pw = np.ascontiguousarray(pw.reshape(N, P * P))
    out = _empty_result(N)
    if not finite.any():
        return out
    # the kernel works in the pixels of the coefficient arrays
    (tx0, ty0), (sx0, sy0) = T.origin, S.origin
    txy = txy - [tx0, ty0]
    sxy = sxy - [sx0, sy0]
    if epipolar is not None:
        lines = lines.copy()
        lines[:, 2] += lines[:, 0] * sx0 + lines[:, 1] * sy0
    boxes = (T.coef, S.coef, sample_box(T), sample_box(S), mask)
    threads = numba.get_num_threads()
    if finite.all():
        match_batch(*boxes, pw, Batch(txy, sxy, aff, lines), settings, out, threads)
    else:
        idx = np.nonzero(finite)[0]
        part = LSMResult(*(a[idx] for a in out))
        pwi = pw if weights is None else np.ascontiguousarray(pw[idx])
        match_batch(*boxes, pwi, Batch(np.ascontiguousarray(txy[idx]), np.ascontiguousarray(sxy[idx]),
                                  np.ascontiguousarray(aff[idx]), np.ascontiguousarray(lines[idx])),
                    settings, part, threads)
        for full, p in zip(out, part, strict=True):
            full[idx] = p
    if config.round_trip:
        _round_trip(out, T, S, txy, mask, pw, None if epipolar is None else lines, settings, threads)
    if sx0 or sy0:
        out.xy[:] += [sx0, sy0]
        out.params[:, 0] += sx0
        out.params[:, 3] += sy0
    return out


def _round_trip(out: LSMResult, T: Prefiltered, S: Prefiltered, txy, mask, pw, lines,
                settings: Settings, threads: int) -> None:
    """Match the converged points of ``out`` back into the template image and widen their
    covariance by the miss, in place (:func:`match`'s ``config.round_trip``).

    The match back takes the search patch at the match as its template and the template
    point, with the inverse of the match's linear part, as its start.  Its pixels weigh
    what the pixels of the template patch they map to weighed (``mask``, ``pw``).  All
    coordinates are those of the coefficient arrays.  ``lines`` None, or the (N, 3)
    normalised epipolar lines.
    """
    sel = np.nonzero(out.reason == OK)[0]
    if len(sel) == 0:
        return
    p = out.params[sel]
    a1, a2, b1, b2 = p[:, 1], p[:, 2], p[:, 4], p[:, 5]
    det = a1 * b2 - a2 * b1  # away from 0: the kernel bounds the singular values (SCALE)
    inv = np.ascontiguousarray(np.stack([b2 / det, -a2 / det, -b1 / det, a1 / det], 1))
    t = np.ascontiguousarray(txy[sel])
    weights = _back_weights(t, inv, mask, pw if pw.shape[1] == 1 else pw[sel], settings.half)
    back = _empty_result(len(sel))
    match_batch(S.coef, T.coef, sample_box(S), sample_box(T), np.ones((1, 1)), weights,
                Batch(np.ascontiguousarray(out.xy[sel]), t, inv, np.zeros((len(sel), 3))),
                settings, back, threads)
    ok = back.reason == OK
    miss = t - back.xy  # in the template image, mapped into the search image by the linear part
    d = np.stack([a1 * miss[:, 0] + a2 * miss[:, 1], b1 * miss[:, 0] + b2 * miss[:, 1]], 1)
    if lines is not None:  # a constrained match: the component along its line
        u = np.stack([-lines[sel, 1], lines[sel, 0]], 1)
        d = u * np.sum(d * u, axis=1, keepdims=True)
    cov = out.cov_xy[sel] + d[:, :, None] * d[:, None, :]
    keep = sel[ok]
    out.cov_xy[keep] = cov[ok]
    out.std_xy[keep] = np.sqrt(np.stack([cov[ok, 0, 0], cov[ok, 1, 1]], 1))
    out.reason[sel[~ok]] = ROUND_TRIP


def _back_weights(t, inv, mask, pw, half: int) -> np.ndarray:
    """Pixel weights (N, n) of the matches back, or (1, 1) for none: at each pixel of a search
    patch, the template weight of the pixel it maps to through ``inv`` (the mask's there, times
    the nearest pixel's of the point's own patch weights ``pw`` (N, n); (1, 1) masks and
    weights are none)."""
    if mask.shape[0] == 1 and pw.shape[1] == 1:
        return np.ones((1, 1))
    P = 2 * half + 1
    yy, xx = np.mgrid[-half:half + 1, -half:half + 1]
    u, v = xx.ravel().astype(float), yy.ravel().astype(float)
    ox = inv[:, 0:1] * u + inv[:, 1:2] * v  # (N, n) template offsets
    oy = inv[:, 2:3] * u + inv[:, 3:4] * v
    w = np.ones(ox.shape)
    if mask.shape[0] > 1:
        c = np.floor(t[:, 0:1] + ox + 0.5).astype(np.intp)
        r = np.floor(t[:, 1:2] + oy + 0.5).astype(np.intp)
        H, W = mask.shape
        inside = (c >= 0) & (c < W) & (r >= 0) & (r < H)
        w = np.where(inside, mask[np.clip(r, 0, H - 1), np.clip(c, 0, W - 1)], 0.0)
    if pw.shape[1] > 1:
        c = np.clip(np.floor(ox + 0.5).astype(np.intp) + half, 0, P - 1)
        r = np.clip(np.floor(oy + 0.5).astype(np.intp) + half, 0, P - 1)
        w = w * np.take_along_axis(pw, r * P + c, axis=1)
    return np.ascontiguousarray(w, dtype=np.float64)
