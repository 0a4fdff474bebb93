"""The least squares fit of the body model (the paper, section 4.1, eq. 9-13).

:func:`fit` solves for the named unknowns of one or several frames
(:mod:`~mocaplab.fitting.layout`) from their typed observations
(:mod:`~mocaplab.fitting.observations`): every residual over its a-priori
sigma, so that the sum of squares is the joint minimum of eq. 13 with the
weights of eq. 12, minimised by a trust-region Levenberg-Marquardt
(``scipy.optimize.least_squares``, method ``trf``) with a robust loss against
the points no part explains (on the types of ``FitConfig.robust_types``: all
but the joint centres measured from the parts' motions).  Over several frames
the body (lengths, shape, radii) is shared and the Jacobian is bundle-shaped:
each frame's rows touch its own motion and the shared body only, and it is
handed to the solver sparse.

Segmentation (section 3.3): attractors without a part are assigned to the
nearest part's surface at the current state and re-assigned after every
round, so errors of the initialisation are removed during the fit; points
farther than ``FitConfig.outlier`` from every part are left out and counted.
The paper found "better convergence by iteratively alternating between
primitive parameters and skeleton parameters instead of optimizing them
simultaneously" (section 4.3): ``FitConfig.alternate`` does that (skeleton:
motion and lengths; primitives: shape and radii); without it every group is
solved at once.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares

from ..body.model import BodyModel
from ..errors import ConfigError
from ..params import Covariance
from .layout import BodyState, body_parameters, frame_columns, state_from_parameters
from .observations import (
    FIELD_FLOOR,
    Attractors,
    FrameObservations,
    Pose,
    attached_residuals,
    attractor_residuals,
    click_residuals,
    joint_residuals,
    log_gradient,
    prior_residuals,
)
from .silhouettes import mask_residuals, segment_rays, silhouette_residuals

__all__ = ["OBSERVATION_TYPES", "FitConfig", "FitResult", "fit", "segment"]

# the residual blocks of a frame, in the order of _Problem.evaluate
OBSERVATION_TYPES = ("attractors", "attached", "joints", "clicks", "silhouettes", "inside",
                     "priors")


@dataclass(frozen=True)
class FitConfig:
    """How the body model is fitted; every sigma is a-priori (eq. 12), None switches a prior off.

    Attributes
    ----------
    free : tuple of str
        The groups solved for (:data:`~mocaplab.fitting.layout.GROUPS`).
    fixed : tuple of str
        Names held even when their group is free (e.g. ``"wrist_l_flex"``).
    bounds : tuple of (name, lower, upper)
        Bounds by name (a DoF's name bounds it in every frame).
    alternate : bool
        Skeleton and primitive groups solved in turn (the paper's choice),
        else all free groups at once.
    rounds : int
        Segmentation rounds: the attractors are re-assigned to parts before
        each (and, alternating, both groups solved once per round).
    model_sigma : float
        Metres: how far the model's smooth surface may be from the true one
        (a person is not made of 51 ellipsoids), added in quadrature to each
        attractor's measured sigma.
    outlier : float
        Metres: attractors farther from every part's surface are not used
        (counted in ``FitResult.outliers``); the first round uses three times it.
    robust : float
        Residuals (in sigmas) beyond which the soft-L1 loss weighs linearly.
    robust_types : tuple of str
        The observation types (:data:`OBSERVATION_TYPES`) the soft-L1 loss
        applies to; the others are plain least squares.  The default leaves
        out the joint centres of the parts' motions
        (:mod:`~mocaplab.fitting.functional`): few, each already tested
        against the body fit's joint (``FunctionalConfig.max_shift``), and
        outnumbered by hundreds of attractors whose model error is shared by
        neighbours (the model's hips sit higher in its pelvis than the
        studio's): a robust joint many sigmas from where the surface puts it
        pulls with the force of two sigmas only.  On the default walk the
        clicked frame's right hip is 18.2 mm from the truth with the joints
        robust and 10.4 mm without; the sequence's MPJPE 14.7 -> 13.3 mm,
        limb lengths 7.2 -> 5.4 mm off, sagittal angles 3.2 -> 3.0 degrees.
    limit_sigma : float or None
        Radians: soft joint limits (section 3.2's limits of every DoF).
    hard_limits : bool
        Also bound every DoF by its limits in the solver.
    smooth_sigma : (float, float) or None
        (radians, metres): how far a frame may depart from its reference pose.
    stiffness : tuple of (name, sigma)
        DoFs held near their rest values, each with its sigma in radians (or
        metres): a prior for articulations the data cannot tell apart, such
        as the spine's flexion against the pelvis's pitch.
    shape_sigma, radius_sigma : float or None
        The shape parameters and radius factors near 1.
    length_sigma : float or None
        The length coefficients near their initial values.
    proportion_sigma : float or None
        Every length coefficient near their mean: a person's segments scale
        together with their stature (segment lengths as fractions of height,
        Drillis & Contini 1966, as tabulated in Winter, *Biomechanics and
        Motor Control of Human Movement*, fig. 4.1), so a part that few
        points see keeps the body's proportions instead of its starting
        length.  A prior of the person's build, not a measurement: 0.05
        leaves each part five per cent to depart from the others.  On the
        default walk (dev runs of bench fit's fit, the tracks of the day):
        limb lengths 5.6 -> 5.25 mm off, MPJPE 11.6 -> 11.4 mm (0.03: 4.9 and
        11.4, but the studio's person is the default model scaled as one,
        which a tighter prior would favour unfairly).
    symmetric : bool
        One length coefficient for a left and a right part.
    max_points : int or None
        At most this many attractors per frame (a spatially uniform subset),
        so a dense cloud costs a bounded time.
    max_nfev : int
        Function evaluations per solve.
    x_scale : "jac" or float
        The solver's scaling of the unknowns (``scipy.optimize.least_squares``):
        1.0 takes radians and metres as they are.  "jac" (columns' inverse
        norms) stalls when observations switch on and off (the silhouettes'
        inside test, robust weights): a column near zero at the start gets a
        huge scale and the trust region collapses.
    """

    free: tuple[str, ...] = ("motion", "lengths", "shape")
    fixed: tuple[str, ...] = ()
    bounds: tuple[tuple[str, float, float], ...] = ()
    alternate: bool = True
    rounds: int = 3
    model_sigma: float = 0.008
    outlier: float = 0.06
    robust: float = 2.0
    robust_types: tuple[str, ...] = tuple(t for t in OBSERVATION_TYPES if t != "joints")
    limit_sigma: float | None = 0.02
    hard_limits: bool = False
    smooth_sigma: tuple[float, float] | None = (0.5, 0.2)
    stiffness: tuple[tuple[str, float], ...] = ()
    shape_sigma: float | None = 0.2
    radius_sigma: float | None = 0.1
    length_sigma: float | None = 0.1
    proportion_sigma: float | None = 0.05
    symmetric: bool = True
    max_points: int | None = 2500
    max_nfev: int = 40
    x_scale: str | float = 1.0

    def __post_init__(self):
        if not isinstance(self.rounds, int) or self.rounds < 1:
            raise ConfigError(f"FitConfig.rounds: expected an integer >= 1, got {self.rounds!r}")
        for name in ("model_sigma", "outlier", "robust"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
                raise ConfigError(f"FitConfig.{name}: expected a positive number, got {v!r}")
        for name in ("limit_sigma", "shape_sigma", "radius_sigma", "length_sigma",
                     "proportion_sigma"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
                raise ConfigError(f"FitConfig.{name}: expected a positive number or None, got {v!r}")
        if self.smooth_sigma is not None and (len(self.smooth_sigma) != 2 or
                                              not all(v > 0 for v in self.smooth_sigma)):
            raise ConfigError(f"FitConfig.smooth_sigma: expected (radians, metres) > 0 or None, "
                              f"got {self.smooth_sigma!r}")
        for item in self.stiffness:
            if not (isinstance(item, tuple | list) and len(item) == 2 and isinstance(item[0], str)
                    and isinstance(item[1], int | float) and np.isfinite(item[1])
                    and item[1] > 0):
                raise ConfigError(f"FitConfig.stiffness: expected (DoF name, sigma > 0) pairs, "
                                  f"got {item!r}")
        if self.max_points is not None and self.max_points < 1:
            raise ConfigError(f"FitConfig.max_points: expected >= 1 or None, got {self.max_points}")
        if not (self.x_scale == "jac" or (isinstance(self.x_scale, int | float)
                                            and np.isfinite(self.x_scale) and self.x_scale > 0)):
            raise ConfigError(f"FitConfig.x_scale: expected 'jac' or a positive number, got "
                              f"{self.x_scale!r}")
        if self.max_nfev < 1:
            raise ConfigError(f"FitConfig.max_nfev: expected >= 1, got {self.max_nfev}")
        unknown = set(self.robust_types) - set(OBSERVATION_TYPES)
        if isinstance(self.robust_types, str) or unknown:
            raise ConfigError(f"FitConfig.robust_types: expected names of {OBSERVATION_TYPES}, "
                              f"got {self.robust_types!r}")


@dataclass(frozen=True)
class FitResult:
    """The outcome of :func:`fit`.

    Attributes
    ----------
    state : BodyState
        The fitted body and the motion of every frame.
    success : bool
        Every solve converged (a gradient, step or cost tolerance was met).
    message : str
    cost : list of float
        ``0.5 * sum(rho(r^2))`` after the start and after every solve, in
        order (the cost per round of the alternation).
    history : list of float
        The cost at every function evaluation of every solve.
    residuals : dict
        Per observation type: count and RMS of the residuals in sigmas and,
        for the 3-D types, in metres.
    parts : list of ndarray
        Each frame's attractors' final parts (-1: outlier or unassigned).
    outliers : int
        Attractors no part explains (over every frame).
    seen : ndarray of int, shape (F, P)
        Per frame and body part, the attractors and outline rays the final
        segmentation gave it: how much of the frame's data bears on the part.
    covariance : Covariance or None
        Of the last solve's free parameters, by name, scaled by the a-posteriori
        variance factor.
    seconds : float
    """

    state: BodyState
    success: bool
    message: str
    cost: list
    history: list
    residuals: dict
    parts: list
    outliers: int
    covariance: Covariance | None
    seconds: float = 0.0
    seen: np.ndarray | None = None


def segment(model: BodyModel, pose: Pose, xyz, *, outlier: float) -> tuple[np.ndarray, np.ndarray]:
    """Assign every point to the part whose surface is nearest (section 3.3).

    The distance to part p's surface is taken to first order in the
    logarithm of the field ``F_p`` of its primitives alone,
    ``|ln(F_p / T)| / |grad ln F_p|`` (see :func:`observations.attractor_residuals`),
    which stays near the true distance far from the surface too.

    Returns
    -------
    part : ndarray of int, shape (N,)
        -1 where the nearest surface is farther than ``outlier`` metres.
    distance : ndarray, shape (N,)
        To the nearest part's surface, metres.
    gradient : ndarray, shape (N,)
        ``|grad F_part|`` there (the attractors' :attr:`Attractors.gradient`).
    """
    X = np.ascontiguousarray(np.asarray(xyz, dtype=np.float64))
    P = len(model.skeleton.parts)
    d = np.full((P, len(X)), np.inf)
    norm = np.zeros((P, len(X)))
    T = model.threshold
    for p in range(P):
        F, g = pose.part_field(X, p)
        norm[p] = log_gradient(F, g)
        d[p] = np.abs(np.log(np.maximum(F, FIELD_FLOOR) / T)) / norm[p]
    part = np.argmin(d, axis=0)
    rows = np.arange(len(X))
    dist = d[part, rows]
    gn = norm[part, rows]
    part[~(dist <= outlier)] = -1
    return part, dist, gn


def _subset(n: int, xyz: np.ndarray, k: int | None) -> np.ndarray:
    """At most k of n points, spread over space (farthest-point sampling, deterministic)."""
    if k is None or n <= k:
        return np.arange(n)
    from ..surface import farthest_points

    return np.sort(farthest_points(xyz, k, 0))


class _Problem:
    """Residuals and the sparse Jacobian of a fit over F frames at a parameter vector."""

    def __init__(self, model: BodyModel, frames: Sequence[FrameObservations], ps, config: FitConfig,
                 lengths0: np.ndarray):
        self.model, self.frames, self.config = model, list(frames), config
        self.ps = ps
        self.lengths0 = lengths0
        self.n_frames = len(frames)
        self.cols = [frame_columns(model, k) for k in range(self.n_frames)]
        self.maps = [ps.jacobian(c.names).tocsr() for c in self.cols]
        if self.n_frames == 1:  # one frame: a dense problem (a sparse copy of it costs more)
            m = self.maps[0].toarray()
            self._used = np.flatnonzero(np.any(m != 0, axis=1))  # the columns the unknowns move
            self._dense_map = m[self._used]
        free = set(ps.free)
        self.want_body = any(n.startswith(("length:", "shape:", "radius:")) for n in free)
        sk = model.skeleton
        names = [d.name for d in sk.dofs]
        for name, _ in config.stiffness:
            if name not in names:
                raise ConfigError(f"FitConfig.stiffness: no DoF {name!r} in the model (a model "
                                  f"without it needs stiffness=() or its own DoFs' names)")
        self.stiffness = (np.array([names.index(n) for n, _ in config.stiffness], np.int64),
                          np.array([float(v) for _, v in config.stiffness]))
        self._memo = None
        self._robust = None  # (M,) bool: the rows the soft-L1 loss applies to
        self.history = []

    def poses(self, x) -> list[Pose]:
        st = state_from_parameters(self.model, self.ps, self.n_frames, x)
        return [Pose(self.model, st.theta[k], st.scales, st.shape, st.radii)
                for k in range(self.n_frames)]

    def evaluate(self, x):
        key = np.asarray(x).tobytes()
        if self._memo is not None and self._memo[0] == key:
            return self._memo[1]
        cfg = self.config
        rs, Js, types = [], [], []
        limits = self.model.skeleton.limits
        for k, (pose, obs) in enumerate(zip(self.poses(x), self.frames, strict=True)):
            parts = []
            if obs.attractors is not None and len(obs.attractors):
                r, J, _ = attractor_residuals(pose, obs.attractors, cfg.model_sigma, self.want_body)
                parts.append(("attractors", r, J))
            if obs.attached is not None and len(obs.attached):
                parts.append(("attached", *attached_residuals(pose, obs.attached)))
            if obs.joints is not None:
                parts.append(("joints", *joint_residuals(pose, obs.joints)))
            if obs.clicks is not None:
                parts.append(("clicks", *click_residuals(pose, obs.clicks)))
            if obs.silhouettes is not None and len(obs.silhouettes):
                r, J, _ = silhouette_residuals(pose, obs.silhouettes, cfg.model_sigma,
                                               self.want_body)
                parts.append(("silhouettes", r, J))
            if obs.inside is not None:
                parts.append(("inside", *mask_residuals(pose, obs.inside)))
            parts.append(("priors", *prior_residuals(
                pose, limits=limits, limit_sigma=cfg.limit_sigma, reference=obs.reference,
                smooth_sigma=cfg.smooth_sigma, reference_sigma=obs.reference_sigma,
                shape_sigma=cfg.shape_sigma if k == 0 else None,
                lengths=self.lengths0, length_sigma=cfg.length_sigma if k == 0 else None,
                proportion_sigma=cfg.proportion_sigma if k == 0 else None,
                radius_sigma=cfg.radius_sigma if k == 0 else None, stiffness=self.stiffness)))
            for name, r, J in parts:
                rs.append(r)
                Js.append(J[:, self._used] @ self._dense_map if self.n_frames == 1
                          else sp.csr_matrix(J) @ self.maps[k])
                types.append((name, k, len(r)))
        r = np.concatenate(rs)
        J = np.vstack(Js) if self.n_frames == 1 else sp.vstack(Js, format="csr")
        robust = _robust_rows(types, cfg.robust_types)
        if self._robust is not None and not np.array_equal(robust, self._robust):
            raise RuntimeError("the residual blocks changed within a solve")
        self._robust = robust
        self._memo = (key, (r, J, types))
        return r, J, types

    def fun(self, x):
        r = self.evaluate(x)[0]
        self.history.append(_cost(r, self.config.robust, self._robust))
        return r

    def jac(self, x):
        return self.evaluate(x)[1]

    def loss(self, z):
        """``scipy.optimize.least_squares``'s loss of the scaled squares ``z``: soft-L1 on
        the rows of :attr:`FitConfig.robust_types`, linear on the others."""
        return _loss(z, self._robust)


def _loss(z, robust) -> np.ndarray:
    """(3, M): rho, rho' and rho'' of the scaled squares ``z`` (M,), soft-L1 on the rows
    ``robust`` (M,) bool and linear on the others (scipy's own soft-L1 expressions)."""
    out = np.empty((3, len(z)))
    t = 1.0 + z
    out[0] = np.where(robust, 2.0 * (t**0.5 - 1.0), z)
    out[1] = np.where(robust, t**-0.5, 1.0)
    out[2] = np.where(robust, -0.5 * t**-1.5, 0.0)
    return out


def _robust_rows(types, robust_types) -> np.ndarray:
    """(M,) bool: the residual rows of the blocks ``types`` whose type is robust."""
    return np.concatenate([np.full(n, name in robust_types) for name, _, n in types]) \
        if types else np.zeros(0, bool)


def _cost(r, f_scale, robust) -> float:
    """``0.5 sum rho`` of the residuals ``r`` with the loss of :func:`_loss` at scale
    ``f_scale``."""
    return float(0.5 * f_scale**2 * np.sum(_loss((r / f_scale) ** 2, robust)[0]))


def _solve(problem: _Problem):
    ps = problem.ps
    if ps.size == 0:
        return ps, True, "nothing to solve for", None
    lo, hi = ps.bounds()
    x0 = np.clip(ps.pack(), lo, hi)
    sparse = problem.n_frames > 1
    res = least_squares(problem.fun, x0, jac=problem.jac, bounds=(lo, hi), method="trf",
                        loss=problem.loss, f_scale=problem.config.robust, x_scale=problem.config.x_scale,
                        max_nfev=problem.config.max_nfev,
                        tr_solver="lsmr")
    cov = None
    if not sparse:
        J = res.jac
        dof = max(1, len(res.fun) - len(res.x))
        s2 = float(np.sum(res.fun**2) / dof)
        try:
            cov = ps.covariance(s2 * np.linalg.pinv(J.T @ J))
        except (np.linalg.LinAlgError, ValueError):
            cov = None
    return ps.updated(res.x), bool(res.status > 0), str(res.message), cov


def _assign(model, state: BodyState, frames, base, config: FitConfig, outlier: float):
    """Each frame's attractors with parts from the segmentation at ``state`` (their given parts kept)."""
    out, parts, n_out = [], [], 0
    for k, (obs, att) in enumerate(zip(frames, base, strict=True)):
        pose = Pose(model, state.theta[k], state.scales, state.shape, state.radii)
        sil = obs.silhouettes
        if sil is not None and len(sil):
            ray_part, _, gn_rays, depth = segment_rays(pose, sil, outlier=config.outlier)
            obs = replace(obs, silhouettes=sil.with_parts(ray_part, gn_rays, depth))
        if att is None:
            out.append(obs)
            parts.append(np.zeros(0, np.int64))
            continue
        part, _, gn = segment(model, pose, att.xyz, outlier=outlier)
        given = att.part >= 0
        if given.any():  # their own part's gradient
            gn[given] = log_gradient(*pose.part_fields(att.xyz[given], att.part[given]))
        part[given] = att.part[given]
        n_out += int(np.sum(part < 0))
        parts.append(part)
        out.append(replace(obs, attractors=att.with_parts(part, gn)))
    return out, parts, n_out


def _summary(types, r, robust) -> dict:
    out, at = {}, 0
    for name, _, n in types:
        d = out.setdefault(name, [])
        d.append(r[at:at + n])
        at += n
    return {k: {"count": int(sum(len(v) for v in vs)),
                "rms_sigma": float(np.sqrt(np.mean(np.concatenate(vs) ** 2)))
                if sum(len(v) for v in vs) else None}
            for k, vs in out.items()}


def fit(model: BodyModel, frames: Sequence[FrameObservations], initial: BodyState,
        config: FitConfig = FitConfig()) -> FitResult:
    """Fit the body model to the observations of one or several frames (eq. 13).

    Parameters
    ----------
    model : BodyModel
    frames : sequence of FrameObservations, length F
    initial : BodyState
        With F frames: the start of the solve (an approximate posture,
        section 4.2: good enough to assign the observations to their parts).
    config : FitConfig

    Returns
    -------
    FitResult
    """
    t0 = time.perf_counter()
    frames = list(frames)
    if initial.n_frames != len(frames):
        raise ConfigError(f"initial: expected a state of {len(frames)} frames, got "
                          f"{initial.n_frames}")
    # a bounded, spread subset of every frame's attractors
    base = []
    for obs in frames:
        a = obs.attractors
        if a is None or not len(a):
            base.append(None)
            continue
        keep = _subset(len(a), a.xyz, config.max_points)
        base.append(Attractors(a.xyz[keep], a.sigma[keep], a.part[keep]))
    frames = [replace(obs, attractors=b) for obs, b in zip(frames, base, strict=True)]
    bounds = {n: (lo, hi) for n, lo, hi in config.bounds}
    skeleton_groups = [g for g in ("motion", "lengths") if g in config.free]
    primitive_groups = [g for g in ("shape", "radii") if g in config.free]
    if config.alternate:
        steps = [g for g in (skeleton_groups, primitive_groups) if g]
    else:
        steps = [skeleton_groups + primitive_groups]
    state = initial
    lengths0 = np.array(initial.scales)
    costs, history, ok, messages, cov = [], [], True, [], None
    parts, n_out, types, r = [], 0, [], np.zeros(0)
    for rnd in range(config.rounds):
        outlier = config.outlier * (3.0 if rnd == 0 else 1.0)
        current, parts, n_out = _assign(model, state, frames, base, config, outlier)
        # from a rough start the posture first, then the body (section 4.3 warns that
        # everything at once converges worse): lengths and shape join from round 2
        round_steps = [["motion"]] if rnd == 0 and config.rounds > 1 and "motion" in \
            config.free else steps
        for groups in round_steps:
            ps = body_parameters(model, state, groups, fixed=config.fixed, bounds=bounds,
                                 symmetric=config.symmetric, hard_limits=config.hard_limits)
            prob = _Problem(model, current, ps, config, lengths0)
            if not costs:
                costs.append(_cost(prob.evaluate(ps.pack())[0], config.robust, prob._robust))
            ps, success, message, cov = _solve(prob)
            history += prob.history
            ok &= success
            messages.append(message)
            state = state_from_parameters(model, ps, len(frames))
            r, _, types = prob.evaluate(ps.pack())
            costs.append(_cost(r, config.robust, prob._robust))
    current, parts, n_out = _assign(model, state, frames, base, config, config.outlier)
    P = len(model.skeleton.parts)
    seen = np.zeros((len(frames), P), np.int64)
    for k, (obs, part) in enumerate(zip(current, parts, strict=True)):
        seen[k] += np.bincount(part[part >= 0], minlength=P)
        sil = obs.silhouettes
        if sil is not None and len(sil) and sil.part is not None:
            seen[k] += np.bincount(sil.part[sil.part >= 0], minlength=P)
    ps = body_parameters(model, state, [], symmetric=config.symmetric)
    final = _Problem(model, current, ps, config, lengths0)
    r, _, types = final.evaluate(np.zeros(0))
    return FitResult(state, ok, "; ".join(dict.fromkeys(messages)), costs, history,
                     _summary(types, r, config.robust), parts, n_out, cov,
                     round(time.perf_counter() - t0, 3), seen)

