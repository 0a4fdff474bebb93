"""Triangle meshes of the metaball surface: the isosurface by marching cubes.

The implicit surface ``S = {F = T}`` of eq. 5 is polygonised on a voxel grid
(Lorensen & Cline 1987, in the topologically consistent form of Lewiner et al.
2003 that scikit-image implements).  The field is not evaluated at every
voxel against every primitive: each primitive adds its contribution to the
voxels of the box outside which it is below ``cutoff * T`` (the exponential
field never reaches zero, eq. 8), so the cost is proportional to the body's
volume, not to the number of primitives times the grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from ..compiled import FASTMATH
from ..errors import ConfigError, ShapeError
from .metaballs import Metaballs, field_derivatives

__all__ = ["Mesh", "isosurface"]


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh.

    Attributes
    ----------
    vertices : ndarray, shape (V, 3)
        World coordinates (metres).
    faces : ndarray of int, shape (F, 3)
        Counter-clockwise seen from outside.
    normals : ndarray, shape (V, 3)
        Outward unit normals.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray

    def __post_init__(self):
        V = len(self.vertices)
        if np.shape(self.vertices) != (V, 3) or np.shape(self.normals) != (V, 3):
            raise ShapeError(f"Mesh: expected vertices and normals of shape (V, 3), got "
                             f"{np.shape(self.vertices)} and {np.shape(self.normals)}")
        if np.ndim(self.faces) != 2 or np.shape(self.faces)[1] != 3:
            raise ShapeError(f"Mesh.faces: expected shape (F, 3), got {np.shape(self.faces)}")

    def area(self) -> float:
        a, b, c = (self.vertices[self.faces[:, k]] for k in range(3))
        return 0.5 * float(np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())

    def volume(self) -> float:
        """Signed enclosed volume (positive for an outward-oriented closed mesh)."""
        a, b, c = (self.vertices[self.faces[:, k]] for k in range(3))
        return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _cutoff_distance(balls: Metaballs, threshold: float, cutoff: float) -> np.ndarray:
    """The ellipsoidal distance ``d`` (eq. 7) beyond which each primitive's field is below
    ``cutoff * threshold``, shape (M,)."""
    return np.log(np.maximum(balls.weight / (cutoff * threshold), 1.0)) / 2.0


def support_boxes(balls: Metaballs, part_transforms, threshold: float, cutoff: float):
    """World axis-aligned boxes (M, 2, 3) outside which each primitive's field is below
    ``cutoff * threshold``."""
    R, c = balls.world(part_transforms)
    dmax = _cutoff_distance(balls, threshold, cutoff)
    half = np.sqrt(dmax)[:, None] * np.sqrt(((R * balls.radii[:, None, :]) ** 2).sum(axis=2))
    return np.stack([c - half, c + half], axis=1)


@numba.njit(parallel=True, cache=True, fastmath=FASTMATH)
def _splat(vol, origin, h, R, c, L, w, dmax, lo, hi):
    """Add every primitive's field to the voxels where its ``d < dmax``.

    Along a grid row (k) the primitive coordinates are linear, ``u = a + k b``,
    so ``d`` is quadratic in k: the row is cut to the interval where
    ``d < dmax`` and ``exp(-2 d)`` follows by the Gaussian recurrence
    ``e[k+1] = e[k] r[k]``, ``r[k+1] = r[k] exp(-4 |b|^2)`` (no exp per voxel).
    """
    for m in range(R.shape[0]):
        b0 = h * R[m, 2, 0] / L[m, 0]
        b1 = h * R[m, 2, 1] / L[m, 1]
        b2 = h * R[m, 2, 2] / L[m, 2]
        bb = b0 * b0 + b1 * b1 + b2 * b2
        q = np.exp(-4.0 * bb)
        for i in numba.prange(lo[m, 0], hi[m, 0]):
            x = origin[0] + i * h - c[m, 0]
            for j in range(lo[m, 1], hi[m, 1]):
                y = origin[1] + j * h - c[m, 1]
                z = origin[2] - c[m, 2]
                # u at k = 0 of the grid
                a0 = (R[m, 0, 0] * x + R[m, 1, 0] * y + R[m, 2, 0] * z) / L[m, 0]
                a1 = (R[m, 0, 1] * x + R[m, 1, 1] * y + R[m, 2, 1] * z) / L[m, 1]
                a2 = (R[m, 0, 2] * x + R[m, 1, 2] * y + R[m, 2, 2] * z) / L[m, 2]
                ab = a0 * b0 + a1 * b1 + a2 * b2
                aa = a0 * a0 + a1 * a1 + a2 * a2
                disc = ab * ab - bb * (aa - dmax[m])
                if disc <= 0.0:
                    continue
                root = np.sqrt(disc)
                k0 = max(lo[m, 2], int(np.ceil((-ab - root) / bb)))
                k1 = min(hi[m, 2], int(np.floor((-ab + root) / bb)) + 1)
                if k1 <= k0:
                    continue
                d = aa + 2.0 * k0 * ab + k0 * k0 * bb
                e = w[m] * np.exp(-2.0 * d)
                r = np.exp(-2.0 * (2.0 * ab + (2.0 * k0 + 1.0) * bb))
                for k in range(k0, k1):
                    vol[i, j, k] += e
                    e *= r
                    r *= q


def _splat_groups(R, c, L, w, dmax, boxes, groups, origin, shape, voxel):
    """Each group's summed field on the grid; the grid keeps the largest (a union)."""
    vol = np.zeros(tuple(shape), dtype=np.float32)
    lo = np.clip(np.floor((boxes[:, 0] - origin) / voxel).astype(np.int64), 0, shape)
    hi = np.clip(np.ceil((boxes[:, 1] - origin) / voxel).astype(np.int64) + 1, 0, shape)
    for g in groups:
        g0, g1 = lo[g].min(axis=0), hi[g].max(axis=0)
        if np.any(g1 <= g0):
            continue
        tmp = np.zeros(tuple(g1 - g0), dtype=np.float32)
        _splat(tmp, origin + g0 * voxel, float(voxel), R[g], c[g], L[g], w[g], dmax[g],
               lo[g] - g0, hi[g] - g0)
        box = tuple(slice(a, b) for a, b in zip(g0, g1, strict=True))
        np.maximum(vol[box], tmp, out=vol[box])
    return vol


def field_grid(balls: Metaballs, part_transforms, threshold: float, *, voxel: float = 0.005,
               cutoff: float = 1e-3, groups=None):
    """The field sampled on a voxel grid that covers the surface.

    Parameters
    ----------
    groups : sequence of sequences of int, optional
        Groups of parts: the field is summed within a group and the largest
        group value is kept (the union of the groups' surfaces).  Default one
        group of every part, the global field of eq. 4.

    A grid four times coarser first finds where the field exceeds ``T / 2``;
    the fine grid covers that region with a margin of one coarse voxel.

    Returns
    -------
    volume : ndarray, shape (I, J, K), float32
        The field at ``origin + voxel * (i, j, k)``; each primitive is
        truncated where it falls below ``cutoff * threshold``.
    origin : ndarray, shape (3,)
    """
    boxes = support_boxes(balls, part_transforms, threshold, cutoff)
    R, c = balls.world(part_transforms)
    L = np.ascontiguousarray(balls.radii, np.float64)
    w = np.ascontiguousarray(balls.weight, np.float64)
    dmax = _cutoff_distance(balls, threshold, cutoff)
    groups = [balls.indices()] if groups is None else [balls.indices(g) for g in groups]
    coarse = 4 * voxel
    origin = boxes[:, 0].min(axis=0)
    shape = np.ceil((boxes[:, 1].max(axis=0) - origin) / coarse).astype(np.int64) + 1
    vol = _splat_groups(R, c, L, w, dmax, boxes, groups, origin, shape, coarse)
    inside = np.argwhere(vol > 0.5 * threshold)
    if len(inside):
        lo_c = origin + (inside.min(axis=0) - 1) * coarse
        hi_c = origin + (inside.max(axis=0) + 1) * coarse
    else:
        lo_c, hi_c = origin, origin + shape * coarse
    origin = lo_c - voxel
    shape = np.ceil((hi_c + voxel - origin) / voxel).astype(np.int64) + 1
    return _splat_groups(R, c, L, w, dmax, boxes, groups, origin, shape, voxel), origin


def isosurface(balls: Metaballs, part_transforms, threshold: float = 0.5, *,
               voxel: float = 0.005, cutoff: float = 1e-3, groups=None) -> Mesh:
    """The surface ``F = T`` (eq. 5) of the metaballs as a triangle mesh.

    Parameters
    ----------
    balls : Metaballs
        Primitives in their parts' frames (``BodyModel.metaballs``).
    part_transforms : array_like, shape (P, 4, 4)
        World-from-part transforms of the pose.
    threshold : float
        ``T``.
    voxel : float
        Grid spacing in metres.
    cutoff : float
        Primitives are ignored where their field is below ``cutoff * T``; the
        surface moves by less than about ``cutoff * T / |grad F|`` per
        ignored primitive (a few hundredths of a millimetre at 1e-3).
    groups : sequence of sequences of int, optional
        Groups of parts whose fields are summed; the surface is the union of
        the groups' surfaces.  ``None`` sums all primitives (the global
        field of eq. 4, where an arm hanging against the torso merges with
        it); one group per part is the surface the fitting sees (eq. 14-15);
        :func:`skin.chains` gives the surface the layered skin samples.

    Returns
    -------
    Mesh
        Normals are the normalised negative gradient of the group field that
        is largest at each vertex, evaluated exactly there.
    """
    from skimage.measure import marching_cubes

    vol, origin = field_grid(balls, part_transforms, threshold, voxel=voxel, cutoff=cutoff,
                             groups=groups)
    if vol.max() <= threshold:
        raise ConfigError(f"threshold: the field never reaches T = {threshold} (maximum "
                         f"{vol.max():.3g}); the model has no surface")
    verts, faces, _, _ = marching_cubes(vol, level=threshold, spacing=(voxel,) * 3,
                                        allow_degenerate=False)
    verts = verts.astype(np.float64) + origin
    n = _normals(balls, part_transforms, verts, groups)
    faces = faces.astype(np.int64)
    a, b, c = (verts[faces[:, k]] for k in range(3))
    if np.einsum("ij,ij->i", np.cross(b - a, c - a), n[faces].sum(axis=1)).sum() < 0:
        faces = faces[:, ::-1].copy()
    return Mesh(verts, faces, n)


def _normals(balls, part_transforms, X, groups):
    if groups is None:
        g = field_derivatives(balls, X, part_transforms).gradient
    else:
        best = np.full(len(X), -np.inf)
        g = np.zeros((len(X), 3))
        for parts in groups:
            F, G, _ = field_derivatives(balls, X, part_transforms, parts=parts)
            take = F > best
            best[take], g[take] = F[take], G[take]
    return -g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
