"""Multi-view geometry: forward intersection with precision, epipolar geometry.

Section 2.2 of the paper turns matched points into 3-D points "by forward
intersection using the orientation and calibration data of the cameras";
:func:`intersect` does that for any number of rays per point and propagates
the image precision into a 3-D covariance.

Conventions
-----------
A camera maps a world point by ``x_cam = R @ X_world + t`` (world2cam).
Multi-camera image points are arrays of shape (C, N, 2) with NaN where a
point is not seen; the C cameras are any sequence of
:class:`~mocaplab.camera.Camera` (a :class:`~mocaplab.camera.Rig` is one).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .camera import Camera
from .errors import ConfigError, ShapeError, check_array
from .rotations import skew

__all__ = [
    "Intersection",
    "epipolar_tangents",
    "fundamental_from_cameras",
    "intersect",
]


@dataclass(frozen=True)
class Intersection:
    """Result of :func:`intersect` for N points seen by C cameras.

    Attributes
    ----------
    xyz : ndarray, shape (N, 3)
        Points in world coordinates (metres); NaN where fewer than
        ``min_views`` rays were given.
    residuals : ndarray, shape (C, N, 2)
        Observed minus projected image coordinates in pixels (NaN where unseen).
    cov : ndarray, shape (N, 3, 3)
        Covariance of each point: ``(J^T W J)^-1`` with the image covariances
        (``W`` their inverses) when they were given, else ``sigma^2 (J^T J)^-1``.
    sigma0 : ndarray, shape (N,)
        A-posteriori standard deviation of unit weight, ``sqrt(v^T W v / (2n - 3))``:
        dimensionless with image covariances (about 1 when they explain the
        residuals, a test statistic), else in pixels (``W = I``).
    n_views : ndarray of int, shape (N,)
    success : ndarray of bool, shape (N,)
    """

    xyz: np.ndarray
    residuals: np.ndarray
    cov: np.ndarray
    sigma0: np.ndarray
    n_views: np.ndarray
    success: np.ndarray

    @property
    def std(self) -> np.ndarray:
        """Standard deviations of the coordinates, shape (N, 3)."""
        return np.sqrt(np.diagonal(self.cov, axis1=-2, axis2=-1))

    @property
    def residual_norm(self) -> np.ndarray:
        """Length of each image residual in pixels, shape (C, N)."""
        return np.linalg.norm(self.residuals, axis=-1)


def _linear_intersection(centres, dirs, seen):
    """Least squares point closest to the rays; centres (C,3), dirs (C,N,3) unit."""
    w = seen[..., None, None].astype(np.float64)
    P = np.eye(3) - dirs[..., :, None] * dirs[..., None, :]  # (C,N,3,3)
    P = np.where(w > 0, P, 0.0)
    A = P.sum(axis=0)
    b = np.einsum("cnij,cj->ni", P, centres)
    ok = np.abs(np.linalg.det(A)) > 1e-18
    A[~ok] = np.eye(3)
    return np.linalg.solve(A, b[..., None])[..., 0], ok


def intersect(cameras: Sequence[Camera], xy, *, cov=None, sigma_px: float | None = None,
              min_views: int = 2, iterations: int = 8) -> Intersection:
    """Forward intersection of 2..C rays per point, with its precision.

    A linear start (the point nearest to all undistorted rays) is refined by
    Gauss-Newton on the reprojection error in pixels, all points at once.

    Parameters
    ----------
    cameras : sequence of Camera, length C
        A :class:`~mocaplab.camera.Rig` or any sequence of cameras.
    xy : array_like, shape (C, N, 2)
        Image coordinates in pixels; NaN where a camera does not see a point.
    cov : array_like, shape (C, N, 2, 2), optional
        Covariance of every image point (pixels squared), e.g. the matcher's
        ``LSMResult.cov_xy``.  The intersection is then weighted least squares
        with their inverses, and the point covariance is their propagation,
        ``(J^T W J)^-1``: a-priori, so two rays that meet exactly (a false
        match slides along its epipolar line and meets the other ray) still
        report the precision of their image points, never zero.
    sigma_px : float, optional
        Without ``cov``: an a-priori standard deviation of every image
        coordinate, giving ``sigma_px^2 (J^T J)^-1``.  Without either, each
        point's own a-posteriori ``sigma0`` scales ``(J^T J)^-1`` (noisy with
        few rays, and zero for two rays that meet).
    min_views : int
        Points seen by fewer cameras are returned as NaN with success False.
    iterations : int
        Gauss-Newton iterations (quadratic convergence: 3 are usually enough).

    Returns
    -------
    Intersection

    Notes
    -----
    The paper (section 2.2) turns matched triplets into 3-D points "by forward
    intersection using the orientation and calibration data of the cameras";
    the covariance is the usual ``sigma0^2 (A^T A)^-1`` of the linearised
    observation equations (e.g. Luhmann et al., Close-Range Photogrammetry,
    section 4.4).  With image covariances the observations are whitened
    (``L^T v`` and ``L^T J`` with ``W = L L^T``), which turns weighted least
    squares into the ordinary kind; the a-priori covariance of the unknowns is
    then ``(J^T W J)^-1`` (the variance-covariance propagation of the
    Gauss-Markov model, e.g. Koch, Parameter Estimation and Hypothesis Testing
    in Linear Models, section 3.3).
    """
    rig = tuple(cameras)
    C = len(rig)
    xy = check_array("xy", xy, (C, "N", 2), finite=False)
    if min_views < 2:
        raise ConfigError(f"min_views: expected >= 2, got {min_views}")
    N = xy.shape[1]
    seen = np.all(np.isfinite(xy), axis=-1)  # (C, N)
    whiten = None if cov is None else _whitening(check_array("cov", cov, (C, N, 2, 2)), seen)
    n_views = seen.sum(axis=0)
    centres = np.stack([cam.centre for cam in rig])
    dirs = np.zeros((C, N, 3))
    for c, cam in enumerate(rig):
        if not np.any(seen[c]):
            continue
        xn = cam.pixel_to_normalized(xy[c, seen[c]])
        d_cam = np.concatenate([xn, np.ones((len(xn), 1))], axis=1)
        d = d_cam @ cam.R  # R^T d_cam, to world
        dirs[c, seen[c]] = d / np.linalg.norm(d, axis=1, keepdims=True)
    X, ok_lin = _linear_intersection(centres, dirs, seen)
    usable = (n_views >= min_views) & ok_lin
    with np.errstate(invalid="ignore", divide="ignore"):
        return _refine(rig, xy, X, seen, usable, n_views, sigma_px, iterations, whiten)


def _whitening(cov: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """``L^T`` (C, N, 2, 2) with ``L L^T = cov^-1`` for the seen observations (identity elsewhere)."""
    good = seen & np.all(np.isfinite(cov), axis=(-2, -1))
    if np.any(seen & ~good):
        raise ShapeError("cov: expected finite covariances for every seen image point")
    C = np.where(good[..., None, None], cov, np.eye(2))
    a, b, d = C[..., 0, 0], 0.5 * (C[..., 0, 1] + C[..., 1, 0]), C[..., 1, 1]
    det = a * d - b * b
    if np.any(good & ~((a > 0) & (det > 0))):
        raise ShapeError("cov: expected positive definite 2x2 covariances for the seen image points")
    # the inverse [[d, -b], [-b, a]] / det, then its Cholesky factor L (lower), returned as L^T
    i11, i12, i22 = d / det, -b / det, a / det
    l11 = np.sqrt(i11)
    l21 = i12 / l11
    l22 = np.sqrt(i22 - l21 * l21)
    Lt = np.zeros(C.shape)
    Lt[..., 0, 0], Lt[..., 0, 1], Lt[..., 1, 1] = l11, l21, l22
    return Lt


def _refine(rig: tuple[Camera, ...], xy, X, seen, usable, n_views, sigma_px, iterations,
            whiten=None) -> Intersection:
    """Gauss-Newton on the (whitened) reprojection error, then residuals and covariance."""
    N = xy.shape[1]
    X = np.where(usable[:, None], X, 0.0)

    obs = np.where(seen[..., None], xy, 0.0)
    w = seen.astype(np.float64)[..., None]  # (C,N,1)
    for _ in range(iterations):
        r, J = _reprojection(rig, X)  # r (C,N,2) projected; J (C,N,2,3)
        v = np.where(seen[..., None], obs - r, 0.0)
        if whiten is not None:
            v, J = np.einsum("cnkl,cnl->cnk", whiten, v), whiten @ J
        Jw = J * w[..., None]
        JtJ = np.einsum("cnki,cnkj->nij", Jw, J)
        Jtv = np.einsum("cnki,cnk->ni", Jw, v)
        good = usable & (np.abs(np.linalg.det(JtJ)) > 1e-30)
        JtJ[~good] = np.eye(3)
        Jtv[~good] = 0.0
        dX = np.linalg.solve(JtJ, Jtv[..., None])[..., 0]
        X = X + dX
        if np.max(np.abs(dX[good]), initial=0.0) < 1e-12:
            break
    proj, J = _reprojection(rig, X)
    residuals = np.where(seen[..., None], xy - proj, np.nan)
    if whiten is None:
        vtv = np.nansum(residuals**2, axis=(0, 2))
    else:
        J = whiten @ J
        vtv = np.nansum(np.einsum("cnkl,cnl->cnk", whiten, residuals) ** 2, axis=(0, 2))
    dof = 2 * n_views - 3
    sigma0 = np.where(dof > 0, np.sqrt(vtv / np.maximum(dof, 1)), np.nan)
    Jw = J * w[..., None]
    JtJ = np.einsum("cnki,cnkj->nij", Jw, J)
    good = usable & (np.abs(np.linalg.det(JtJ)) > 1e-30)
    JtJ[~good] = np.eye(3)
    Q = np.linalg.inv(JtJ)
    if whiten is not None:
        s2 = np.ones(N)  # the image covariances are a-priori: their propagation as it is
    else:
        s2 = sigma0**2 if sigma_px is None else np.full(N, float(sigma_px) ** 2)
    cov = Q * s2[:, None, None]
    success = good & np.all(np.isfinite(X), axis=1)
    X[~success] = np.nan
    cov[~success] = np.nan
    residuals[:, ~success] = np.nan
    sigma0 = np.where(success, sigma0, np.nan)
    return Intersection(X, residuals, cov, sigma0, n_views, success)


def _reprojection(rig: tuple[Camera, ...], X):
    """Projections (C,N,2) of world points X (N,3) and their Jacobians (C,N,2,3)."""
    out = []
    jac = []
    for cam in rig:
        p, J = cam.project_with_jacobian(X)
        out.append(p)
        jac.append(J)
    return np.stack(out), np.stack(jac)


def epipolar_tangents(cam_src, cam_dst, xy_src, xy_dst):
    """Local epipolar lines in ``cam_dst`` of pixels of ``cam_src``, near approximate matches.

    With lens distortion an epipolar line is a curve; this returns its
    tangent at the point of the curve nearest to each approximation, as
    normalised lines ``(a, b, c)`` with ``a x + b y + c = 0`` and
    ``a^2 + b^2 = 1`` in ``cam_dst`` pixels.

    Parameters
    ----------
    cam_src, cam_dst : Camera
    xy_src, xy_dst : array_like, shape (N, 2)
        Pixels in the source camera and approximate matches in the other.

    Returns
    -------
    lines : ndarray, shape (N, 3)
    """
    a = check_array("xy_src", xy_src, ("N", 2))
    b = check_array("xy_dst", xy_dst, (len(a), 2))
    X = intersect((cam_src, cam_dst), np.stack([a, b])).xyz
    o = cam_src.centre
    xn = cam_src.pixel_to_normalized(a)
    d = np.concatenate([xn, np.ones((len(a), 1))], 1) @ cam_src.R
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    depth = np.einsum("ij,ij->i", X - o, d)
    h = 1e-3 * depth
    p0 = cam_dst.project(o + (depth - h)[:, None] * d)
    p1 = cam_dst.project(o + (depth + h)[:, None] * d)
    pm = cam_dst.project(o + depth[:, None] * d)
    t = p1 - p0
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    n = np.stack([-t[:, 1], t[:, 0]], 1)
    return np.concatenate([n, -np.einsum("ij,ij->i", n, pm)[:, None]], 1)


def fundamental_from_cameras(cam_a, cam_b):
    """Fundamental matrix F with ``x_b^T F x_a = 0`` for undistorted pixel coordinates.

    Lens distortion bends epipolar lines; apply :meth:`Camera.undistort_pixels`
    to both points first (or accept the curvature for mild lenses).
    """
    R_ab = cam_b.R @ cam_a.R.T
    t_ab = cam_b.t - R_ab @ cam_a.t
    E = skew(t_ab) @ R_ab
    return np.linalg.inv(cam_b.K).T @ E @ np.linalg.inv(cam_a.K)


