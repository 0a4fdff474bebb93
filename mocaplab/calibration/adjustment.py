"""Self-calibrating bundle adjustment with the bar length (section 2.1 of the paper).

The method of Maas (1998): every camera's exterior and interior orientation
and lens distortion are solved together with the 3-D targets of every bar
position, the known bar length entering as a weighted pseudo-observation;
observations are weighted by their a-priori sigmas (the paper's eq. 12),
gross errors are removed by Baarda's data snooping, and the precision of the
result is reported (sigma0, the covariance of the camera parameters by
name).

The camera parameters are named ``"<camera>.<parameter>"`` with the
parameters of :data:`PARAM_NAMES`; with ``fixed_aspect`` one focal length
``"<camera>.f"`` drives both ``fx`` and ``fy`` (a shared parameter of
:mod:`mocaplab.params`).

Convention: the datum of the adjustment is the reference camera, whose pose
is held at its starting value (``R = I, t = 0`` after
:func:`~mocaplab.calibration.initial_rig`), and the scale is the bar length.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from ..camera import Camera, Rig, default_template, distort_with_jacobian
from ..errors import ConfigError, check_array
from ..geometry import intersect
from ..params import Covariance, Parameter, ParameterSet
from ..rotations import matrix_from_rotvec, skew
from .observations import BarObservations, CalibrationError

__all__ = [
    "PARAM_NAMES",
    "Calibration",
    "CalibrationConfig",
    "LMDiagnostics",
    "bundle_adjust",
    "camera_from_vector",
    "camera_parameters",
    "correlation_warnings",
    "perturbed_rig",
    "project_camera_jacobian",
    "vector_from_camera",
]

PARAM_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz", "fx", "fy", "cx", "cy",
               "k1", "k2", "p1", "p2", "k3")

#: A high correlation needs action only where one of its two parameters is also imprecise: a
#: focal length whose standard deviation exceeds this share of it, or a principal point
#: coordinate whose exceeds ``PRINCIPAL_STD_PX`` (``mocaplab bench calib``'s goals for their
#: errors: 0.1 % and 0.5 px).
FOCAL_STD_SHARE = 0.001
PRINCIPAL_STD_PX = 0.5
_HIGH_CORRELATION = re.compile(r"high correlation [+-]?[0-9.]+ between (\S+) and (\S+):")


@dataclass(frozen=True)
class CalibrationConfig:
    """Weights, free parameters and data snooping of :func:`bundle_adjust`."""

    sigma_px: float = 0.1            # a-priori standard deviation of a centroid coordinate
    sigma_length: float = 0.0002     # a-priori standard deviation of the bar length, metres
    fixed_aspect: bool = True        # one focal length per camera (fy = aspect * fx)
    principal_point: bool = True     # solve cx, cy
    distortion: tuple = ("k1", "k2", "p1", "p2")  # free distortion terms (k3 too if listed)
    max_iterations: int = 50
    snooping: bool = True            # Baarda data snooping
    critical_w: float = 3.29         # normalised-residual threshold (alpha = 0.001)
    max_rejections: int = 200
    reference: int | None = None     # datum camera (default: the middle one)
    estimate_sigma: bool = False     # rescale sigma_px by the a-posteriori sigma0 and readjust


@dataclass(frozen=True)
class LMDiagnostics:
    """How one Levenberg-Marquardt run of :func:`bundle_adjust` went.

    Attributes
    ----------
    iterations : int
        Outer iterations (each ends with an accepted step or the stop).
    success : bool
        Converged (no further decrease, or a negligible step) rather than
        stopped by the iteration limit.
    message : str
    cost_history : tuple of float
        The weighted sum of squared residuals ``v^T P v / sigma0_apriori^2``
        at the start and after every accepted step.
    damping : float
        The final damping factor ``lambda`` (relative to the normal
        matrix' diagonal).
    n_observations, n_unknowns : int
        Rows and columns of the Jacobian.
    """

    iterations: int
    success: bool
    message: str
    cost_history: tuple[float, ...]
    damping: float
    n_observations: int
    n_unknowns: int


@dataclass(frozen=True, eq=False)
class Calibration:
    """Result of :func:`bundle_adjust`.

    Attributes
    ----------
    rig : Rig
    points : ndarray, shape (P, 2, 3)
        Adjusted targets (NaN where a position was not used).
    sigma0 : float
        A-posteriori standard deviation of unit weight.
    parameters : ParameterSet
        Every camera parameter by name at its adjusted value; the free ones
        (``parameters.free``) are the unknowns of the adjustment.
    covariance : Covariance
        Of the free camera parameters, by name.
    residuals : ndarray, shape (C, P, 2, 2)
        Observed minus computed image coordinates, pixels (NaN unused).
    rejected : ndarray of bool, shape (C, P, 2)
        Observations removed by data snooping.
    bar_lengths : ndarray, shape (P,)
        Adjusted distances between the targets.
    rounds : tuple of LMDiagnostics
        One per adjustment (data snooping adjusts again after each rejection).
    warnings : tuple of str
    config : CalibrationConfig
    """

    rig: Rig
    points: np.ndarray
    sigma0: float
    parameters: ParameterSet
    covariance: Covariance
    residuals: np.ndarray
    rejected: np.ndarray
    bar_lengths: np.ndarray
    rounds: tuple[LMDiagnostics, ...]
    warnings: tuple[str, ...] = ()
    config: CalibrationConfig = CalibrationConfig()

    @property
    def param_names(self) -> tuple[str, ...]:
        """``"<camera>.<parameter>"`` of every free camera parameter."""
        return self.covariance.names

    @property
    def param_values(self) -> np.ndarray:
        """Adjusted values of the free camera parameters, shape (n,)."""
        return np.array([self.parameters[n].value for n in self.param_names])

    @property
    def param_std(self) -> np.ndarray:
        """A-posteriori standard deviations of the free camera parameters, shape (n,)."""
        return self.covariance.stds

    @property
    def param_corr(self) -> np.ndarray:
        """Correlations of the free camera parameters, shape (n, n)."""
        return self.covariance.correlation

    @property
    def cov_cameras(self) -> np.ndarray:
        """Covariance of the free camera parameters, shape (n, n)."""
        return self.covariance.matrix

    @property
    def iterations(self) -> int:
        """Iterations of all rounds."""
        return sum(r.iterations for r in self.rounds)

    @property
    def success(self) -> bool:
        """Whether the last round converged."""
        return self.rounds[-1].success

    @property
    def message(self) -> str:
        """The last round's message."""
        return self.rounds[-1].message

    def std_of(self, camera: str, param: str) -> float:
        """A-posteriori standard deviation of one camera parameter (NaN if not free)."""
        key = f"{camera}.{param}"
        return self.covariance.std(key) if key in self.param_names else float("nan")

    def reprojection_rms(self) -> dict[str, float]:
        """Per-camera RMS of the image residuals (pixels), rejected observations excluded."""
        out = {}
        for c, cam in enumerate(self.rig):
            r = self.residuals[c][~self.rejected[c]]
            out[cam.name] = float(np.sqrt(np.nanmean(np.sum(r**2, -1)))) if np.isfinite(r).any() \
                else float("nan")
        return out

    def summary(self) -> dict:
        """The precision report as plain data (JSON-ready)."""
        L = self.bar_lengths[np.isfinite(self.bar_lengths)]
        return {
            "sigma0": self.sigma0,
            "iterations": self.iterations,
            "success": self.success,
            "message": self.message,
            "reprojection_rms_px": self.reprojection_rms(),
            "bar_length_mean": float(L.mean()) if len(L) else None,
            "bar_length_std": float(L.std(ddof=1)) if len(L) > 1 else None,
            "wand_score": float(100 * L.std(ddof=1) / L.mean()) if len(L) > 1 else None,
            "rejected_observations": int(self.rejected.sum()),
            "positions_used": int(np.isfinite(self.bar_lengths).sum()),
            "parameters": {n: {"value": float(v), "std": float(s)} for n, v, s in
                           zip(self.param_names, self.param_values, self.param_std, strict=True)},
            "warnings": list(self.warnings),
        }


def correlation_warnings(warnings, parameters: dict) -> tuple[list[str], list[str]]:
    """The adjustment's ``warnings`` split into those that need action and the high
    correlations that do not; ``parameters`` as in :meth:`Calibration.summary`
    (``{"left.fx": {"value": ..., "std": ...}, ...}``).

    Some correlations above 0.95 come with any rig calibrated from a bar: a
    camera's rotation about its optical axis against its principal point
    (``rz`` with ``cy``), the principal point against the decentring
    distortion (``cx`` with ``p2``), and the same parameter of neighbouring
    cameras, because every camera sees the bar in nearly the same directions.
    They need action only where a parameter involved is also imprecise
    (:data:`FOCAL_STD_SHARE`, :data:`PRINCIPAL_STD_PX`); every other warning
    needs action.
    """
    def imprecise(name: str) -> bool:
        q = name.rpartition(".")[2]
        p = parameters.get(name) or {}
        sd = float(p.get("std", 0.0))
        if q in ("f", "fx", "fy"):
            return sd > FOCAL_STD_SHARE * abs(float(p.get("value", np.inf)))
        return q in ("cx", "cy") and sd > PRINCIPAL_STD_PX

    act, expected = [], []
    for w in warnings:
        m = _HIGH_CORRELATION.match(w)
        (expected if m and not (imprecise(m[1]) or imprecise(m[2])) else act).append(w)
    return act, expected


# -- camera parameters --------------------------------------------------------------------
def vector_from_camera(cam: Camera) -> np.ndarray:
    """The 15 parameters of a camera, shape (15,), in the order of :data:`PARAM_NAMES`."""
    return np.array([*cam.rotvec, *cam.tvec, cam.fx, cam.fy, cam.cx, cam.cy, *cam.dist[:2],
                     cam.dist[2], cam.dist[3], cam.dist[4]])


def camera_from_vector(cam: Camera, v) -> Camera:
    """``cam`` with its 15 parameters (in the order of :data:`PARAM_NAMES`) replaced by ``v``."""
    v = check_array("v", v, (15,))
    return replace(cam, rotvec=tuple(v[0:3]), tvec=tuple(v[3:6]), fx=v[6], fy=v[7], cx=v[8],
                   cy=v[9], dist=(v[10], v[11], v[12], v[13], v[14]))


def _full_names(rig: Rig) -> list[str]:
    return [f"{cam.name}.{q}" for cam in rig for q in PARAM_NAMES]


def camera_parameters(rig: Rig, config: CalibrationConfig = CalibrationConfig()) -> ParameterSet:
    """The named camera parameters of the adjustment, at the rig's values.

    Per camera, in this order: the pose (free but for the datum camera),
    the focal length (one shared ``"<camera>.f"`` that ``fx`` and ``fy =
    aspect * fx`` follow when ``config.fixed_aspect``, else ``fx`` and
    ``fy``), the principal point (free when ``config.principal_point``), the
    distortion terms of ``config.distortion`` in their order, then the fixed
    rest.

    Returns
    -------
    ParameterSet
        ``15 C`` parameters ``"<camera>.<PARAM_NAMES>"`` (plus ``"<camera>.f"``
        with a fixed aspect).
    """
    for d in config.distortion:
        if d not in PARAM_NAMES[10:]:
            raise ConfigError(f"distortion: unknown term {d!r} (expected some of "
                              f"{', '.join(PARAM_NAMES[10:])})")
    ref = default_template(len(rig)) if config.reference is None else config.reference
    out = []
    for c, cam in enumerate(rig):
        v = dict(zip(PARAM_NAMES, vector_from_camera(cam), strict=True))
        name = cam.name

        def par(q, vary, name=name, v=v):
            return Parameter(f"{name}.{q}", v[q], vary=vary)

        out += [par(q, c != ref) for q in PARAM_NAMES[:6]]
        if config.fixed_aspect:
            out += [Parameter(f"{name}.f", cam.fx), Parameter(f"{name}.fx", follows=f"{name}.f"),
                    Parameter(f"{name}.fy", follows=f"{name}.f", factor=cam.fy / cam.fx)]
        else:
            out += [par("fx", True), par("fy", True)]
        out += [par("cx", config.principal_point), par("cy", config.principal_point)]
        out += [par(q, True) for q in config.distortion]
        out += [par(q, False) for q in PARAM_NAMES[10:] if q not in config.distortion]
    return ParameterSet(tuple(out))


def _moved(cams, M, dx) -> list[Camera]:
    """Cameras moved by a step ``dx`` of the free parameters (``M`` = d full / d free)."""
    full = M @ dx
    return [camera_from_vector(cm, vector_from_camera(cm) + full[c * 15:(c + 1) * 15])
            for c, cm in enumerate(cams)]


def perturbed_rig(cal: Calibration, delta) -> Rig:
    """The calibrated rig with its free parameters (``cal.param_names``) moved by ``delta`` (n,)."""
    delta = check_array("delta", delta, (len(cal.param_names),))
    M = cal.parameters.jacobian(_full_names(cal.rig))
    return Rig(tuple(_moved(cal.rig, M, delta)), cal.rig.meta)


def _d_rotated(rv, X):
    """d(R(rv) X)/d rv for points X (N, 3): (N, 3, 3) (Gallego & Yezzi 2015, eq. 9)."""
    theta2 = float(rv @ rv)
    R = matrix_from_rotvec(rv)
    if theta2 < 1e-16:
        return -skew(X)
    M = (np.outer(rv, rv) + (R.T - np.eye(3)) @ skew(rv)) / theta2
    return -(R @ skew(X)) @ M


def project_camera_jacobian(cam: Camera, X):
    """Pixels of world points and their Jacobians wrt the 15 camera parameters and X.

    Parameters
    ----------
    cam : Camera
    X : ndarray, shape (N, 3)
        World points, metres.

    Returns
    -------
    xy : ndarray, shape (N, 2)
    J_cam : ndarray, shape (N, 2, 15)
        In the order of :data:`PARAM_NAMES`.
    J_X : ndarray, shape (N, 2, 3)
    """
    X = check_array("X", X, ("N", 3))
    v = vector_from_camera(cam)
    R, t = cam.R, cam.t
    Xc = X @ R.T + t
    iz = 1.0 / Xc[:, 2]
    xn = Xc[:, :2] * iz[:, None]
    xd, Jd = distort_with_jacobian(xn, cam.dist_array)
    xy = np.stack([v[6] * xd[:, 0] + v[8], v[7] * xd[:, 1] + v[9]], 1)
    Jp = np.zeros((len(X), 2, 3))
    Jp[:, 0, 0] = iz
    Jp[:, 1, 1] = iz
    Jp[:, 0, 2] = -xn[:, 0] * iz
    Jp[:, 1, 2] = -xn[:, 1] * iz
    F = np.array([v[6], v[7]])[:, None]
    J_xc = (F * Jd) @ Jp  # d xy / d Xc
    J = np.zeros((len(X), 2, 15))
    J[:, :, 0:3] = J_xc @ _d_rotated(np.asarray(cam.rotvec), X)
    J[:, :, 3:6] = J_xc
    J[:, 0, 6] = xd[:, 0]
    J[:, 1, 7] = xd[:, 1]
    J[:, 0, 8] = 1.0
    J[:, 1, 9] = 1.0
    x, y = xn[:, 0], xn[:, 1]
    r2 = x * x + y * y
    for k, (dx, dy) in enumerate([(x * r2, y * r2), (x * r2**2, y * r2**2),
                                  (2 * x * y, r2 + 2 * y * y), (r2 + 2 * x * x, 2 * x * y),
                                  (x * r2**3, y * r2**3)]):
        J[:, 0, 10 + k] = v[6] * dx
        J[:, 1, 10 + k] = v[7] * dy
    return xy, J, J_xc @ R


# -- the adjustment -----------------------------------------------------------------------
def bundle_adjust(obs: BarObservations, rig: Rig, config: CalibrationConfig = CalibrationConfig(),
                  *, points=None) -> Calibration:
    """Self-calibrating bundle adjustment with the bar length as a pseudo-observation.

    Unknowns: every camera's exterior orientation (but the datum camera's),
    interior orientation and the free distortion terms of ``config``
    (:func:`camera_parameters`), and the two targets of every bar position.
    Observations: target image coordinates (``sigma_px``) and one bar length
    per position (``sigma_length``), weighted ``p = sigma0^2 / sigma^2`` (the
    paper's eq. 12).  Levenberg-Marquardt on the sparse normal equations,
    then Baarda data snooping: the observation with the largest normalised
    residual ``w = v / (sigma0 sqrt(q_vv))`` above ``critical_w`` is removed
    and the adjustment repeated.

    Parameters
    ----------
    obs : BarObservations
    rig : Rig
        Starting cameras (e.g. :func:`~mocaplab.calibration.initial_rig`).
    config : CalibrationConfig
    points : ndarray, shape (P, 2, 3), optional
        Starting targets (default: forward intersection with ``rig``).

    Returns
    -------
    Calibration

    Raises
    ------
    CalibrationError
        When fewer than 6 positions show both targets in two cameras.
    """
    cfg = config
    C = len(rig)
    seen = obs.seen.copy()
    # positions with both targets measured in two cameras at least
    usable = (seen.sum(axis=0) >= 2).all(axis=1)
    if usable.sum() < 6:
        raise CalibrationError(f"only {usable.sum()} bar positions show both targets in two "
                               "cameras (need 6, better 50 or more spread through the volume)")
    if points is None:
        X0 = intersect(rig, obs.xy.reshape(C, -1, 2)).xyz.reshape(-1, 2, 3)
    else:
        X0 = check_array("points", points, (obs.xy.shape[1], 2, 3)).copy()
    usable &= np.isfinite(X0).all(axis=(1, 2))
    warnings = _geometry_warnings(obs, X0, usable)
    rejected = np.zeros_like(seen)
    M = camera_parameters(rig, cfg).jacobian(_full_names(rig))
    cams = list(rig)
    rounds = []
    for _round in range(cfg.max_rejections + 1):
        use = seen & ~rejected & usable[None, :, None]
        problem = _BarProblem(obs, use, usable, M, cfg)
        cams, X0, J, r, n_img, diag = _levenberg_marquardt(problem, cams, X0, cfg.max_iterations)
        prec = _precision(J, r, n_img, M.shape[1], use)
        rounds.append(diag)
        if not cfg.snooping:
            break
        w = prec.w
        if not np.isfinite(w).any() or np.nanmax(w) < cfg.critical_w:
            break
        c, p, k = np.unravel_index(np.nanargmax(w), w.shape)
        rejected[c, p, k] = True
        # a target left in fewer than two cameras cannot be measured any more
        left = (seen & ~rejected)[:, p, k].sum()
        if left < 2:
            usable[p] = False
    use = seen & ~rejected & usable[None, :, None]
    r = Rig(tuple(cams), {"source": "mocaplab bar calibration", "sigma0": prec.sigma0})
    v_img = obs.xy[use] - np.concatenate([project_camera_jacobian(cams[c], X0[use[c]])[0]
                                          for c in range(C) if use[c].any()])
    res = np.full(obs.xy.shape, np.nan)
    res[use] = v_img
    lengths = np.where(usable, np.linalg.norm(X0[:, 0] - X0[:, 1], axis=1), np.nan)
    pts = np.where(usable[:, None, None], X0, np.nan)
    params = camera_parameters(r, cfg)
    cov = params.covariance(prec.cov)
    last = rounds[-1]
    if prec.sigma0 > 3.0 or not last.success:
        warnings.append(
            f"sigma0 = {prec.sigma0:.2f} ({last.message}): the adjustment does not explain the "
            f"observations down to the a-priori sigma of {cfg.sigma_px} px; check the focal "
            "length guess, the bar length, the target detections and sigma_px")
    corr = cov.correlation
    big = np.argwhere(np.triu(np.abs(corr) > 0.95, 1))
    for i, j in big[:10]:
        warnings.append(f"high correlation {corr[i, j]:+.3f} between {cov.names[i]} and "
                        f"{cov.names[j]}: the bar positions do not separate them well")
    return Calibration(r, pts, prec.sigma0, params, cov, res, rejected, lengths, tuple(rounds),
                       tuple(warnings), cfg)


def _geometry_warnings(obs, X, usable) -> list[str]:
    out = []
    centres = np.nanmean(X[usable], axis=1)
    if len(centres) >= 3:
        s = np.linalg.svd(centres - centres.mean(0), compute_uv=False)
        if s[2] < 0.1 * s[0]:
            kind = "a line" if s[1] < 0.1 * s[0] else "a plane"
            out.append(f"the bar positions lie nearly in {kind} (spread {s.round(2).tolist()} m): "
                       "move the bar through the whole volume, also in depth")
    seen = obs.seen
    for c, name in enumerate(obs.names):
        n = int((seen[c].all(axis=1) & usable).sum())
        if n < 0.3 * usable.sum():
            out.append(f"camera {name!r} sees both targets at only {n} of {usable.sum()} "
                       "positions")
    return out


class _BarProblem:
    """Whitened residuals and sparse Jacobian of one round: cameras and targets as unknowns.

    The unknowns are the free camera parameters (``M`` maps them to the 15
    of every camera) followed by the 3-D targets of the usable positions.
    """

    def __init__(self, obs: BarObservations, use, usable, M, cfg: CalibrationConfig):
        self.obs, self.use, self.cfg, self.M = obs, use, cfg, M
        P = len(usable)
        self.up = np.nonzero(usable)[0]
        self.pt_index = np.full((P, 2), -1)
        self.pt_index[self.up] = np.arange(2 * len(self.up)).reshape(-1, 2)
        self.n_cam = M.shape[1]
        self.n = self.n_cam + 3 * 2 * len(self.up)
        self.blocks = [M[c * 15:(c + 1) * 15].toarray() for c in range(M.shape[0] // 15)]

    def linearize(self, cams, X):
        """``(J, r, n_img)``: Jacobian (m, n), whitened residuals (m,), image rows first."""
        obs, cfg, n_cam, pt_index, up = self.obs, self.cfg, self.n_cam, self.pt_index, self.up
        rows, cols, vals, r = [], [], [], []
        row = 0
        for c in range(len(cams)):
            m = self.use[c]
            if not m.any():
                continue
            pk = np.argwhere(m)  # (n_obs, 2) = (p, k)
            Xo = X[pk[:, 0], pk[:, 1]]
            xy, Jc, JX = project_camera_jacobian(cams[c], Xo)
            v = obs.xy[c][m] - xy  # (n_obs, 2)
            Jfree = Jc.reshape(-1, 15) @ self.blocks[c]  # (2n, n_cam)
            nobs = len(pk)
            rr = row + np.arange(2 * nobs)
            nz = np.nonzero(Jfree.any(axis=0))[0]
            rows.append(np.repeat(rr, len(nz)))
            cols.append(np.tile(nz, 2 * nobs))
            vals.append(Jfree[:, nz].ravel())
            pc = n_cam + 3 * pt_index[pk[:, 0], pk[:, 1]]
            rows.append(np.repeat(rr, 3))
            cols.append((np.repeat(pc, 2)[:, None] + np.arange(3)).ravel())
            vals.append(JX.reshape(-1, 3).ravel())
            r.append(v.ravel() / cfg.sigma_px)
            row += 2 * nobs
        n_img = row
        # bar lengths
        A, B = X[up, 0], X[up, 1]
        d = A - B
        L = np.linalg.norm(d, axis=1)
        u = d / L[:, None]
        rr = row + np.arange(len(up))
        for k, sgn in ((0, 1.0), (1, -1.0)):
            pc = n_cam + 3 * pt_index[up, k]
            rows.append(np.repeat(rr, 3))
            cols.append((pc[:, None] + np.arange(3)).ravel())
            vals.append((sgn * u).ravel() * cfg.sigma_px / cfg.sigma_length)
        r.append((obs.length - L) / cfg.sigma_length)
        row += len(up)
        J = sp.csr_matrix((np.concatenate(vals) / cfg.sigma_px,
                           (np.concatenate(rows), np.concatenate(cols))), shape=(row, self.n))
        return J, np.concatenate(r), n_img

    def step(self, cams, X, dx):
        """Cameras and targets moved by ``dx`` (n,)."""
        Xn = X.copy()
        Xn[self.up] = X[self.up] + dx[self.n_cam:].reshape(-1, 2, 3)
        return _moved(cams, self.M, dx[:self.n_cam]), Xn


def _levenberg_marquardt(problem: _BarProblem, cams, X0, max_iterations: int):
    """Levenberg-Marquardt on the sparse normal equations.

    Returns the cameras, targets, final ``J``, ``r``, ``n_img`` and the
    :class:`LMDiagnostics`.
    """
    J, r, n_img = problem.linearize(cams, X0)
    cost = r @ r
    history = [float(cost)]
    lam = 1e-3
    ok, message, it = False, "iteration limit", 0
    while it < max_iterations:
        it += 1
        N = (J.T @ J).tocsc()
        g = J.T @ r
        damp = N.diagonal()
        improved = False
        for _ in range(10):
            try:
                dx = splu((N + sp.diags(lam * np.maximum(damp, 1e-12))).tocsc()).solve(g)
            except RuntimeError:
                lam *= 10
                continue
            c2, X2 = problem.step(cams, X0, dx)
            J2, r2, _ = problem.linearize(c2, X2)
            cost2 = r2 @ r2
            if np.isfinite(cost2) and cost2 < cost:
                step_small = np.max(np.abs(dx)) < 1e-10 or (cost - cost2) < 1e-10 * cost
                cams, X0, J, r, cost = c2, X2, J2, r2, cost2
                history.append(float(cost))
                lam = max(lam / 10, 1e-12)
                improved = True
                break
            lam *= 10
        if not improved:
            ok, message = True, "converged (no further decrease)"
            break
        if step_small:
            ok, message = True, "converged"
            break
    report = LMDiagnostics(it, ok, message, tuple(history), float(lam), J.shape[0], J.shape[1])
    return cams, X0, J, r, n_img, report


class _Precision(NamedTuple):
    sigma0: float
    cov: np.ndarray  # (n_cam, n_cam) of the free camera parameters
    w: np.ndarray    # (C, P, 2) normalised residuals of the used observations, NaN elsewhere


def _precision(J, r, n_img, n_cam, use) -> _Precision:
    """sigma0, the camera covariance and the redundancy-normalised residuals for data snooping."""
    m, n = J.shape
    sigma0 = float(np.sqrt((r @ r) / max(m - n, 1)))
    N = (J.T @ J).toarray()
    try:
        Q = np.linalg.inv(N)
    except np.linalg.LinAlgError:
        Q = np.linalg.pinv(N)
    cov = sigma0**2 * Q[:n_cam, :n_cam]
    Jd = J.toarray()
    qvv = 1.0 - np.sum((Jd @ Q) * Jd, axis=1)  # redundancy numbers (whitened, unit weights)
    w_coord = np.abs(r[:n_img]) / (sigma0 * np.sqrt(np.maximum(qvv[:n_img], 1e-12)))
    w = np.full(use.shape, np.nan)
    w[use] = w_coord.reshape(-1, 2).max(axis=1)
    return _Precision(sigma0, cov, w)
