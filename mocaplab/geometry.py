"""Rotations, forward intersection with precision, epipolar geometry.

Conventions
-----------
Rotations are named ``target_from_source``: :func:`matrix_from_rotvec` turns
a rotation vector (axis times angle, radians) into a matrix.  A camera maps a
world point by ``x_cam = R @ X_world + t`` (world2cam).  Multi-camera image
points are arrays of shape (C, N, 2) with NaN where a point is not seen.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .errors import ShapeError

if TYPE_CHECKING:
    from .camera import Rig

__all__ = [
    "Intersection",
    "epipolar_tangents",
    "fundamental_from_cameras",
    "intersect",
    "matrix_from_rotvec",
    "point_mesh_distance",
    "point_triangle_distance",
    "rotvec_from_matrix",
    "similarity_transform",
    "skew",
]


def skew(v):
    """Cross-product matrices: ``skew(v) @ w == cross(v, w)``; v (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=np.float64)
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def matrix_from_rotvec(rotvec):
    """Rotation matrices from rotation vectors (Rodrigues' formula).

    Parameters
    ----------
    rotvec : array_like, shape (..., 3)
        Axis times angle in radians.

    Returns
    -------
    R : ndarray, shape (..., 3, 3)

    Examples
    --------
    >>> R = matrix_from_rotvec([0.0, 0.0, np.pi / 2])
    >>> np.round(R @ [1.0, 0.0, 0.0], 12) + 0.0
    array([0., 1., 0.])
    """
    rv = np.asarray(rotvec, dtype=np.float64)
    if rv.shape[-1:] != (3,):
        raise ShapeError(f"rotvec: expected shape (..., 3), got {rv.shape}")
    theta = np.linalg.norm(rv, axis=-1)[..., None, None]
    K = skew(rv)
    small = theta < 1e-8
    t = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(t) / t)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(t)) / t**2)
    return np.eye(3) + a * K + b * (K @ K)


def rotvec_from_matrix(R):
    """Rotation vectors from rotation matrices; the inverse of :func:`matrix_from_rotvec`.

    Parameters
    ----------
    R : array_like, shape (..., 3, 3)

    Returns
    -------
    rotvec : ndarray, shape (..., 3), angle in [0, pi].
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ShapeError(f"R: expected shape (..., 3, 3), got {R.shape}")
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    vee = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        -1,
    )
    sin = np.linalg.norm(vee, axis=-1) / 2.0
    theta = np.arctan2(sin, cos)  # precise at every angle, unlike arccos near 0 and pi
    general = sin > 1e-4
    scale = np.where(general, theta / np.where(general, 2.0 * sin, 1.0), 0.5 + theta**2 / 12.0)
    out = vee * scale[..., None]
    # Near pi the antisymmetric part vanishes: take the axis from R + I.
    near_pi = (~general) & (cos < 0.0)
    if np.any(near_pi):
        Rp = R[near_pi]
        B = ((Rp + np.swapaxes(Rp, -1, -2)) / 2.0 + np.eye(3)) / 2.0
        col = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        axis = B[np.arange(len(Rp)), :, col]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        sign = np.sign(np.sum(axis * vee[near_pi], axis=-1))
        axis *= np.where(sign == 0, 1.0, sign)[..., None]
        out[near_pi] = axis * theta[near_pi][..., None]
    return out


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
        Covariance of each point, ``sigma^2 (J^T J)^-1``.
    sigma0 : ndarray, shape (N,)
        A-posteriori standard deviation of unit weight, ``sqrt(v^T v / (2n - 3))``
        in pixels (NaN for two rays that meet exactly is impossible: 2n - 3 >= 1).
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


def intersect(rig: Rig, xy, *, sigma_px: float | None = None, min_views: int = 2,
              iterations: int = 8) -> Intersection:
    """Forward intersection of 2..C rays per point, with its precision.

    A linear start (the point nearest to all undistorted rays) is refined by
    Gauss-Newton on the reprojection error in pixels, all points at once.

    Parameters
    ----------
    rig : Rig
        C cameras.
    xy : array_like, shape (C, N, 2)
        Image coordinates in pixels; NaN where a camera does not see a point.
    sigma_px : float, optional
        A-priori standard deviation of an image coordinate.  When given the
        covariance is ``sigma_px^2 (J^T J)^-1``; otherwise each point's own
        a-posteriori ``sigma0`` is used (noisy with few rays).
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
    section 4.4).
    """
    xy = np.asarray(xy, dtype=np.float64)
    C = len(rig)
    if xy.ndim != 3 or xy.shape[0] != C or xy.shape[2] != 2:
        raise ShapeError(f"xy: expected shape ({C}, N, 2) for a rig of {C} cameras, got {xy.shape}")
    if min_views < 2:
        raise ValueError(f"min_views: expected >= 2, got {min_views}")
    N = xy.shape[1]
    seen = np.all(np.isfinite(xy), axis=-1)  # (C, N)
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
        return _refine(rig, xy, X, seen, usable, n_views, sigma_px, iterations)


def _refine(rig, xy, X, seen, usable, n_views, sigma_px, iterations) -> Intersection:
    """Gauss-Newton on the reprojection error, then residuals and covariance."""
    N = xy.shape[1]
    X = np.where(usable[:, None], X, 0.0)

    obs = np.where(seen[..., None], xy, 0.0)
    w = seen.astype(np.float64)[..., None]  # (C,N,1)
    for _ in range(iterations):
        r, J = _reprojection(rig, X)  # r (C,N,2) projected; J (C,N,2,3)
        v = np.where(seen[..., None], obs - r, 0.0)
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
    vtv = np.nansum(residuals**2, axis=(0, 2))
    dof = 2 * n_views - 3
    sigma0 = np.where(dof > 0, np.sqrt(vtv / np.maximum(dof, 1)), np.nan)
    Jw = J * w[..., None]
    JtJ = np.einsum("cnki,cnkj->nij", Jw, J)
    good = usable & (np.abs(np.linalg.det(JtJ)) > 1e-30)
    JtJ[~good] = np.eye(3)
    Q = np.linalg.inv(JtJ)
    s2 = sigma0**2 if sigma_px is None else np.full(N, float(sigma_px) ** 2)
    cov = Q * s2[:, None, None]
    success = good & np.all(np.isfinite(X), axis=1)
    X[~success] = np.nan
    cov[~success] = np.nan
    residuals[:, ~success] = np.nan
    sigma0 = np.where(success, sigma0, np.nan)
    return Intersection(X, residuals, cov, sigma0, n_views, success)


def _reprojection(rig: Rig, X):
    """Projections (C,N,2) of world points X (N,3) and their Jacobians (C,N,2,3)."""
    out = []
    jac = []
    for cam in rig:
        p, J = cam.project_with_jacobian(X)
        out.append(p)
        jac.append(J)
    return np.stack(out), np.stack(jac)


def similarity_transform(src, dst):
    """Least squares similarity ``dst ~ s R src + t`` (Umeyama 1991).

    Parameters
    ----------
    src, dst : array_like, shape (N, 3)

    Returns
    -------
    s : float
    R : ndarray, shape (3, 3)
    t : ndarray, shape (3,)
    """
    a = np.asarray(src, dtype=np.float64)
    b = np.asarray(dst, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3:
        raise ShapeError(f"src, dst: expected equal shapes (N, 3), got {a.shape} and {b.shape}")
    ma, mb = a.mean(0), b.mean(0)
    A, B = a - ma, b - mb
    U, S, Vt = np.linalg.svd(B.T @ A / len(a))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt)) or 1.0
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (A**2).sum(1).mean())
    return s, R, mb - s * R @ ma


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
    from .camera import Rig

    a = np.asarray(xy_src, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(xy_dst, dtype=np.float64).reshape(-1, 2)
    X = intersect(Rig((cam_src, cam_dst)), np.stack([a, b])).xyz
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
    from scipy.spatial import cKDTree

    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    out = np.full(len(P), np.nan)
    ok = np.isfinite(P).all(axis=1)
    _, idx = cKDTree(tri.mean(axis=1)).query(P[ok], k=min(k, len(tri)))
    idx = idx.reshape(int(ok.sum()), -1)
    out[ok] = point_triangle_distance(P[ok][:, None, :], tri[idx]).min(axis=1)
    return out
