"""Ellipsoidal metaballs: field, gradients and derivatives (the paper, section 3.4).

Each primitive i has a centre ``c_i``, an orientation ``R_i`` (primitive axes
as columns, in the frame of its body part), radii ``L_i = (Lx, Ly, Lz)`` and a
weight ``w_i``.  For a point with primitive coordinates ``(x, y, z)``::

    d_i = (x / Lx)^2 + (y / Ly)^2 + (z / Lz)^2          (eq. 7)
    f_i = w_i exp(-2 d_i)                                (eq. 8)
    F   = sum_i f_i,   surface S = {F = T}               (eq. 4-5)

(The printed eq. 8 reads ``w (1/d)^2``; the exponential is the form the text
describes and the PAMI paper of Plänkers & Fua uses.)  An isolated primitive
of weight w has its surface at ``d = ln(w / T) / 2``.

Derivatives: ``df_i/dL_k = f_i * 4 x_k^2 / L_k^3`` and
``df_i/dx = -4 f_i R_i (x_k / L_k^2)`` (chained with the pose Jacobian of the
body part for derivatives wrt the state).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from ..compiled import FASTMATH
from ..errors import ShapeError, check_array

__all__ = ["FieldDerivatives", "Metaballs", "field", "field_derivatives"]


@dataclass(frozen=True)
class Metaballs:
    """M primitives attached to body parts.

    Attributes
    ----------
    part : ndarray of int, shape (M,)
        Body part of each primitive.
    centre : ndarray, shape (M, 3)
        Centres in the part's frame (metres).
    axes : ndarray, shape (M, 3, 3)
        Primitive axes as columns, in the part's frame.
    radii : ndarray, shape (M, 3)
    weight : ndarray, shape (M,)
    """

    part: np.ndarray
    centre: np.ndarray
    axes: np.ndarray
    radii: np.ndarray
    weight: np.ndarray

    def __post_init__(self):
        M = len(self.part)
        for name, shape in (("centre", (M, 3)), ("axes", (M, 3, 3)), ("radii", (M, 3)),
                            ("weight", (M,))):
            a = np.asarray(getattr(self, name))
            if a.shape != shape:
                raise ShapeError(f"Metaballs.{name}: expected shape {shape}, got {a.shape}")

    def __len__(self) -> int:
        return len(self.part)

    def indices(self, parts=None) -> np.ndarray:
        """Indices of the primitives of ``parts`` (a sequence of part indices; all if None)."""
        return np.arange(len(self)) if parts is None else np.nonzero(np.isin(self.part, parts))[0]

    def world(self, part_transforms) -> tuple[np.ndarray, np.ndarray]:
        """World-from-primitive rotations (M, 3, 3) and centres (M, 3) for a pose.

        ``part_transforms`` (P, 4, 4) are world-from-part (``Skeleton.part_transforms``).
        """
        T = np.asarray(part_transforms, dtype=np.float64)[self.part]
        R = T[:, :3, :3] @ self.axes
        c = np.einsum("mij,mj->mi", T[:, :3, :3], self.centre) + T[:, :3, 3]
        return np.ascontiguousarray(R), np.ascontiguousarray(c)

    def with_radii(self, radii) -> Metaballs:
        return Metaballs(self.part, self.centre, self.axes, np.asarray(radii, np.float64),
                         self.weight)


@numba.njit(inline="always", fastmath=FASTMATH)
def primitive_field(x0, x1, x2, R, c, L, w, i):
    """Primitive i at one world point: its field ``f`` (eq. 8) and the scaled primitive
    coordinates ``u = R^T (X - c) / L`` of eq. 7."""
    dx = x0 - c[i, 0]
    dy = x1 - c[i, 1]
    dz = x2 - c[i, 2]
    u0 = (R[i, 0, 0] * dx + R[i, 1, 0] * dy + R[i, 2, 0] * dz) / L[i, 0]
    u1 = (R[i, 0, 1] * dx + R[i, 1, 1] * dy + R[i, 2, 1] * dz) / L[i, 1]
    u2 = (R[i, 0, 2] * dx + R[i, 1, 2] * dy + R[i, 2, 2] * dz) / L[i, 2]
    return w[i] * np.exp(-2.0 * (u0 * u0 + u1 * u1 + u2 * u2)), u0, u1, u2


@numba.njit(inline="always", fastmath=FASTMATH)
def primitive_gradient(R, L, i, f, u0, u1, u2):
    """World gradient ``df/dX = -4 f R (u / L)`` of primitive i (from :func:`primitive_field`)."""
    l0 = -4.0 * f * u0 / L[i, 0]
    l1 = -4.0 * f * u1 / L[i, 1]
    l2 = -4.0 * f * u2 / L[i, 2]
    return (R[i, 0, 0] * l0 + R[i, 0, 1] * l1 + R[i, 0, 2] * l2,
            R[i, 1, 0] * l0 + R[i, 1, 1] * l1 + R[i, 1, 2] * l2,
            R[i, 2, 0] * l0 + R[i, 2, 1] * l1 + R[i, 2, 2] * l2)


@numba.njit(inline="always", fastmath=FASTMATH)
def primitive_radius_derivatives(L, i, f, u0, u1, u2):
    """``df/dL_k = 4 f u_k^2 / L_k`` of primitive i (from :func:`primitive_field`)."""
    return 4.0 * f * u0 * u0 / L[i, 0], 4.0 * f * u1 * u1 / L[i, 1], 4.0 * f * u2 * u2 / L[i, 2]


@numba.njit(parallel=True, cache=True, fastmath=FASTMATH)
def _field(X, Rw, cw, L, w, use, want_g, want_d, F, G, D):
    N = X.shape[0]
    m = Rw.shape[0]
    for n in numba.prange(N):
        acc = 0.0
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        for i in range(m):
            f, u0, u1, u2 = primitive_field(X[n, 0], X[n, 1], X[n, 2], Rw, cw, L, w, i)
            acc += f
            if want_g:
                g0, g1, g2 = primitive_gradient(Rw, L, i, f, u0, u1, u2)
                s0 += g0
                s1 += g1
                s2 += g2
            if want_d:
                j = use[i]
                D[n, j, 0], D[n, j, 1], D[n, j, 2] = primitive_radius_derivatives(L, i, f, u0, u1, u2)
        F[n] = acc
        if want_g:
            G[n, 0] = s0
            G[n, 1] = s1
            G[n, 2] = s2


class FieldDerivatives(NamedTuple):
    """The field at N points with its derivatives (:func:`field_derivatives`).

    Attributes
    ----------
    value : ndarray, shape (N,)
        F, eq. 4.
    gradient : ndarray, shape (N, 3)
        ``dF/dX``.
    radii : ndarray, shape (N, M, 3) or None
        ``dF/dL`` for the M primitives' three radii (zero for primitives not
        used); None unless requested.
    """

    value: np.ndarray
    gradient: np.ndarray
    radii: np.ndarray | None


def _evaluate(balls: Metaballs, points, part_transforms, parts, gradient: bool, radii: bool):
    X = check_array("points", points, ("N", 3))
    X = np.ascontiguousarray(X)
    use = balls.indices(parts)
    Rw, cw = (np.ascontiguousarray(a[use]) for a in balls.world(part_transforms))
    L = np.ascontiguousarray(balls.radii[use], dtype=np.float64)
    w = np.ascontiguousarray(balls.weight[use], dtype=np.float64)
    N = len(X)
    F = np.zeros(N)
    G = np.zeros((N, 3) if gradient else (1, 3))
    D = np.zeros((N, len(balls), 3) if radii else (1, 1, 3))
    _field(X, Rw, cw, L, w, use.astype(np.int64), gradient, radii, F, G, D)
    return F, G, D


def field(balls: Metaballs, points, part_transforms, *, parts=None) -> np.ndarray:
    """The global field F (eq. 4) at world points.

    Parameters
    ----------
    balls : Metaballs
    points : array_like, shape (N, 3)
        World coordinates.
    part_transforms : array_like, shape (P, 4, 4)
        World-from-part transforms (``Skeleton.part_transforms``).
    parts : sequence of int, optional
        Use only the primitives of these parts (the observation's body part,
        as in the paper's eq. 14-15); default all.

    Returns
    -------
    F : ndarray, shape (N,)
    """
    return _evaluate(balls, points, part_transforms, parts, False, False)[0]


def field_derivatives(balls: Metaballs, points, part_transforms, *, parts=None,
                      radius_derivatives: bool = False) -> FieldDerivatives:
    """The field F (eq. 4) with its gradient and, if asked, its radius derivatives (eq. 5-8).

    Parameters are those of :func:`field`; ``radius_derivatives`` also
    computes ``dF/dL`` (N, M, 3).

    Returns
    -------
    FieldDerivatives
    """
    F, G, D = _evaluate(balls, points, part_transforms, parts, True, radius_derivatives)
    return FieldDerivatives(F, G, D if radius_derivatives else None)
