"""Rotations: rotation vectors, matrices and cross-product matrices.

A leaf module that every other one may import.  Conversions are named
``target_from_source`` (``matrix_from_rotvec``, ``rotvec_from_matrix``), as
in pytransform3d; a rotation vector is the axis times the angle in radians.
"""

from __future__ import annotations

import numpy as np

from .errors import ShapeError, check_array

__all__ = ["check_rotation", "matrix_from_rotvec", "rotvec_from_matrix", "skew"]


def check_rotation(name: str, R, *, tol: float = 1e-6) -> np.ndarray:
    """``R`` as float64 rotation matrices, shape (..., 3, 3), or a :class:`ShapeError`.

    A rotation is orthonormal with determinant +1; a matrix further than
    ``tol`` from that (``max |R^T R - I|``) is an error naming ``name``, never
    silently turned into some other rotation.
    """
    R = check_array(name, R, (..., 3, 3))
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-2, -1), initial=0.0)
    det = np.linalg.det(R) if R.size else np.ones(R.shape[:-2])
    bad = (err > tol) | (det < 0)
    if np.any(bad):
        worst = float(np.max(err))
        raise ShapeError(f"{name}: expected rotation matrices (orthonormal, det +1), got "
                         f"max |R^T R - I| = {worst:.3g} and det {float(np.min(det)):.6g}")
    return R


def skew(v):
    """Cross-product matrices: ``skew(v) @ w == cross(v, w)``; v (..., 3) -> (..., 3, 3)."""
    v = check_array("v", v, (..., 3), finite=False)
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
    rv = check_array("rotvec", rotvec, (..., 3))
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
    R = check_rotation("R", R)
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
