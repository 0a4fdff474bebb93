"""Metrics against ground truth, shared by the benchmarks and the notebooks.

Every figure that compares a result with the studio's truth is computed
here once, so that ``mocaplab bench`` and the notebooks' known-versus-
recovered cells cannot disagree about how it is scored:

- the calibration of section 2.1 (image acquisition system): a camera's
  interior orientation and distortion against the true camera
  (:func:`camera_error`, :func:`distortion_difference_rms`), check
  positions after a similarity transform (:func:`aligned_rms`,
  :func:`bar_aligned_rms`), bar lengths (:func:`length_rms`,
  :func:`wand_score`);
- the matching and surface measurement of section 2.2: precision against
  the reported sigmas (:func:`empirical_over_predicted`), coverage of the
  body by measured points (:func:`coverage`, :func:`on_mask`), distances to
  the true mesh (:func:`point_mesh_distance`, :func:`distance_summary`) and
  the split into points near a contour and interior points
  (:func:`near_contour`);
- the body model of section 3: distances between its surfaces and the
  studio's mesh (:func:`point_mesh_distance`, :func:`distance_summary`).

Convention: world coordinates in metres, image points (x, y) with the
centre of pixel ``[0, 0]`` at (0.0, 0.0); a point counts at its nearest
pixel ``(rint(y), rint(x))``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from .errors import check_array

if TYPE_CHECKING:
    from .camera import Camera

__all__ = [
    "CameraError",
    "DistanceSummary",
    "NormalErrors",
    "aligned_rms",
    "bar_aligned_rms",
    "camera_error",
    "coverage",
    "distance_summary",
    "distortion_difference_rms",
    "empirical_over_predicted",
    "length_rms",
    "near_contour",
    "normal_errors",
    "on_mask",
    "point_mesh_distance",
    "point_triangle_distance",
    "similarity_transform",
    "wand_score",
]


def similarity_transform(src, dst, *, with_scale: bool = True):
    """Least squares similarity ``dst ~ s R src + t`` (Umeyama 1991).

    Parameters
    ----------
    src, dst : array_like, shape (N, 3)
    with_scale : bool
        False: a rigid motion, ``s = 1`` (Kabsch's rotation).

    Returns
    -------
    s : float
    R : ndarray, shape (3, 3)
    t : ndarray, shape (3,)
    """
    a = check_array("src", src, ("N", 3), finite=True)
    b = check_array("dst", dst, (len(a), 3), finite=True)
    ma, mb = a.mean(0), b.mean(0)
    A, B = a - ma, b - mb
    U, S, Vt = np.linalg.svd(B.T @ A / len(a))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt)) or 1.0
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (A**2).sum(1).mean()) if with_scale else 1.0
    return s, R, mb - s * R @ ma


def point_triangle_distance(p, tri):
    """Distances from points to triangles (Ericson, *Real-Time Collision Detection*, 5.1.5).

    Parameters
    ----------
    p : ndarray, shape (..., 3)
    tri : ndarray, shape (..., 3, 3)
        Triangle corners; broadcast against ``p``.

    Returns
    -------
    d : ndarray, shape (...)
    """
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.sum(ab * ap, -1)
    d2 = np.sum(ac * ap, -1)
    bp = p - b
    d3 = np.sum(ab * bp, -1)
    d4 = np.sum(ac * bp, -1)
    cp = p - c
    d5 = np.sum(ab * cp, -1)
    d6 = np.sum(ac * cp, -1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(invalid="ignore", divide="ignore"):
        den = va + vb + vc
        v = np.where(den != 0, vb / den, 0.0)
        w = np.where(den != 0, vc / den, 0.0)
        q = a + ab * v[..., None] + ac * w[..., None]  # interior
        # edges and vertices
        t_ab = np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0)
        t_ac = np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0)
        t_bc = np.where((d4 - d3) + (d5 - d6) != 0, (d4 - d3) / ((d4 - d3) + (d5 - d6)), 0.0)
    cases = [
        ((d1 <= 0) & (d2 <= 0), a),
        ((d3 >= 0) & (d4 <= d3), b),
        ((d6 >= 0) & (d5 <= d6), c),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ab * t_ab[..., None]),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ac * t_ac[..., None]),
        ((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), b + (c - b) * t_bc[..., None]),
    ]
    done = np.zeros(q.shape[:-1], bool)
    out = q.copy()
    for cond, val in cases:
        sel = cond & ~done
        out = np.where(sel[..., None], np.broadcast_to(val, out.shape), out)
        done |= sel
    return np.linalg.norm(np.broadcast_to(p, out.shape) - out, axis=-1)


def point_mesh_distance(points, vertices, faces, *, k: int = 12) -> np.ndarray:
    """Distance (N,) of points (N, 3) to a triangle mesh.

    The exact point-to-triangle distance over the ``k`` triangles whose
    centroids are nearest: exact for points near a mesh whose triangles are
    small against the distance to the next sheet of surface; farther points
    get an upper bound.  Points with a NaN coordinate get NaN.
    """
    return _nearest_triangles(points, vertices, faces, k)[0]


def _nearest_triangles(points, vertices, faces, k: int):
    """Distances (N,) to a mesh and the index (N,) of the nearest triangle (-1 for NaN points)."""
    P = check_array("points", points, ("N", 3))
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    out = np.full(len(P), np.nan)
    nearest = np.full(len(P), -1)
    ok = np.isfinite(P).all(axis=1)
    _, idx = cKDTree(tri.mean(axis=1)).query(P[ok], k=min(k, len(tri)))
    idx = idx.reshape(int(ok.sum()), -1)
    d = point_triangle_distance(P[ok][:, None, :], tri[idx])
    best = d.argmin(axis=1)
    out[ok] = d[np.arange(len(d)), best]
    nearest[ok] = idx[np.arange(len(d)), best]
    return out, nearest


class NormalErrors(NamedTuple):
    """Errors of measured points across a true surface, with their predicted sizes.

    distance : ndarray, shape (N,)
        Distance of each point to the true mesh (its error across the surface).
    sigma : ndarray, shape (N,)
        The point's predicted standard deviation along the normal of its
        nearest true triangle, ``sqrt(n^T C n)``.
    """

    distance: np.ndarray
    sigma: np.ndarray


def normal_errors(points, cov, vertices, faces, *, k: int = 12) -> NormalErrors:
    """Each point's distance to a true mesh beside its predicted precision across the surface.

    A point measured with error ``e ~ N(0, C)`` near a surface of normal
    ``n`` lies at the distance ``|n . e|`` from it, whose expected square is
    ``n^T C n``; so ``RMS(distance) / RMS(sigma)`` is about 1 when the
    covariances are honest (errors along the surface do not count: the true
    correspondence of a surface point is not known, only the surface).

    Parameters
    ----------
    points : array_like, shape (N, 3)
    cov : array_like, shape (N, 3, 3)
        The points' covariances (e.g. ``Cloud.cov``).
    vertices, faces
        The true mesh.

    Returns
    -------
    NormalErrors
    """
    P = check_array("points", points, ("N", 3))
    C = check_array("cov", cov, (len(P), 3, 3))
    d, nearest = _nearest_triangles(P, vertices, faces, k)
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)[np.maximum(nearest, 0)]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    sigma = np.sqrt(np.einsum("ni,nij,nj->n", n, C, n))
    return NormalErrors(d, np.where(nearest >= 0, sigma, np.nan))


# -- 3-D points against true points --------------------------------------------------------
def aligned_rms(points, truth) -> float:
    """RMS 3-D distance of points to their true positions after a similarity transform.

    The points are moved by the least squares similarity
    (:func:`similarity_transform`) onto the truth first, so that a result in
    another datum (a calibrated rig's own frame and scale) is scored by its
    shape alone.

    Parameters
    ----------
    points, truth : array_like, shape (N, 3)
        Rows with a NaN in either are left out.

    Returns
    -------
    float
        ``sqrt(mean(|s R p + t - q|^2))`` over the rows, in the truth's units.

    Examples
    --------
    >>> q = np.array([[0., 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> round(aligned_rms(2 * q + 5, q), 12)
    0.0
    """
    a = check_array("points", points, ("N", 3))
    b = check_array("truth", truth, (len(a), 3))
    ok = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
    if not ok.all():
        a, b = a[ok], b[ok]
    s, R, t = similarity_transform(a, b)
    d = s * a @ R.T + t - b
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


def bar_aligned_rms(bars, truth) -> float:
    """:func:`aligned_rms` of the two targets of reference-bar positions, either labelling.

    Which target of a bar is "0" is a free choice of the target matcher, so
    each bar's labelling is chosen too: first a similarity of the bar centres
    (which do not depend on it), then the nearer labelling of each bar, then
    :func:`aligned_rms` of all targets.

    Parameters
    ----------
    bars, truth : array_like, shape (P, 2, 3)
        Both targets of P bar positions; a position with a NaN in either is
        left out.

    Returns
    -------
    float
        RMS 3-D distance of the targets after the similarity, in the truth's units.
    """
    X = check_array("bars", bars, ("P", 2, 3))
    Y = check_array("truth", truth, (len(X), 2, 3))
    ok = np.isfinite(X).all(axis=(1, 2)) & np.isfinite(Y).all(axis=(1, 2))
    a, b = X[ok], Y[ok]
    s, R, t = similarity_transform(a.mean(1), b.mean(1))
    moved = s * a @ R.T + t
    keep = np.linalg.norm(moved - b, axis=2).sum(1)
    swap = np.linalg.norm(moved[:, ::-1] - b, axis=2).sum(1)
    a = np.where((swap < keep)[:, None, None], a[:, ::-1], a)
    return aligned_rms(a.reshape(-1, 3), b.reshape(-1, 3))


def length_rms(lengths, nominal: float) -> float:
    """RMS difference of measured lengths from their nominal value (NaN lengths left out).

    Parameters
    ----------
    lengths : array_like, shape (N,)
    nominal : float

    Returns
    -------
    float
        ``sqrt(mean((L - nominal)^2))`` over the finite lengths, same units.

    Examples
    --------
    >>> round(length_rms([0.9, 1.1, np.nan], 1.0), 12)
    0.1
    """
    L = check_array("lengths", lengths, ("N",))
    L = L[np.isfinite(L)]
    return float(np.sqrt(np.mean((L - nominal) ** 2)))


def wand_score(lengths) -> float:
    """Spread of measured bar lengths: sample standard deviation over mean, percent.

    Parameters
    ----------
    lengths : array_like, shape (N,)
        NaN lengths are left out; at least two must remain.

    Returns
    -------
    float
        ``100 std(L, ddof=1) / mean(L)``.

    Examples
    --------
    >>> round(wand_score([0.99, 1.01]), 6)
    1.414214
    """
    L = check_array("lengths", lengths, ("N",))
    L = L[np.isfinite(L)]
    return float(100 * np.std(L, ddof=1) / np.mean(L))


# -- cameras against true cameras -------------------------------------------------------------
class CameraError(NamedTuple):
    """A camera's interior orientation minus the true camera's (:func:`camera_error`).

    focal_px : float
        ``fx - fx_true``, pixels.
    focal_pct : float
        ``|fx - fx_true| / fx_true``, percent.
    principal_point_px : ndarray, shape (2,)
        ``(cx, cy) - (cx, cy)_true``, pixels.
    distortion : ndarray, shape (5,)
        ``(k1, k2, p1, p2, k3) - true``.
    distortion_rms_px : float
        :func:`distortion_difference_rms` of the two cameras.
    """

    focal_px: float
    focal_pct: float
    principal_point_px: np.ndarray
    distortion: np.ndarray
    distortion_rms_px: float


def distortion_difference_rms(camera: Camera, truth: Camera, *, grid: tuple[int, int] = (24, 18)
                              ) -> float:
    """RMS over an image grid of the difference of two lenses' distortion displacements.

    The displacement of a pixel is its position minus its position in the
    ideal (distortion-free) camera with the same K; the figure compares what
    two distortion models do to the image, not their coefficients, which
    trade off against each other and against the principal point.

    Parameters
    ----------
    camera, truth : Camera
        The grid spans ``truth``'s image.
    grid : (int, int)
        Grid points across and down the image.

    Returns
    -------
    float
        Pixels.
    """
    x, y = np.meshgrid(np.linspace(0, truth.width - 1, grid[0]),
                       np.linspace(0, truth.height - 1, grid[1]))
    px = np.stack([x.ravel(), y.ravel()], 1)
    d = (px - camera.undistort_pixels(px)) - (px - truth.undistort_pixels(px))
    return float(np.sqrt(np.mean(np.sum(d**2, 1))))


def camera_error(camera: Camera, truth: Camera) -> CameraError:
    """Interior orientation and distortion of a calibrated camera against the true camera.

    Parameters
    ----------
    camera, truth : Camera

    Returns
    -------
    CameraError
    """
    ef = camera.fx - truth.fx
    return CameraError(
        focal_px=ef,
        focal_pct=abs(ef) / truth.fx * 100,
        principal_point_px=np.array([camera.cx - truth.cx, camera.cy - truth.cy]),
        distortion=np.asarray(camera.dist, dtype=np.float64) - np.asarray(truth.dist, np.float64),
        distortion_rms_px=distortion_difference_rms(camera, truth),
    )


# -- precision ----------------------------------------------------------------------------------
def empirical_over_predicted(errors, sigmas) -> float:
    """RMS of true errors over RMS of the standard deviations reported for them.

    Near 1 when a method's precision is honest; above 1 when it claims too
    much.

    Parameters
    ----------
    errors : array_like, shape (...)
        Estimate minus truth, e.g. (N, 2) image positions.
    sigmas : array_like, same shape as ``errors``
        The reported standard deviations of those estimates.

    Returns
    -------
    float

    Examples
    --------
    >>> empirical_over_predicted([[0.2, -0.2]], [[0.1, 0.1]])
    2.0
    """
    e = check_array("errors", errors, (...,))
    s = check_array("sigmas", sigmas, e.shape)
    return float(np.sqrt(np.mean(e**2)) / np.sqrt(np.mean(s**2)))


# -- image points against true masks --------------------------------------------------------------
def _nearest_pixels(xy, shape):
    """Nearest pixel (col, row) of each finite point inside an image, and which points those are."""
    inside = np.isfinite(xy).all(axis=1)
    p = np.rint(xy[inside]).astype(int)
    ok = (p[:, 0] >= 0) & (p[:, 0] < shape[1]) & (p[:, 1] >= 0) & (p[:, 1] < shape[0])
    inside[inside] = ok
    return inside, p[ok]


def on_mask(mask, xy) -> np.ndarray:
    """Which points fall on a true pixel of a mask (at their nearest pixel).

    Parameters
    ----------
    mask : array_like of bool, shape (H, W)
    xy : array_like, shape (N, 2)
        Image points; NaN points and points outside the image are not on it.

    Returns
    -------
    ndarray of bool, shape (N,)

    Examples
    --------
    >>> m = np.zeros((2, 3), bool); m[1, 2] = True
    >>> on_mask(m, [[2.2, 0.9], [0.0, 0.0], [np.nan, 1.0], [5.0, 1.0]]).tolist()
    [True, False, False, False]
    """
    m = check_array("mask", mask, ("H", "W"), dtype=bool)
    p = check_array("xy", xy, ("N", 2))
    inside, pix = _nearest_pixels(p, m.shape)
    out = np.zeros(len(p), bool)
    out[inside] = m[pix[:, 1], pix[:, 0]]
    return out


def coverage(mask, xy) -> float:
    """Fraction of a mask's pixels with at least one point at them.

    Parameters
    ----------
    mask : array_like of bool, shape (H, W)
        The pixels that should be measured (e.g. body pixels seen by every camera).
    xy : array_like, shape (N, 2)
        Measured points in the mask's image; NaN points and points outside
        the image count nowhere.

    Returns
    -------
    float
        In [0, 1]; 0 for an empty mask.

    Examples
    --------
    >>> m = np.ones((2, 2), bool)
    >>> coverage(m, [[0.1, 0.2], [0.0, 0.0], [1.4, 0.6]])
    0.5
    """
    m = check_array("mask", mask, ("H", "W"), dtype=bool)
    p = check_array("xy", xy, ("N", 2))
    _, pix = _nearest_pixels(p, m.shape)
    hit = np.zeros(m.shape, bool)
    hit[pix[:, 1], pix[:, 0]] = True
    return float((hit & m).sum() / max(m.sum(), 1))


def near_contour(contour_distance, xy, radius: float) -> np.ndarray:
    """Which points lie within ``radius`` pixels of a contour (silhouette or occluding edge).

    Matching patches that reach across a contour see two surfaces; this
    splits a result into points near contours and interior points
    (``~near_contour(...)``).

    Parameters
    ----------
    contour_distance : array_like, shape (H, W)
        Distance in pixels of every pixel to the nearest contour (e.g.
        ``StudioTruth.contour_distance``).
    xy : array_like, shape (N, 2)
        Finite image points; points outside the image take the nearest
        border pixel.
    radius : float
        Pixels; a point at its nearest pixel's distance ``<= radius`` is near.

    Returns
    -------
    ndarray of bool, shape (N,)

    Examples
    --------
    >>> dist = np.array([[0.0, 1.0, 2.0, 3.0]])
    >>> near_contour(dist, [[0.4, 0.0], [2.6, 0.0], [9.0, 0.0]], 1.0).tolist()
    [True, False, False]
    """
    dist = check_array("contour_distance", contour_distance, ("H", "W"))
    p = check_array("xy", xy, ("N", 2), finite=True)
    H, W = dist.shape
    pix = np.clip(np.rint(p).astype(int), 0, [W - 1, H - 1])
    return (dist <= radius)[pix[:, 1], pix[:, 0]]


# -- distances to a true surface -----------------------------------------------------------------
class DistanceSummary(NamedTuple):
    """Summary statistics of point-to-surface distances (:func:`distance_summary`).

    All in the distances' units (metres for the studio) except ``count`` and
    ``outlier_fraction``; NaN when no distance was given.

    count : int
        Finite distances summarised.
    mean, rms, median, p90, p99, max : float
    outlier_fraction : float
        Share of the distances above the ``outlier`` threshold.
    """

    count: int
    mean: float
    rms: float
    median: float
    p90: float
    p99: float
    max: float
    outlier_fraction: float


def distance_summary(distances, *, outlier: float = 0.01) -> DistanceSummary:
    """Mean, RMS, median, percentiles and outlier share of distances to a true surface.

    Parameters
    ----------
    distances : array_like, shape (N,)
        E.g. :func:`point_mesh_distance` of a measured cloud; NaN entries
        (unmeasured points) are left out.
    outlier : float
        A distance above this is an outlier (default 1 cm in metres).

    Returns
    -------
    DistanceSummary

    Examples
    --------
    >>> s = distance_summary([0.003, 0.004, 0.02, np.nan])
    >>> s.count, round(s.median, 6), round(s.outlier_fraction, 4)
    (3, 0.004, 0.3333)
    """
    d = check_array("distances", distances, ("N",))
    d = d[np.isfinite(d)]
    if not len(d):
        nan = float("nan")
        return DistanceSummary(0, nan, nan, nan, nan, nan, nan, nan)
    return DistanceSummary(
        count=len(d),
        mean=float(np.mean(d)),
        rms=float(np.sqrt(np.mean(d**2))),
        median=float(np.median(d)),
        p90=float(np.percentile(d, 90)),
        p99=float(np.percentile(d, 99)),
        max=float(np.max(d)),
        outlier_fraction=float(np.mean(d > outlier)),
    )
