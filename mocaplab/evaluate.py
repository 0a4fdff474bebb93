"""Metrics against ground truth, shared by the benchmarks and the notebooks.

Every figure that compares a result with the studio's truth is computed
here once, so that ``mocaplab bench`` and the notebooks' known-versus-
recovered cells cannot disagree about how it is scored.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .errors import check_array

__all__ = ["point_mesh_distance", "point_triangle_distance", "similarity_transform"]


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
    a = check_array("src", src, ("N", 3), finite=True)
    b = check_array("dst", dst, (len(a), 3), finite=True)
    ma, mb = a.mean(0), b.mean(0)
    A, B = a - ma, b - mb
    U, S, Vt = np.linalg.svd(B.T @ A / len(a))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt)) or 1.0
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (A**2).sum(1).mean())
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
    P = check_array("points", points, ("N", 3))
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    out = np.full(len(P), np.nan)
    ok = np.isfinite(P).all(axis=1)
    _, idx = cKDTree(tri.mean(axis=1)).query(P[ok], k=min(k, len(tri)))
    idx = idx.reshape(int(ok.sum()), -1)
    out[ok] = point_triangle_distance(P[ok][:, None, :], tri[idx]).min(axis=1)
    return out
