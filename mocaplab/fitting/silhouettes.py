"""Silhouettes: the model's outline against the person's outline in the images.

The paper's introduction: "silhouette information can easily be integrated
into our extensible least squares framework" (section 1).  Every point of the
person's outline in an image (the boundary of the background-subtraction
mask) is a ray from the camera centre that grazes the body: along it the
body is nowhere inside and touches the surface once.  For the implicit
surface ``F = T`` of eq. 5 that reads

    max_t F_p(o + t d) = T

for the part p whose surface the ray grazes, with ``F_p`` that part's field,
as for the attractors (eq. 15): the body is fitted as the union of its parts'
surfaces, and the outline of that union is what a ray sees.  As for the
attractors (:func:`observations.attractor_residuals`) the residual is written
in the logarithm and divided by ``|grad ln F_p|`` at the maximum, so it is
the ray's first-order distance from the part's surface in metres: negative
when the ray misses the part (the model is too thin or misplaced there: it is
pulled out to the outline), positive when the ray cuts it (too fat: pushed
in).  Divided by the outline's a-priori precision at the
point's depth (``sigma_px`` pixels) it is weighted by eq. 12 like every other
observation.

The Jacobian follows from the envelope theorem: the derivative of a maximum
over t with respect to the unknowns is the partial derivative at the
maximiser, ``d/dS max_t F(o + t d; S) = dF/dS (X*)``, since ``dF/dt = 0``
there.  So each evaluation finds every ray's maximiser X* (in closed form
along the ray, :func:`ray_maxima`) and differentiates the field at X* as for
an attractor there.

Each ray is assigned to the part whose surface comes nearest it, redone
every round like the attractors' segmentation.  Rays farther than the
outlier distance from every part (a shadow, an object carried, a mask error,
or a limb the model has not found yet) and rays that pass near two parts at
different depths are left out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

from ..camera import Camera
from ..compiled import FASTMATH
from ..errors import ConfigError, ShapeError, check_array
from .observations import FIELD_FLOOR, Pose, frozen_array, log_gradient

__all__ = ["MaskDistances", "Silhouettes", "centre_columns", "line_exponents", "mask_distances",
           "mask_residuals", "outline_points", "ray_maxima", "segment_rays", "silhouette_residuals",
           "silhouettes_from_masks"]

# Newton steps along a ray (each at most 5 cm), from the peak of each primitive of its part.
NEWTON = 8
# Two maxima along a ray this far apart (metres) are two surfaces; a ray that passes
# within AMBIGUOUS metres as near two such surfaces is ambiguous.
SEPARATE = 0.06
AMBIGUOUS = 0.015


@dataclass(frozen=True)
class Silhouettes:
    """Rays through the person's outline in one frame's images.

    Parameters
    ----------
    origin : array_like, shape (N, 3)
        Each ray's camera centre.
    direction : array_like, shape (N, 3)
        Unit directions.
    scale : array_like, shape (N,)
        Metres per pixel per metre of depth along the ray (1 / focal length
        in pixels): the outline's precision at depth t is ``sigma_px * t * scale``.
    camera : array_like of int, shape (N,)
        Which camera each ray comes from (for the reports).
    sigma_px : float
        A-priori standard deviation of the outline, pixels.
    part : array_like of int, shape (N,), optional
        The part each ray grazes (-1: assigned by the fit's segmentation).
    gradient : array_like, shape (N,), optional
        ``|grad ln F_part|`` at each ray's maximum, held while a solve runs.
    depth : array_like, shape (N,), optional
        The maximum's distance along the ray (metres), held while a solve
        runs (it sets the ray's sigma in metres).
    """

    origin: np.ndarray
    direction: np.ndarray
    scale: np.ndarray
    camera: np.ndarray
    sigma_px: float = 1.0
    part: np.ndarray | None = None
    gradient: np.ndarray | None = None
    depth: np.ndarray | None = None

    def __post_init__(self):
        o = check_array("Silhouettes.origin", self.origin, ("N", 3), finite=True)
        n = len(o)
        d = check_array("Silhouettes.direction", self.direction, (n, 3), finite=True)
        norm = np.linalg.norm(d, axis=1)
        if n and not np.allclose(norm, 1.0, atol=1e-6):
            raise ShapeError("Silhouettes.direction: expected unit vectors")
        s = check_array("Silhouettes.scale", self.scale, (n,), finite=True)
        if np.any(s <= 0):
            raise ShapeError("Silhouettes.scale: expected positive values")
        cam = np.asarray(self.camera, dtype=np.int64)
        if cam.shape != (n,):
            raise ShapeError(f"Silhouettes.camera: expected shape ({n},), got {cam.shape}")
        if not (np.isfinite(self.sigma_px) and self.sigma_px > 0):
            raise ConfigError(f"Silhouettes.sigma_px: expected > 0 pixels, got {self.sigma_px}")
        part = np.full(n, -1) if self.part is None else np.asarray(self.part)
        if part.shape != (n,):
            raise ShapeError(f"Silhouettes.part: expected shape ({n},), got {part.shape}")
        for name, v in (("origin", o), ("direction", d), ("scale", s)):
            object.__setattr__(self, name, frozen_array(v))
        object.__setattr__(self, "camera", frozen_array(cam, np.int64))
        object.__setattr__(self, "part", frozen_array(part, np.int64))
        if self.gradient is not None:
            g = np.asarray(self.gradient, dtype=np.float64)
            if g.shape != (n,) or not np.all(np.isfinite(g) & (g > 0)):
                raise ShapeError(f"Silhouettes.gradient: expected ({n},) positive values")
            object.__setattr__(self, "gradient", frozen_array(g))
        if self.depth is not None:
            t = np.asarray(self.depth, dtype=np.float64)
            if t.shape != (n,) or not np.all(np.isfinite(t) & (t > 0)):
                raise ShapeError(f"Silhouettes.depth: expected ({n},) positive values")
            object.__setattr__(self, "depth", frozen_array(t))

    def __len__(self) -> int:
        return len(self.origin)

    def with_parts(self, part, gradient=None, depth=None) -> Silhouettes:
        return Silhouettes(self.origin, self.direction, self.scale, self.camera, self.sigma_px,
                           part, gradient, depth)

    def subset(self, index) -> Silhouettes:
        index = np.asarray(index)
        return Silhouettes(self.origin[index], self.direction[index], self.scale[index],
                           self.camera[index], self.sigma_px, self.part[index],
                           None if self.gradient is None else self.gradient[index],
                           None if self.depth is None else self.depth[index])


def outline_points(mask, *, spacing_px: float = 8.0, min_length_px: float = 60.0,
                   border_px: float = 3.0, smooth_px: float = 0.8) -> np.ndarray:
    """Points along the outline of a mask, every ``spacing_px`` of arc length, (K, 2) as x, y.

    The outline is the 0.5 level of the mask blurred by ``smooth_px`` (a
    sub-pixel boundary between the mask's pixels and the background's).
    Outlines shorter than ``min_length_px`` (specks, holes) and points within
    ``border_px`` of the image border (where the image cut the person, not the
    outline) are left out.
    """
    from scipy.ndimage import gaussian_filter
    from skimage.measure import find_contours

    m = np.asarray(mask)
    if m.ndim != 2:
        raise ShapeError(f"mask: expected a 2-D array, got shape {m.shape}")
    H, W = m.shape
    soft = gaussian_filter(m.astype(np.float64), smooth_px) if smooth_px > 0 else m.astype(float)
    out = []
    for c in find_contours(np.pad(soft, 1), 0.5):
        rc = c - 1.0                                           # undo the pad
        seg = np.linalg.norm(np.diff(rc, axis=0), axis=1)
        length = float(seg.sum())
        if length < min_length_px:
            continue
        s = np.concatenate([[0.0], np.cumsum(seg)])
        at = np.arange(0.5 * spacing_px, length, spacing_px)
        xy = np.stack([np.interp(at, s, rc[:, 1]), np.interp(at, s, rc[:, 0])], axis=1)
        inside = ((xy[:, 0] >= border_px) & (xy[:, 0] <= W - 1 - border_px)
                  & (xy[:, 1] >= border_px) & (xy[:, 1] <= H - 1 - border_px))
        out.append(xy[inside])
    return np.concatenate(out) if out else np.zeros((0, 2))


def silhouettes_from_masks(cameras: Sequence[Camera], masks: Sequence, *, sigma_px: float = 1.0,
                           spacing_px: float = 8.0, min_length_px: float = 60.0) -> Silhouettes:
    """The outline rays of one frame: every camera's mask outline (:func:`outline_points`)
    back-projected from its centre.

    Parameters
    ----------
    cameras : sequence of Camera, length C
        In the masks' pixel coordinates and the fit's world frame.
    masks : sequence of bool arrays (H, W), length C
        The person in each camera (None: that camera gives no rays).
    """
    if len(masks) != len(cameras):
        raise ShapeError(f"masks: expected one per camera ({len(cameras)}), got {len(masks)}")
    O, D, S, C = [], [], [], []
    for i, (cam, mask) in enumerate(zip(cameras, masks, strict=True)):
        if mask is None:
            continue
        if np.shape(mask) != (cam.height, cam.width):
            raise ShapeError(f"masks[{i}]: expected the camera's image shape "
                             f"({cam.height}, {cam.width}), got {np.shape(mask)}")
        xy = outline_points(mask, spacing_px=spacing_px, min_length_px=min_length_px)
        if not len(xy):
            continue
        xn = cam.pixel_to_normalized(xy)
        d = np.concatenate([xn, np.ones((len(xn), 1))], axis=1) @ cam.R   # R^T (xn, yn, 1)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        fx, fy = cam.K[0, 0], cam.K[1, 1]
        # metres per pixel per metre of depth, for an outline displaced across its ray:
        # the geometric mean of the two focal lengths (fields halve fy)
        O.append(np.repeat(cam.centre[None], len(xy), axis=0))
        D.append(d)
        S.append(np.full(len(xy), 1.0 / np.sqrt(fx * fy)))
        C.append(np.full(len(xy), i))
    if not O:
        return Silhouettes(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, int),
                           sigma_px)
    return Silhouettes(np.concatenate(O), np.concatenate(D), np.concatenate(S),
                       np.concatenate(C), sigma_px)


def line_exponents(pose: Pose, origin, direction, prim=None):
    """The primitives' exponents along lines ``X = o + t d``, as quadratics in t.

    A primitive's field is ``w exp(-2 |u|^2)`` with ``u = R^T (X - c) / L``
    (eq. 7-8); along the line ``u = a + t b``, so ``|u|^2 = A t^2 + B t + C``
    with ``A = |b|^2``, ``B = 2 a.b``, ``C = |a|^2``.

    ``origin`` and ``direction`` are (N, 3); ``prim`` (N, K) names the
    primitives of each line (None: all M of the body for every line).
    Returns A, B, C, each (N, K) (or (N, M)), and the log weights (N, K) (or (M,)).
    """
    balls = pose.balls
    Rw, cw = balls.world(pose.T)
    L = np.asarray(balls.radii, dtype=np.float64)
    logw = np.log(np.asarray(balls.weight, dtype=np.float64))
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    if prim is None:
        # every line against every primitive: one (N, 3) x (3, 3M) product for each of o, d
        n, m = len(o), len(L)
        Rf = Rw.transpose(1, 0, 2).reshape(3, 3 * m)        # columns R_m[:, i], by (m, i)
        a = ((o @ Rf).reshape(n, m, 3) - np.einsum("mj,mji->mi", cw, Rw)) / L
        b = (d @ Rf).reshape(n, m, 3) / L
    else:
        Rw, cw, L, logw = Rw[prim], cw[prim], L[prim], logw[prim]
        a = np.matmul((o[:, None] - cw)[..., None, :], Rw)[..., 0, :] / L
        b = np.matmul(np.broadcast_to(d[:, None], cw.shape)[..., None, :], Rw)[..., 0, :] / L
    return (np.maximum(np.sum(b * b, -1), 1e-12), 2.0 * np.sum(a * b, -1), np.sum(a * a, -1),
            logw)


def _ray_quadratics(pose: Pose, rays: Silhouettes, parts: np.ndarray):
    """:func:`line_exponents` of each ray's part's primitives: A, B, C and the log weights,
    each (N, K) for the K primitives of the part with the most (padded with log weight
    -inf)."""
    balls = pose.balls
    P = len(pose.T)
    members = [np.nonzero(balls.part == p)[0] for p in range(P)]
    K = max(len(m) for m in members)
    idx = np.zeros((P, K), np.int64)
    pad = np.zeros((P, K), bool)
    for p, m in enumerate(members):
        idx[p, :len(m)] = m
        pad[p, len(m):] = True
    A, B, C, logw = line_exponents(pose, rays.origin, rays.direction, idx[parts])
    return A, B, C, np.where(pad[parts], -np.inf, logw)


@numba.njit(cache=True, fastmath=FASTMATH)
def _newton_maxima(A, B, C, logw, iters):
    """Newton's method on ``d ln F / dt = 0`` along every ray from each of its K starts.

    ``ln F(t) = ln sum_k exp(-2 (A_k t^2 + B_k t + C_k) + logw_k)`` (the primitives'
    exponents along the ray, :func:`line_exponents`), summed with the largest term
    factored out; each step ``-g1 / g2`` is taken where the second derivative is negative
    (a maximum ahead), clipped to 5 cm.  A, B, C, logw (N, K); the starts are each
    primitive's own peak ``-B / 2A``.  Returns t (N, K) and ``ln F`` there (N, K).
    Per step and ray the K exponents are computed once, then their largest and the sums
    (the tests hold the array form it replaces).
    """
    N, K = A.shape
    t_out = np.empty((N, K))
    v_out = np.empty((N, K))
    e = np.empty(K)
    for n in range(N):
        for j in range(K):
            t = -B[n, j] / (2.0 * A[n, j])
            v = 0.0
            for it in range(iters + 1):
                top = -np.inf
                for k in range(K):
                    e[k] = -2.0 * ((A[n, k] * t + B[n, k]) * t + C[n, k]) + logw[n, k]
                    if e[k] > top:
                        top = e[k]
                F = 0.0
                F1 = 0.0
                F2 = 0.0
                for k in range(K):
                    w = np.exp(e[k] - top)
                    dq = 2.0 * A[n, k] * t + B[n, k]
                    F += w
                    F1 += w * (-2.0 * dq)
                    F2 += w * (4.0 * dq * dq - 4.0 * A[n, k])
                if it == iters:
                    v = np.log(F) + top
                    break
                g1 = F1 / F
                g2 = F2 / F - g1 * g1
                step = -g1 / g2 if g2 < 0 else 0.0
                t += min(max(step, -0.05), 0.05)
            t_out[n, j] = t
            v_out[n, j] = v
    return t_out, v_out


def ray_maxima(pose: Pose, rays: Silhouettes, parts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where along each ray its part's field is largest: the parameter t (N,), the point
    X* (N, 3) and ``ln F_part`` there (N,).

    Along a ray every primitive's exponent is a quadratic in t
    (:func:`_ray_quadratics`), so ``ln F_p(t)`` and its derivatives are in
    closed form: Newton's method on ``d ln F_p / dt = 0`` from the peak of
    each of the part's primitives, the best kept.  The maximiser is found to
    rounding, so the envelope theorem's Jacobian is exact.
    """
    parts = np.asarray(parts, dtype=np.int64)
    n = len(parts)
    if not n:
        return np.zeros(0), np.zeros((0, 3)), np.zeros(0)
    A, B, C, logw = _ray_quadratics(pose, rays, parts)
    t, v = _newton_maxima(*(np.ascontiguousarray(a, dtype=np.float64) for a in (A, B, C, logw)),
                          NEWTON)
    v = np.where(np.isfinite(logw), v, -np.inf)                # padding starts
    rows = np.arange(n)
    best = np.argmax(v, axis=1)
    tb = np.maximum(t[rows, best], 1e-3)
    return tb, rays.origin + tb[:, None] * rays.direction, v[rows, best]


def segment_rays(pose: Pose, rays: Silhouettes, *, outlier: float):
    """Each ray's part, its signed distance from that part's surface, and ``|grad ln F|``
    and the depth at the field's maximum along it (held for the next solve).

    An outline ray grazes the person and passes through no part of them: the pixel next to
    the outline, outward, sees the background.  So the ray's part is the one it passes
    deepest into (the signed distance ``ln(T / max_t F_p) / |grad ln F_p|`` is negative
    inside a part), which its residual pushes out; where it passes through none, the
    nearest, which its residual pulls in until it touches.

    Part -1 marks the rays left out: farther than ``outlier`` metres from (or deeper than
    it inside) every part's surface, and ambiguous rays that pass through no part but
    about as near (within ``AMBIGUOUS`` metres) another part's surface at a place at least
    ``SEPARATE`` apart along the ray (in front of one limb and behind another): an outline
    says nothing about depth, so such a ray could pull the wrong limb (a hidden arm onto
    the outline of the arm in front of it).  A ray through a part is never ambiguous.
    """
    n = len(rays)
    if not n:
        z = np.zeros(0)
        return np.zeros(0, np.int64), z, z, z
    P = len(pose.model.skeleton.parts)
    every = np.tile(np.arange(P), n)
    rep = Silhouettes(np.repeat(rays.origin, P, 0), np.repeat(rays.direction, P, 0),
                      np.repeat(rays.scale, P), np.repeat(rays.camera, P), rays.sigma_px)
    t, X, _ = ray_maxima(pose, rep, every)
    F, g = pose.part_fields(X, every)
    norm = log_gradient(F, g)
    signed = (np.log(pose.model.threshold / np.maximum(F, FIELD_FLOOR)) / norm).reshape(n, P)
    t = t.reshape(n, P)
    part = np.argmin(signed, axis=1)
    rows = np.arange(n)
    d = signed[rows, part]
    apart = np.abs(t - t[rows, part][:, None]) > SEPARATE
    ambiguous = (d >= 0) & ((signed <= d[:, None] + AMBIGUOUS) & apart).any(axis=1)
    pick = rows * P + part
    part[~(np.abs(d) <= outlier) | ambiguous] = -1
    return part, d, norm[pick], t[rows, np.maximum(part, 0)]


def silhouette_residuals(pose: Pose, obs: Silhouettes, model_sigma: float, want_body: bool):
    """Every assigned ray's distance from its part's surface over its sigma (see the module).

    Returns residuals (n,), the Jacobian (n, n_columns) by the envelope theorem, and the
    rays' indices; rays of part -1 give no rows.  With the gradient norm and the depth held
    (:attr:`Silhouettes.gradient`, :attr:`Silhouettes.depth`, set by every segmentation)
    the Jacobian is exact.
    """
    idx = np.nonzero(obs.part >= 0)[0]
    if not len(idx):
        return np.zeros(0), np.zeros((0, pose.n_columns)), idx
    sub = obs.subset(idx)
    t, X, _ = ray_maxima(pose, sub, sub.part)
    F, g, J = pose.field_columns(np.ascontiguousarray(X), sub.part, want_body)
    F = np.maximum(F, FIELD_FLOOR)
    gn = log_gradient(F, g) if sub.gradient is None else sub.gradient
    depth = t if sub.depth is None else sub.depth
    sigma = np.sqrt((obs.sigma_px * depth * sub.scale) ** 2 + model_sigma**2)
    s = sigma * gn
    return np.log(F / pose.model.threshold) / s, J / (F * s)[:, None], idx


@dataclass(frozen=True)
class MaskDistances:
    """The other half of the silhouette: the model must lie inside the person's masks.

    The outline rays (:class:`Silhouettes`) hold the model's outline where the
    person's is, but a part that has wandered wholly outside the person's
    silhouette in some view (a limb hidden from every camera, carried off by
    its priors) crosses no outline ray there.  So every primitive's centre,
    projected into every camera, must fall inside the mask: its residual is
    the distance (pixels) from the projection to the nearest mask pixel, over
    ``sigma_px``, zero inside.  Hidden parts are inside the silhouettes too (a
    silhouette is the union of everything in front of the background), so
    this holds for parts the cameras do not see.

    Parameters
    ----------
    cameras : sequence of Camera, length C
    distance : sequence of ndarray (H, W), length C
        Per camera, the distance (pixels) of every pixel from the mask (0 on
        the mask), e.g. :func:`mask_distances`; None for a camera without a mask.
    sigma_px : float
    """

    cameras: tuple
    distance: tuple
    sigma_px: float = 1.5

    def __post_init__(self):
        cams, dist = tuple(self.cameras), tuple(self.distance)
        if len(cams) != len(dist):
            raise ShapeError(f"MaskDistances.distance: expected one per camera ({len(cams)}), "
                             f"got {len(dist)}")
        for i, (cam, d) in enumerate(zip(cams, dist, strict=True)):
            if d is not None and np.shape(d) != (cam.height, cam.width):
                raise ShapeError(f"MaskDistances.distance[{i}]: expected the camera's image "
                                 f"shape ({cam.height}, {cam.width}), got {np.shape(d)}")
        if not (np.isfinite(self.sigma_px) and self.sigma_px > 0):
            raise ConfigError(f"MaskDistances.sigma_px: expected > 0 pixels, got {self.sigma_px}")
        object.__setattr__(self, "cameras", cams)
        object.__setattr__(self, "distance", dist)


def mask_distances(cameras: Sequence[Camera], masks: Sequence, *, sigma_px: float = 1.5
                   ) -> MaskDistances:
    """:class:`MaskDistances` from the person's masks (one per camera; None: none)."""
    from scipy.ndimage import distance_transform_edt

    if len(masks) != len(cameras):
        raise ShapeError(f"masks: expected one per camera ({len(cameras)}), got {len(masks)}")
    out = []
    for m in masks:
        if m is None or not np.any(m):
            out.append(None)
            continue
        out.append(distance_transform_edt(~np.asarray(m, bool)).astype(np.float32))
    return MaskDistances(tuple(cameras), tuple(out), sigma_px)


def _bilinear(img: np.ndarray, xy: np.ndarray):
    """Bilinear value (N,) and gradient (N, 2) of an image at (x, y) points, clamped to it."""
    H, W = img.shape
    x = np.clip(xy[:, 0], 0, W - 1.000001)
    y = np.clip(xy[:, 1], 0, H - 1.000001)
    x0 = np.floor(x).astype(int)
    y0 = np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    a, b = img[y0, x0], img[y0, x0 + 1]
    c, d = img[y0 + 1, x0], img[y0 + 1, x0 + 1]
    v = (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy
    gx = (b - a) * (1 - fy) + (d - c) * fy
    gy = (c - a) * (1 - fx) + (d - b) * fx
    return v.astype(np.float64), np.stack([gx, gy], axis=1).astype(np.float64)


def centre_columns(pose: Pose):
    """Every primitive's centre in the world (M, 3) and ``dX/d`` every column (M, 3, n): the
    centres ride on their parts, and move along their bones with the part's length
    coefficient (``at * s * bone``, :meth:`BodyModel.metaballs`)."""
    m = pose.model
    balls = pose.balls
    bones = np.array([p.bone for p in m.skeleton.parts])[balls.part]
    along = m.at[:, None] * bones                      # d centre / d s, in the part's frame
    X, J = pose.point_columns(balls.part, balls.centre)
    J[np.arange(len(balls)), :, pose.D + balls.part] += np.einsum(
        "mij,mj->mi", pose.T[balls.part, :3, :3], along)
    return X, J


def mask_residuals(pose: Pose, obs: MaskDistances):
    """Every primitive centre's distance outside each camera's mask over ``sigma_px``
    (0 inside, where the Jacobian row is 0 too): (C M,), (C M, n)."""
    X, JX = centre_columns(pose)
    rs, Js = [], []
    for cam, dist in zip(obs.cameras, obs.distance, strict=True):
        if dist is None:
            continue
        xy, Jc = cam.project_with_jacobian(X)
        v, g = _bilinear(dist, np.nan_to_num(xy, nan=-1.0))
        ok = np.isfinite(xy).all(axis=1) & cam.in_image(np.nan_to_num(xy, nan=-1.0))
        v = np.where(ok, v, 0.0)
        g = np.where(ok[:, None] & (v[:, None] > 0), g, 0.0)
        rs.append(v / obs.sigma_px)
        Js.append(np.einsum("ni,nij,njk->nk", g, Jc, JX) / obs.sigma_px)
    if not rs:
        return np.zeros(0), np.zeros((0, pose.n_columns))
    return np.concatenate(rs), np.concatenate(Js)
