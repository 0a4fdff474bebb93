"""The simplified body model for fitting: a skeleton carrying ellipsoidal metaballs.

Section 3.3 of the paper: every limb carries three metaballs, rigidly
attached to its bone, at fixed positions relative to the limb's length and
with a fixed orientation; only their radii change in fitting, directly or
through higher-level shape parameters ("upper arm width") that scale the
radii of a whole region.  The default adult comes from
``mocaplab/body/data/human.toml`` (tables ``[metaballs]``, ``[[limb]]`` and
``[[shape]]``).

Convention
----------
A primitive's frame has its z axis along its part's bone and its x axis the
part's forward direction made perpendicular to the bone (the part's up
direction for bones that point forward, the feet).  Its centre is
``at * s * bone + offset`` in the part's frame, with ``s`` the part's length
coefficient of ``S_skel``; its radius along the bone scales with ``s`` too,
so a longer limb keeps its three primitives blended.  Radii are the
*effective* radii ``L`` of eq. 7: an isolated primitive of weight 1 shows its
surface at ``0.589 L`` for the default threshold 0.5.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numba
import numpy as np

from ..compiled import FASTMATH
from ..errors import ConfigError, ShapeError, check_array
from .metaballs import (
    FieldDerivatives,
    Metaballs,
    field,
    field_derivatives,
    primitive_field,
    primitive_gradient,
    primitive_radius_derivatives,
)
from .skeleton import Skeleton, default_human, read_toml, skeleton_from_dict

__all__ = ["BodyModel", "FieldJacobian", "default_model", "load_model", "model_from_dict"]

# Numba's disk cache knows only this file: the compiled helpers inlined here from
# metaballs.py are not part of its key, so this digest of those files (checked by
# tests/test_compiled_caches.py) changes this file, and so the cache, when they change.
INLINED_FROM = ("metaballs.py",)
INLINED_DIGEST = "f5d6de2239e35329"



class FieldJacobian(NamedTuple):
    """The field of a posed model at N points and its derivatives (:meth:`BodyModel.field_jacobian`).

    Attributes
    ----------
    value : ndarray, shape (N,)
        F, eq. 4.
    theta : ndarray, shape (N, D)
        ``dF/dtheta`` for the D degrees of freedom of ``S_motion``.
    radii : ndarray, shape (N, M, 3) or None
        ``dF/dL`` for the M primitives' radii; None unless requested.
    scales : ndarray, shape (N, P) or None
        ``dF/ds`` for the P length coefficients of ``S_skel``; None unless
        requested.
    gradient : ndarray, shape (N, 3) or None
        ``dF/dX``, the spatial gradient.
    """

    value: np.ndarray
    theta: np.ndarray
    radii: np.ndarray | None
    scales: np.ndarray | None = None
    gradient: np.ndarray | None = None

_AXES = {"x": 0, "y": 1, "z": 2}


def _bone_frame(bone: np.ndarray) -> np.ndarray:
    """Primitive axes (columns) for a bone: z along it, x forward (or up) across it."""
    z = bone / np.linalg.norm(bone)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.7 else np.array([0.0, 0.0, 1.0])
    x = ref - (ref @ z) * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


@dataclass(frozen=True)
class BodyModel:
    """A skeleton with M ellipsoidal metaballs and S shape parameters.

    Attributes
    ----------
    skeleton : Skeleton
    part : ndarray of int, shape (M,)
        Body part of each primitive.
    at : ndarray, shape (M,)
        Position along the part's bone, as a fraction of its length.
    offset : ndarray, shape (M, 3)
        Extra displacement in the part's frame (metres).
    axes : ndarray, shape (M, 3, 3)
        Primitive axes as columns, in the part's frame.
    radii : ndarray, shape (M, 3)
        Effective radii ``(Lx, Ly, Lz)`` at unit length and shape coefficients.
    weight : ndarray, shape (M,)
        ``w`` of eq. 8 (1 for a limb's middle primitive, 0.5 for its ends).
    threshold : float
        ``T`` of eq. 5.
    shape_names : tuple of str
        The higher-level shape parameters.
    shape_of : ndarray of int, shape (M, 3)
        Which shape parameter scales each radius (-1: none).
    """

    skeleton: Skeleton
    part: np.ndarray
    at: np.ndarray
    offset: np.ndarray
    axes: np.ndarray
    radii: np.ndarray
    weight: np.ndarray
    threshold: float
    shape_names: tuple[str, ...]
    shape_of: np.ndarray

    def __len__(self) -> int:
        return len(self.part)

    @property
    def n_shape(self) -> int:
        return len(self.shape_names)

    def unit_shape(self) -> np.ndarray:
        """Shape parameters of the default adult: shape (S,) of ones."""
        return np.ones(self.n_shape)

    def shape_from_dict(self, values: Mapping[str, float]) -> np.ndarray:
        """Shape parameters (S,) from ``{name: factor}``; unnamed ones are 1."""
        out = self.unit_shape()
        for k, v in values.items():
            if k not in self.shape_names:
                raise KeyError(f"no shape parameter {k!r}; they are {list(self.shape_names)}")
            out[self.shape_names.index(k)] = v
        return out

    def _check(self, scales, shape):
        s = self.skeleton.unit_scales() if scales is None else np.asarray(scales, np.float64)
        g = self.unit_shape() if shape is None else np.asarray(shape, np.float64)
        if s.shape != (len(self.skeleton.parts),):
            raise ShapeError(f"scales: expected shape ({len(self.skeleton.parts)},), got {s.shape}")
        if g.shape != (self.n_shape,):
            raise ShapeError(f"shape: expected shape ({self.n_shape},), got {g.shape}")
        for name, v in (("scales", s), ("shape", g)):
            if not np.all(np.isfinite(v) & (v > 0)):
                raise ConfigError(f"{name}: expected positive factors, got {v[~(v > 0)][:3]}")
        return s, g

    def shaped_radii(self, scales=None, shape=None) -> np.ndarray:
        """Radii (M, 3) after the shape parameters and the length coefficients."""
        s, g = self._check(scales, shape)
        factor = np.where(self.shape_of >= 0, g[np.maximum(self.shape_of, 0)], 1.0)
        r = self.radii * factor
        r[:, 2] *= s[self.part]
        return r

    def metaballs(self, scales=None, shape=None, radii=None) -> Metaballs:
        """The primitives in their parts' frames for ``S_skel`` and the shape.

        ``radii`` (M, 3), when given, replaces the shaped radii (a fitted model).
        """
        s, _ = self._check(scales, shape)
        bones = np.array([p.bone for p in self.skeleton.parts])[self.part]
        centre = self.at[:, None] * s[self.part, None] * bones + self.offset
        r = self.shaped_radii(scales, shape) if radii is None else np.asarray(radii, np.float64)
        if r.shape != (len(self), 3):
            raise ShapeError(f"radii: expected shape ({len(self)}, 3), got {r.shape}")
        if not np.all(np.isfinite(r) & (r > 0)):
            raise ConfigError("radii: expected positive lengths in metres")
        return Metaballs(self.part, centre, self.axes, r, self.weight)

    def part_transforms(self, theta, scales=None) -> np.ndarray:
        """World-from-part transforms (P, 4, 4) of a pose (``Skeleton.part_transforms``)."""
        return self.skeleton.part_transforms(theta, scales)

    def field(self, points, theta, scales=None, shape=None, *, parts=None) -> np.ndarray:
        """The global field F (eq. 4) at world points (N, 3) for a pose; see :func:`metaballs.field`."""
        return field(self.metaballs(scales, shape), points, self.part_transforms(theta, scales),
                     parts=parts)

    def field_derivatives(self, points, theta, scales=None, shape=None, *, parts=None,
                          radius_derivatives: bool = False) -> FieldDerivatives:
        """F with ``dF/dX`` (and ``dF/dL`` if asked) at world points; see :func:`field_derivatives`."""
        return field_derivatives(self.metaballs(scales, shape), points,
                                 self.part_transforms(theta, scales), parts=parts,
                                 radius_derivatives=radius_derivatives)

    def field_jacobian(self, points, theta, scales=None, shape=None, *, parts=None,
                       radii=None, radius_derivatives: bool = True,
                       scale_derivatives: bool = False, point_parts=None,
                       transforms=None) -> FieldJacobian:
        """The field and its derivatives with respect to the pose and the radii.

        Parameters
        ----------
        points : array_like, shape (N, 3)
            World points (observations).
        theta : array_like, shape (D,)
            ``S_motion``.
        scales, shape, radii
            As for :meth:`metaballs`.
        parts : sequence of int, optional
            Use only these parts' primitives (the observation's body part, eq. 15).
        point_parts : array_like of int, shape (N,), optional
            Each point's own body part: its field is that part's primitives
            alone (eq. 15 for observations segmented into parts), in one pass.
            Excludes ``parts``.
        transforms : ndarray, shape (n_nodes, 4, 4), optional
            ``Skeleton.forward(theta, scales)`` when the caller has it (many
            calls at one pose), else computed.
        radius_derivatives : bool
            Also return ``dF/dL``.
        scale_derivatives : bool
            Also return ``dF/ds`` for the length coefficients.  A coefficient
            moves the centres of its part's primitives along the bone
            (``at * s * bone``), stretches their radii along it (``Lz`` is
            proportional to ``s``, as in :meth:`shaped_radii`; given ``radii``
            are taken to scale the same way) and shifts every node whose
            offset it scales, with everything below it:
            ``dF/ds_q = sum_i [-grad f_i . R_p (at_i bone_p) + dF/dLz_i Lz_i / s_q]``
            over the primitives i of part q, plus
            ``-sum_p grad F_p . R_parent(j) offset_j`` over the nodes j scaled
            by q and the parts p below them.

        Returns
        -------
        FieldJacobian
            ``value`` F (N,); ``theta`` ``dF/dtheta`` (N, D): a primitive
            moves rigidly with its part, so its field at a fixed world point
            changes as if the point moved the other way:
            ``dF/dtheta_k = -sum_p grad F_p . dX_p/dtheta_k`` over the parts p
            that DoF k moves, with ``dX/dtheta_k = omega_k x (X - o_k)`` for a
            rotation about the world axis ``omega_k`` through ``o_k``, and
            ``omega_k`` for a translation (eq. 2-3).
            ``radii`` ``dF/dL`` (N, M, 3), zero for primitives not used;
            None unless ``radius_derivatives``.  ``scales`` ``dF/ds`` (N, P)
            or None.  ``gradient`` ``dF/dX`` (N, 3).
        """
        sk = self.skeleton
        theta = np.asarray(theta, dtype=np.float64)
        balls = self.metaballs(scales, shape, radii)
        W = sk.forward(theta, scales) if transforms is None else np.asarray(transforms)
        T = W[[p.node for p in sk.parts]]
        X = np.ascontiguousarray(check_array("points", points, ("N", 3)))
        if point_parts is not None:
            if parts is not None:
                raise ConfigError("field_jacobian: give parts or point_parts, not both")
            pp = np.asarray(point_parts, dtype=np.int64)
            if pp.shape != (len(X),):
                raise ShapeError(f"point_parts: expected shape ({len(X)},), got {pp.shape}")
        else:
            pp = np.full(1, -1, dtype=np.int64)
        use = balls.indices(parts)
        R, c = (np.ascontiguousarray(a[use]) for a in balls.world(T))
        axis, pivot, kind = _dof_axes(sk, W)
        anc = _part_ancestors(sk)
        N, D = len(X), sk.n_dofs
        want_d = radius_derivatives or scale_derivatives
        F, J = np.zeros(N), np.zeros((N, D))
        dL = np.zeros((N, len(self), 3) if want_d else (1, 1, 3))
        G = np.zeros((N, len(self), 3) if scale_derivatives else (1, 1, 3))
        Gx = np.zeros((N, 3))
        _pose_kernel(X, R, c, np.ascontiguousarray(balls.radii[use]),
                     np.ascontiguousarray(balls.weight[use]), self.part[use].astype(np.int64),
                     use.astype(np.int64), len(sk.parts), anc, axis, pivot, kind,
                     want_d, scale_derivatives, pp, F, J, dL, G, Gx)
        dS = self._scale_terms(sk, W, T, balls, dL, G, scales) if scale_derivatives else None
        return FieldJacobian(F, J, dL if radius_derivatives else None, dS, Gx)

    def _scale_terms(self, sk: Skeleton, W, T, balls: Metaballs, dL, G, scales) -> np.ndarray:
        """``dF/ds`` (N, P) from the per-primitive world gradients G and ``dF/dL`` (N, M, 3)."""
        s = sk.unit_scales() if scales is None else np.asarray(scales, np.float64)
        P = len(sk.parts)
        bones = np.array([p.bone for p in sk.parts])
        # own primitives: centre along the bone and the radius along it
        move = np.einsum("mij,mj->mi", T[self.part, :3, :3], self.at[:, None] * bones[self.part])
        own = -(G * move[None]).sum(axis=2) + dL[:, :, 2] * (balls.radii[:, 2] / s[self.part])
        onehot = np.zeros((len(self), P))
        onehot[np.arange(len(self)), self.part] = 1.0
        out = own @ onehot
        # nodes whose offset the coefficient scales shift everything below them
        per_part = np.tensordot(G, onehot, axes=([1], [0])).transpose(0, 2, 1)  # (N, P, 3)
        for j, below in _scaled_nodes(sk):
            d = sk.dofs[j]
            Rp = W[d.parent, :3, :3] if d.parent >= 0 else np.eye(3)
            out[:, d.scale] -= per_part[:, below].sum(axis=1) @ (Rp @ np.array(d.offset))
        return out


def _dof_axes(sk: Skeleton, W: np.ndarray):
    """World axis (D, 3), pivot (D, 3) and kind (D,: 0 rotation, 1 translation) of every DoF."""
    axis = np.empty((sk.n_dofs, 3))
    for i, d in enumerate(sk.dofs):
        Rp = W[d.parent, :3, :3] if d.parent >= 0 else np.eye(3)
        axis[i] = Rp @ np.array(d.axis)
    kind = np.array([d.kind == "translation" for d in sk.dofs], dtype=np.int64)
    return axis, np.ascontiguousarray(W[:, :3, 3]), kind


@functools.lru_cache(maxsize=8)
def _scaled_nodes(sk: Skeleton) -> list[tuple[int, list[int]]]:
    """The nodes whose offset a length coefficient scales, each with the parts below it."""
    out = []
    for j, d in enumerate(sk.dofs):
        if d.scale >= 0 and any(d.offset):
            out.append((j, [q for q, p in enumerate(sk.parts) if j in sk.ancestors(p.node)]))
    return out


def _part_ancestors(sk: Skeleton) -> np.ndarray:
    """The DoFs that move each part, padded with -1: shape (P, max chain length)."""
    chains = [sk.ancestors(p.node) for p in sk.parts]
    out = np.full((len(chains), max(map(len, chains))), -1, dtype=np.int64)
    for j, ch in enumerate(chains):
        out[j, :len(ch)] = ch
    return out


@numba.njit(parallel=True, cache=True, fastmath=FASTMATH)
def _pose_kernel(X, R, c, L, w, ball_part, ball_index, n_parts, anc, axis, pivot, kind, want_d,
                 want_g, point_part, F, J, dL, Gm, Gx):
    N = X.shape[0]
    own = point_part[0] >= 0
    for n in numba.prange(N):
        G = np.zeros((n_parts, 3))
        acc = 0.0
        for i in range(R.shape[0]):
            if own and ball_part[i] != point_part[n]:
                continue
            f, u0, u1, u2 = primitive_field(X[n, 0], X[n, 1], X[n, 2], R, c, L, w, i)
            g0, g1, g2 = primitive_gradient(R, L, i, f, u0, u1, u2)
            acc += f
            p = ball_part[i]
            G[p, 0] += g0
            G[p, 1] += g1
            G[p, 2] += g2
            Gx[n, 0] += g0
            Gx[n, 1] += g1
            Gx[n, 2] += g2
            m = ball_index[i]
            if want_d:
                d0, d1, d2 = primitive_radius_derivatives(L, i, f, u0, u1, u2)
                dL[n, m, 0], dL[n, m, 1], dL[n, m, 2] = d0, d1, d2
            if want_g:
                Gm[n, m, 0], Gm[n, m, 1], Gm[n, m, 2] = g0, g1, g2
        F[n] = acc
        for p in range(n_parts):
            g0, g1, g2 = G[p, 0], G[p, 1], G[p, 2]
            if g0 == 0.0 and g1 == 0.0 and g2 == 0.0:
                continue
            for a in range(anc.shape[1]):
                k = anc[p, a]
                if k < 0:
                    break
                w0, w1, w2 = axis[k, 0], axis[k, 1], axis[k, 2]
                if kind[k] == 1:
                    J[n, k] -= g0 * w0 + g1 * w1 + g2 * w2
                else:
                    r0 = X[n, 0] - pivot[k, 0]
                    r1 = X[n, 1] - pivot[k, 1]
                    r2 = X[n, 2] - pivot[k, 2]
                    # (omega x r) . g
                    J[n, k] -= (w1 * r2 - w2 * r1) * g0 + (w2 * r0 - w0 * r2) * g1 + \
                        (w0 * r1 - w1 * r0) * g2


def _limb_balls(entry: Mapping, where: str, part_names: list[str]):
    parts = entry.get("parts")
    if not parts or any(p not in part_names for p in parts):
        raise ConfigError(f"{where}.parts: expected names of parts, got {parts!r}")
    balls = entry.get("balls")
    if not balls:
        raise ConfigError(f"{where}.balls: expected a list of {{at, radii, weight}} tables")
    out = []
    for k, b in enumerate(balls):
        r = np.asarray(b.get("radii"), dtype=np.float64)
        if r.shape != (3,) or np.any(r <= 0):
            raise ConfigError(f"{where}.balls[{k}].radii: expected 3 positive numbers, "
                              f"got {b.get('radii')!r}")
        off = np.asarray(b.get("offset", (0.0, 0.0, 0.0)), dtype=np.float64)
        if off.shape != (3,):
            raise ConfigError(f"{where}.balls[{k}].offset: expected 3 numbers, got {off.tolist()}")
        w = float(b.get("weight", 1.0))
        if w <= 0:
            raise ConfigError(f"{where}.balls[{k}].weight: expected > 0, got {w}")
        out.append((float(b.get("at", 0.5)), off, r, w))
    return parts, out


def model_from_dict(d: Mapping, *, source: str = "model") -> BodyModel:
    """Build and validate a :class:`BodyModel` from the layout of ``human.toml``."""
    sk = skeleton_from_dict(d, source=source)
    names = sk.part_names
    meta = d.get("metaballs", {})
    T = float(meta.get("threshold", 0.5))
    if not 0 < T < 1:
        raise ConfigError(f"{source}: metaballs.threshold: expected 0 < T < 1, got {T}")
    rows = []
    for i, e in enumerate(d.get("limb", [])):
        parts, balls = _limb_balls(e, f"{source}: limb[{i}]", names)
        for p in parts:
            rows += [(names.index(p), *b) for b in balls]
    if not rows:
        raise ConfigError(f"{source}: expected [[limb]] tables with metaballs")
    part = np.array([r[0] for r in rows])
    bones = np.array([p.bone for p in sk.parts])
    shape_names, shape_of = [], np.full((len(rows), 3), -1)
    for i, e in enumerate(d.get("shape", [])):
        where = f"{source}: shape[{i}]"
        name, axes = e.get("name"), e.get("axes", "")
        if not isinstance(name, str) or name in shape_names:
            raise ConfigError(f"{where}.name: expected a new name, got {name!r}")
        if not axes or any(a not in _AXES for a in axes) or len(set(axes)) != len(axes):
            raise ConfigError(f"{where}.axes: expected distinct letters of 'xyz', got {axes!r}")
        ps = e.get("parts", [])
        if not ps or any(p not in names for p in ps):
            raise ConfigError(f"{where}.parts: expected names of parts, got {ps!r}")
        sel = np.isin(part, [names.index(p) for p in ps])
        for a in axes:
            if np.any(shape_of[sel, _AXES[a]] >= 0):
                raise ConfigError(f"{where}: a radius is already scaled by another shape parameter")
            shape_of[sel, _AXES[a]] = len(shape_names)
        shape_names.append(name)
    return BodyModel(
        skeleton=sk, part=part, at=np.array([r[1] for r in rows]),
        offset=np.array([r[2] for r in rows]),
        axes=np.array([_bone_frame(bones[p]) for p in part]),
        radii=np.array([r[3] for r in rows]), weight=np.array([r[4] for r in rows]),
        threshold=T, shape_names=tuple(shape_names), shape_of=shape_of)


def load_model(path: str | Path) -> BodyModel:
    """Read a body model TOML file (the layout of ``mocaplab/body/data/human.toml``)."""
    return model_from_dict(read_toml(path, "body model"), source=str(path))


def default_model() -> BodyModel:
    """The default adult: 17 parts, three metaballs each, from ``human.toml``."""
    return model_from_dict(default_human(), source="human.toml")
