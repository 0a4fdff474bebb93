"""Typed observations of the body model: residual, analytic Jacobian, a-priori sigma (section 4).

Each type writes observation equations ``f_i(S) = obs_i - e_i`` (eq. 9, 11)
for one frame.  Residuals are returned already divided by their a-priori
standard deviation, ``v_i / sigma_i``, so that summing their squares over all
types is the joint minimum of eq. 13 with the weights of eq. 12
(``p_i = sigma0^2 / sigma_i^2`` with ``sigma0 = 1``): quantities of different
units (metres, pixels, radians) combine.  Jacobians are with respect to the
frame's named quantities in the order of :func:`layout.frame_columns`:
the D DoFs, the P length coefficients, the S shape parameters, the 3M
radius factors.

Types
-----
:class:`Attractors`
    3-D points on the body's surface (the stereo data of section 4.3, or the
    tracked points of a frame), each assigned to a body part, pulling that
    part's implicit surface through it (eq. 14-15).
:class:`Attached`
    Points carried by a part (tracking, section 4.2): a point's coordinates
    in its part's frame, from a frame where the model was fitted, posed in
    this frame must fall on where it was tracked to.
:class:`Joints3D`
    3-D positions of joints (triangulated clicks, tracked key points).
:class:`Joints2D`
    Joint positions clicked in the images: reprojection residuals in pixels.
:class:`~mocaplab.fitting.silhouettes.Silhouettes`
    Rays through the person's outline in the images, grazing the model's
    surface (:mod:`mocaplab.fitting.silhouettes`).
Priors (:func:`prior_residuals`)
    Soft joint limits, a pose to stay near (temporal smoothness, a rest
    pose), and the body's shape and lengths near their initial values.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..body.metaballs import field_derivatives
from ..body.model import BodyModel
from ..camera import Camera
from ..errors import ConfigError, ShapeError, check_array

__all__ = ["Attached", "Attractors", "FrameObservations", "Joints2D", "Joints3D", "Pose",
           "prior_residuals"]


def frozen_array(a, dtype=np.float64) -> np.ndarray:
    """A read-only copy of ``a`` (the observations' arrays cannot change after checking)."""
    a = np.array(a, dtype=dtype)
    a.setflags(write=False)
    return a


def _sigma(name: str, sigma, n: int) -> np.ndarray:
    s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (n,)).copy()
    if not np.all(np.isfinite(s) & (s > 0)):
        raise ConfigError(f"{name}: expected positive a-priori standard deviations")
    return s


@dataclass(frozen=True)
class Attractors:
    """3-D surface points of one frame (metres), each pulling its part's surface (eq. 15).

    Parameters
    ----------
    xyz : array_like, shape (N, 3)
    sigma : float or array_like, shape (N,)
        A-priori standard deviation of each point along the surface normal
        (metres), e.g. from the matcher's propagated covariance.  The fit adds
        the model's own error (``FitConfig.model_sigma``) in quadrature.
    part : array_like of int, shape (N,), optional
        Body part of each point; -1 (the default) lets the segmentation assign
        it (section 3.3: to the nearest part, redone during the fit).
    gradient : array_like, shape (N,), optional
        ``|grad F_part|`` at each point, held fixed while a solve runs so that
        the residual is an exact function of the unknowns (the fit sets it at
        every segmentation); None: taken at the current state.
    """

    xyz: np.ndarray
    sigma: np.ndarray
    part: np.ndarray | None = None
    gradient: np.ndarray | None = None

    def __post_init__(self):
        X = check_array("Attractors.xyz", self.xyz, ("N", 3), finite=True)
        object.__setattr__(self, "xyz", frozen_array(X))
        object.__setattr__(self, "sigma", frozen_array(_sigma("Attractors.sigma", self.sigma, len(X))))
        part = np.full(len(X), -1) if self.part is None else np.asarray(self.part)
        if part.shape != (len(X),):
            raise ShapeError(f"Attractors.part: expected shape ({len(X)},), got {part.shape}")
        object.__setattr__(self, "part", frozen_array(part, np.int64))
        if self.gradient is not None:
            g = np.asarray(self.gradient, dtype=np.float64)
            if g.shape != (len(X),) or not np.all(np.isfinite(g) & (g > 0)):
                raise ShapeError(f"Attractors.gradient: expected ({len(X)},) positive values")
            object.__setattr__(self, "gradient", frozen_array(g))

    def __len__(self) -> int:
        return len(self.xyz)

    def with_parts(self, part, gradient=None) -> Attractors:
        return Attractors(self.xyz, self.sigma, part, gradient)


@dataclass(frozen=True)
class Attached:
    """Points carried rigidly by their parts, observed in this frame (tracking, section 4.2).

    Parameters
    ----------
    local : array_like, shape (Q, 3)
        Each point in its part's frame (metres), e.g. from the fitted model
        of the frame the point was first measured in.
    part : array_like of int, shape (Q,)
    xyz : array_like, shape (Q, 3)
        Where the point was tracked to in this frame.
    sigma : float or array_like, shape (Q,)
        A-priori standard deviation of each coordinate (metres): the tracked
        position's and the point's motion relative to its part's bone (skin
        and clothing slide over it).
    """

    local: np.ndarray
    part: np.ndarray
    xyz: np.ndarray
    sigma: np.ndarray

    def __post_init__(self):
        L = check_array("Attached.local", self.local, ("Q", 3), finite=True)
        X = check_array("Attached.xyz", self.xyz, (len(L), 3), finite=True)
        part = np.asarray(self.part, dtype=np.int64)
        if part.shape != (len(L),):
            raise ShapeError(f"Attached.part: expected shape ({len(L)},), got {part.shape}")
        for name, v in (("local", L), ("xyz", X), ("part", part),
                        ("sigma", _sigma("Attached.sigma", self.sigma, len(L)))):
            object.__setattr__(self, name, frozen_array(v, v.dtype))

    def __len__(self) -> int:
        return len(self.local)


@dataclass(frozen=True)
class Joints3D:
    """3-D positions of the joints at the proximal end of the named parts.

    Parameters
    ----------
    parts : sequence of str, length K
        Part names; the joint is the part's origin (a thigh's is the hip).
    xyz : array_like, shape (K, 3)
        NaN rows are ignored.
    sigma : float or array_like, shape (K,), optional
        Metres, the same in every direction (give this or ``weight``).
    weight : array_like, shape (K, 3, 3), optional
        Instead of ``sigma``: the square root of each joint's information
        matrix (per metre), ``W^T W = C^-1``.  The residual is
        ``W (model - observed)``, so a direction that ``W`` leaves out (a
        zero row: the axis of a hinge, along which a functional joint centre
        is not measured) is not pulled at all.
    """

    parts: tuple[str, ...]
    xyz: np.ndarray
    sigma: np.ndarray | None = None
    weight: np.ndarray | None = None

    def __post_init__(self):
        parts = tuple(str(p) for p in self.parts)
        X = check_array("Joints3D.xyz", self.xyz, (len(parts), 3))
        object.__setattr__(self, "parts", parts)
        object.__setattr__(self, "xyz", frozen_array(X))
        if (self.sigma is None) == (self.weight is None):
            raise ConfigError("Joints3D: expected either sigma or weight")
        if self.weight is not None:
            W = check_array("Joints3D.weight", self.weight, (len(parts), 3, 3), finite=True)
            object.__setattr__(self, "weight", frozen_array(W))
        else:
            object.__setattr__(self, "sigma",
                               frozen_array(_sigma("Joints3D.sigma", self.sigma, len(parts))))

    def whitening(self) -> np.ndarray:
        """(K, 3, 3): ``weight``, or ``I / sigma``."""
        if self.weight is not None:
            return self.weight
        return np.eye(3)[None] / self.sigma[:, None, None]


@dataclass(frozen=True)
class Joints2D:
    """Joint positions clicked in the images (pixels), per camera.

    Parameters
    ----------
    cameras : sequence of Camera, length C
        In the coordinates of the clicked images (the fields of interlaced video).
    parts : sequence of str, length K
    xy : array_like, shape (C, K, 2)
        NaN where not clicked.
    sigma_px : float
        A-priori standard deviation of a click, pixels.
    """

    cameras: tuple[Camera, ...]
    parts: tuple[str, ...]
    xy: np.ndarray
    sigma_px: float = 5.0

    def __post_init__(self):
        cams = tuple(self.cameras)
        parts = tuple(str(p) for p in self.parts)
        xy = check_array("Joints2D.xy", self.xy, (len(cams), len(parts), 2))
        if not (np.isfinite(self.sigma_px) and self.sigma_px > 0):
            raise ConfigError(f"Joints2D.sigma_px: expected > 0 pixels, got {self.sigma_px}")
        object.__setattr__(self, "cameras", cams)
        object.__setattr__(self, "parts", parts)
        object.__setattr__(self, "xy", frozen_array(xy))


@dataclass(frozen=True)
class FrameObservations:
    """Everything observed of the body in one frame; any of them may be None.

    ``reference`` is a pose (D,) the frame should stay near (a prediction
    from its neighbours, or the tracking's), weighted by
    ``FitConfig.smooth_sigma``, or by ``reference_sigma`` (D,) where given: a
    sigma per DoF (radians or metres; inf leaves a DoF free), e.g. tighter
    for the DoFs of a limb the frame does not see
    (:mod:`mocaplab.fitting.sequence`).
    ``silhouettes`` (outline rays) and
    ``inside`` (the masks' distance maps) are
    :class:`~mocaplab.fitting.silhouettes.Silhouettes` and
    :class:`~mocaplab.fitting.silhouettes.MaskDistances`.
    """

    attractors: Attractors | None = None
    attached: Attached | None = None
    joints: Joints3D | None = None
    clicks: Joints2D | None = None
    reference: np.ndarray | None = None
    silhouettes: object | None = None     # silhouettes.Silhouettes
    inside: object | None = None          # silhouettes.MaskDistances
    reference_sigma: np.ndarray | None = None

    def __post_init__(self):
        if self.reference_sigma is not None:
            if self.reference is None:
                raise ConfigError("FrameObservations.reference_sigma: given without a reference")
            s = np.asarray(self.reference_sigma, dtype=np.float64)
            if s.shape != np.shape(self.reference) or not np.all(s > 0):
                raise ConfigError(f"FrameObservations.reference_sigma: expected "
                                  f"{np.shape(self.reference)} positive sigmas (inf: no prior "
                                  f"on that DoF), got shape {s.shape}")
            object.__setattr__(self, "reference_sigma", frozen_array(s))


#: Smallest ``|grad ln F|`` (per metre) the attractor residual divides by.
GRADIENT_FLOOR = 5.0
#: Smallest field value taken (``exp(-2 d)`` underflows some 1.3 m from a 10 cm primitive).
FIELD_FLOOR = 1e-200


class Pose:
    """The model posed in one frame: transforms and radii shared by every observation."""

    def __init__(self, model: BodyModel, theta, scales, shape, radius_factors):
        self.model = model
        sk = model.skeleton
        self.theta = np.asarray(theta, dtype=np.float64)
        self.scales = np.asarray(scales, dtype=np.float64)
        self.shape = np.asarray(shape, dtype=np.float64)
        self.factors = np.asarray(radius_factors, dtype=np.float64)
        self.shaped = model.shaped_radii(self.scales, self.shape)
        self.radii = self.shaped * self.factors
        self.balls = model.metaballs(self.scales, self.shape, self.radii)
        self.W = sk.forward(self.theta, self.scales)
        self._part_nodes = np.array([p.node for p in sk.parts])
        self.T = self.W[self._part_nodes]
        D, P, S, M = sk.n_dofs, len(sk.parts), model.n_shape, len(model)
        self.n_columns = D + P + S + 3 * M
        self.D, self.P, self.S, self.M = D, P, S, M

    def part_field(self, X, p: int):
        """Field of part p's primitives at X (N, 3): value and spatial gradient."""
        fd = field_derivatives(self.balls, X, self.T, parts=[p])
        return fd.value, fd.gradient

    def part_fields(self, X, parts):
        """Each point's own part's field at X (N, 3): value (N,) and gradient (N, 3)."""
        fj = self.model.field_jacobian(np.ascontiguousarray(X), self.theta, self.scales,
                                       self.shape, point_parts=parts, radii=self.radii,
                                       radius_derivatives=False, transforms=self.W)
        return fj.value, fj.gradient

    def body_field(self, X):
        """The whole body's field at X (N, 3), every part's primitives: value and gradient."""
        fj = self.model.field_jacobian(np.ascontiguousarray(X), self.theta, self.scales,
                                       self.shape, radii=self.radii, radius_derivatives=False,
                                       transforms=self.W)
        return fj.value, fj.gradient

    def field_columns(self, X, parts, want_body: bool):
        """Each point's own part's field at X (N, 3) (with ``parts`` None, the whole body's):
        F (N,), ``dF/dX`` (N, 3) and ``dF/d`` every column (N, n_columns)."""
        m = self.model
        fj = m.field_jacobian(X, self.theta, self.scales, self.shape, point_parts=parts,
                              radii=self.radii, radius_derivatives=want_body,
                              scale_derivatives=want_body, transforms=self.W)
        J = np.zeros((len(X), self.n_columns))
        D, P, S = self.D, self.P, self.S
        J[:, :D] = fj.theta
        if want_body:
            J[:, D:D + P] = fj.scales
            dL = fj.radii * self.radii[None]          # dF/d(log L): every factor is multiplicative
            so = m.shape_of
            for k in range(S):
                sel = so == k
                J[:, D + P + k] = dL[:, sel].sum(axis=1) / self.shape[k]
            J[:, D + P + S:] = (dL / self.factors[None]).reshape(len(X), -1)
        return fj.value, fj.gradient, J

    def point_columns(self, parts, local):
        """World positions of part-local points (N, 3), each on its part ``parts`` (N,) (or one
        part for all), and ``dX/d`` every column (N, 3, n_columns)."""
        sk = self.model.skeleton
        local = np.asarray(local, dtype=np.float64)
        nodes = self._part_nodes[np.broadcast_to(np.asarray(parts, dtype=np.int64), len(local))]
        X, Jt, Js = sk.points_jacobian(self.theta, nodes, local, self.scales, transforms=self.W)
        J = np.zeros((len(X), 3, self.n_columns))
        J[:, :, :self.D] = Jt
        J[:, :, self.D:self.D + self.P] = Js
        return X, J


def attractor_residuals(pose: Pose, obs: Attractors, model_sigma: float, want_body: bool):
    """Eq. 15 for every assigned attractor, as a distance: ``ln(F_part(P) / T) / |grad ln F_part|``.

    The paper writes the field's departure from the threshold, ``F - T``.
    We write the departure of its logarithm, which has the same zero set
    (the surface, eq. 5) but grows with the distance from it instead of
    saturating at ``-T`` outside (for one primitive ``ln F`` is quadratic in
    the distance from its centre), so that points still far from their part
    after a rough initialisation pull it; divided by the gradient of
    ``ln F`` it is the first-order distance of the point to the part's
    surface in metres (the Sampson distance of an implicit surface: Taubin,
    "Estimation of planar curves, surfaces and nonplanar space curves
    defined by implicit equations", PAMI 1991), so its a-priori sigma is the
    point's precision in metres and eq. 12 weighs it against the other
    types.  The gradient norm is held at its value of the last segmentation
    (``Attractors.gradient``) while a solve runs, so the Jacobian is exact:
    ``(dF/dS) / F`` divided by it; the fit refreshes it every round (without
    it the norm at the current state is used and the Jacobian leaves out its
    derivative, which vanishes only on the surface).

    Returns residuals (n,), Jacobian (n, n_columns) and the rows' point
    indices; points of part -1 (unassigned or outliers) give no rows.
    """
    idx = np.nonzero(obs.part >= 0)[0]
    if not len(idx):
        return np.zeros(0), np.zeros((0, pose.n_columns)), idx
    X = np.ascontiguousarray(obs.xyz[idx])
    F, g, J = pose.field_columns(X, obs.part[idx], want_body)
    F = np.maximum(F, FIELD_FLOOR)
    gn = log_gradient(F, g) if obs.gradient is None else obs.gradient[idx]
    s = np.sqrt(obs.sigma[idx] ** 2 + model_sigma**2) * gn
    return np.log(F / pose.model.threshold) / s, J / (F * s)[:, None], idx


def log_gradient(F, g) -> np.ndarray:
    """``|grad ln F| = |grad F| / F`` per point, floored at :data:`GRADIENT_FLOOR`."""
    return np.maximum(np.linalg.norm(g, axis=1) / np.maximum(F, FIELD_FLOOR), GRADIENT_FLOOR)


def attached_residuals(pose: Pose, obs: Attached):
    """Posed part-local points minus where they were tracked to, over sigma: (3Q,), (3Q, n)."""
    X, J = pose.point_columns(obs.part, obs.local)
    r = (X - obs.xyz) / obs.sigma[:, None]
    return r.ravel(), (J / obs.sigma[:, None, None]).reshape(-1, pose.n_columns)


def _joint_positions(pose: Pose, parts: Sequence[str]):
    sk = pose.model.skeleton
    return pose.point_columns([sk.part_index(name) for name in parts], np.zeros((len(parts), 3)))


def joint_residuals(pose: Pose, obs: Joints3D):
    """Model joints minus observed joints, whitened (``Joints3D.whitening``), finite rows."""
    X, J = _joint_positions(pose, obs.parts)
    ok = np.isfinite(obs.xyz).all(axis=1)
    W = obs.whitening()[ok]
    r = np.einsum("kij,kj->ki", W, (X - obs.xyz)[ok])
    return r.ravel(), np.einsum("kij,kjn->kin", W, J[ok]).reshape(-1, pose.n_columns)


def click_residuals(pose: Pose, obs: Joints2D):
    """Reprojected model joints minus the clicks, over ``sigma_px``, every camera."""
    X, J = _joint_positions(pose, obs.parts)
    rs, Js = [], []
    for c, cam in enumerate(obs.cameras):
        ok = np.isfinite(obs.xy[c]).all(axis=1)
        if not ok.any():
            continue
        xy, Jc = cam.project_with_jacobian(X[ok])
        good = np.isfinite(xy).all(axis=1)
        rs.append(((xy - obs.xy[c, ok]) / obs.sigma_px)[good].ravel())
        Js.append((np.einsum("nij,njk->nik", Jc, J[ok]) / obs.sigma_px)[good]
                  .reshape(-1, pose.n_columns))
    if not rs:
        return np.zeros(0), np.zeros((0, pose.n_columns))
    return np.concatenate(rs), np.concatenate(Js)


def prior_residuals(pose: Pose, *, limits, limit_sigma: float | None, reference=None,
                    smooth_sigma: tuple[float, float] | None = None, reference_sigma=None,
                    shape_sigma: float | None,
                    lengths=None, length_sigma: float | None, radius_sigma: float | None,
                    stiffness=None, proportion_sigma: float | None = None):
    """The priors of a frame, each over its own sigma; a sigma of None switches one off.

    - joint limits (D, 2): ``max(0, theta - upper) + min(0, theta - lower)``
      over ``limit_sigma`` (radians), so the pose may touch its limits but
      pays for passing them;
    - ``reference`` (D,): ``theta - reference`` over ``smooth_sigma`` =
      (radians for rotations, metres for translations), or over
      ``reference_sigma`` (D,) where given (also when ``smooth_sigma`` is None);
    - ``stiffness`` (DoF indices (K,), sigmas (K,)): those DoFs near their
      rest values, each over its sigma (a stiff articulation);
    - the shape parameters near 1 and the radius factors near 1 (a part
      seen by few points keeps the default adult's proportions), the
      length coefficients near ``lengths`` and (``proportion_sigma``) near
      their mean.
    """
    sk = pose.model.skeleton
    D, P, S = pose.D, pose.P, pose.S
    n = pose.n_columns
    rs, Js = [], []

    def add(value, cols, sigma):
        J = np.zeros((len(cols), n))
        J[np.arange(len(cols)), cols] = 1.0 / sigma
        rs.append(np.asarray(value) / sigma)
        Js.append(J)

    th = pose.theta
    if limit_sigma is not None:
        lo, hi = limits[:, 0], limits[:, 1]
        over = np.maximum(th - hi, 0.0) + np.minimum(th - lo, 0.0)
        add(over, np.arange(D), limit_sigma)
        Js[-1][np.arange(D), np.arange(D)] *= over != 0
    if reference is not None and (reference_sigma is not None or smooth_sigma is not None):
        if reference_sigma is not None:
            sig = np.asarray(reference_sigma, dtype=np.float64)
        else:
            trans = np.array([d.kind == "translation" for d in sk.dofs])
            sig = np.where(trans, smooth_sigma[1], smooth_sigma[0])
        add((th - reference) / sig, np.arange(D), 1.0)
        Js[-1] /= sig[:, None]
    if stiffness is not None and len(stiffness[0]):
        idx, sig = np.asarray(stiffness[0]), np.asarray(stiffness[1], dtype=np.float64)
        add((th[idx] - sk.rest_state()[idx]) / sig, idx, 1.0)
        Js[-1] /= sig[:, None]
    if shape_sigma is not None and S:
        add(pose.shape - 1.0, D + P + np.arange(S), shape_sigma)
    if length_sigma is not None and lengths is not None:
        add(pose.scales - lengths, D + np.arange(P), length_sigma)
    if proportion_sigma is not None:
        sc = pose.scales
        add(sc - sc.mean(), D + np.arange(P), proportion_sigma)
        Js[-1][:, D:D + P] -= 1.0 / (P * proportion_sigma)
    if radius_sigma is not None:
        add(pose.factors.ravel() - 1.0, D + P + S + np.arange(3 * pose.M), radius_sigma)
    if not rs:
        return np.zeros(0), np.zeros((0, n))
    return np.concatenate(rs), np.concatenate(Js)
