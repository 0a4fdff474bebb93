"""Reference-bar calibration: targets, bar observations, orientation, bundle adjustment.

The method of Maas (1998), used by the paper (section 2.1): a bar with two
retro-reflective targets a known distance apart is moved through the object
space; the targets are measured in every image by grey-value-weighted
centroids, and a self-calibrating bundle adjustment solves every camera's
exterior and interior orientation and lens distortion together with the 3-D
targets, the known bar length entering as a weighted pseudo-observation.

Pipeline::

    detect_targets(image)          -> Targets (candidates with quality)
    bar_observations(targets, ...) -> BarObservations (C, P, 2, 2), which is which
    initial_rig(obs, ...)          -> Rig (relative orientation to the center camera)
    bundle_adjust(obs, rig, ...)   -> Calibration (rig, precision, rejections)
    calibrate_bar(images, ...)     -> all of the above

Convention: the datum of the adjustment is the reference (center) camera,
whose pose is fixed at ``R = I, t = 0``, and the scale is the bar length; the
world frame of the result is therefore that camera's frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import NamedTuple

import cv2
import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from .camera import Camera, Rig, default_template, distort_with_jacobian
from .errors import MocaplabError, ShapeError
from .geometry import fundamental_from_cameras, intersect
from .rotations import matrix_from_rotvec, skew

__all__ = [
    "BarObservations",
    "Calibration",
    "CalibrationConfig",
    "CalibrationError",
    "TargetConfig",
    "Targets",
    "bar_observations",
    "bundle_adjust",
    "calibrate_bar",
    "detect_targets",
    "initial_rig",
    "perturbed_rig",
]


class CalibrationError(MocaplabError):
    """The bar sequence cannot give a rig (too few positions, degenerate geometry, ...)."""


# -- targets --------------------------------------------------------------------------
@dataclass(frozen=True)
class TargetConfig:
    k_sigma: float = 6.0          # threshold = local background + k_sigma * noise
    min_contrast: float = 40.0    # peak above background, grey levels
    min_area: int = 4             # pixels above the threshold
    max_area: int = 400
    min_roundness: float = 0.65   # sqrt(smaller / larger second moment); a disc is 1
    max_fill: float = 1.35        # area / (pi a b) of the moment ellipse; ragged blobs exceed it
    background_size: int = 31     # box size of the background estimate, pixels


# Reasons a candidate is rejected.
ACCEPTED, SMALL, LARGE, ELONGATED, FAINT, BORDER, RAGGED = range(7)
REASONS = ("accepted", "too small", "too large", "elongated", "faint", "on the border", "ragged")


@dataclass(frozen=True)
class Targets:
    """Target candidates of one image.

    xy (K, 2) grey-value-weighted centroids; area (K,) pixels above the
    threshold; peak (K,) grey level above background; roundness (K,);
    reason (K,) 0 for accepted, else a code of ``REASONS``.
    """

    xy: np.ndarray
    area: np.ndarray
    peak: np.ndarray
    roundness: np.ndarray
    reason: np.ndarray

    @property
    def accepted(self) -> np.ndarray:
        return self.xy[self.reason == ACCEPTED]


def detect_targets(image, config: TargetConfig = TargetConfig()) -> Targets:
    """Bright blobs with sub-pixel centroids, size and roundness checks.

    Parameters
    ----------
    image : ndarray of uint8, shape (H, W)

    Returns
    -------
    Targets

    Notes
    -----
    Over the pixels of a blob above the threshold ``t`` the centroid is
    ``x_c = sum((g - t) x) / sum(g - t)`` (a grey-value-weighted centroid,
    e.g. Luhmann et al., Close-Range Photogrammetry, section 5.4.2); the local
    background is a box median and the noise the median absolute deviation.
    """
    img = np.asarray(image)
    if img.ndim != 2:
        raise ShapeError(f"image: expected shape (H, W), got {img.shape}")
    H, W = img.shape
    # Background from a quarter-size median; noise from its residuals (MAD).
    k = config.background_size | 1
    small = cv2.resize(img, (W // 4, H // 4), interpolation=cv2.INTER_AREA)
    bg_small = cv2.medianBlur(small, max(3, (k // 4) | 1)).astype(np.float32)
    resid = small.astype(np.float32) - bg_small
    # averaging 4x4 pixels divides the noise by 4
    sigma = 4.0 * 1.4826 * float(np.median(np.abs(resid - np.median(resid)))) + 0.5
    lift = max(config.k_sigma * sigma, 0.5 * config.min_contrast)
    bg = cv2.resize(bg_small, (W, H), interpolation=cv2.INTER_LINEAR)
    t = bg + lift
    g = img.astype(np.float32)
    mask = (g > t).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        e = np.zeros((0,))
        return Targets(np.zeros((0, 2)), e, e, e, e.astype(int))
    ys, xs = np.nonzero(labels)
    lab = labels[ys, xs]
    w = (g[ys, xs] - t[ys, xs]).astype(np.float64)
    s0 = np.bincount(lab, w, n)[1:]
    sx = np.bincount(lab, w * xs, n)[1:]
    sy = np.bincount(lab, w * ys, n)[1:]
    cx, cy = sx / s0, sy / s0
    dx = xs - cx[lab - 1]
    dy = ys - cy[lab - 1]
    mxx = np.bincount(lab, w * dx * dx, n)[1:] / s0
    myy = np.bincount(lab, w * dy * dy, n)[1:] / s0
    mxy = np.bincount(lab, w * dx * dy, n)[1:] / s0
    tr, det = mxx + myy, mxx * myy - mxy**2
    disc = np.sqrt(np.maximum(tr**2 / 4 - det, 0))
    l1, l2 = tr / 2 + disc, np.maximum(tr / 2 - disc, 0)
    roundness = np.sqrt(l2 / np.maximum(l1, 1e-12))
    peak = np.zeros(n)
    np.maximum.at(peak, lab, (g[ys, xs] - bg[ys, xs]).astype(np.float64))
    peak = peak[1:]
    area = stats[1:, cv2.CC_STAT_AREA].astype(np.float64)
    # unweighted moments for the fill ratio of ragged shapes
    fill = area / (np.pi * 4 * np.sqrt(np.maximum(l1 * l2, 1e-12)) + 1e-12)
    x0, y0 = stats[1:, cv2.CC_STAT_LEFT], stats[1:, cv2.CC_STAT_TOP]
    x1 = x0 + stats[1:, cv2.CC_STAT_WIDTH]
    y1 = y0 + stats[1:, cv2.CC_STAT_HEIGHT]
    reason = np.full(n - 1, ACCEPTED)
    reason[fill > config.max_fill * 4] = RAGGED
    reason[roundness < config.min_roundness] = ELONGATED
    reason[peak < config.min_contrast] = FAINT
    reason[area > config.max_area] = LARGE
    reason[area < config.min_area] = SMALL
    reason[(x0 <= 0) | (y0 <= 0) | (x1 >= W) | (y1 >= H)] = BORDER
    return Targets(np.stack([cx, cy], 1), area, peak, roundness, reason)


# -- bar observations ----------------------------------------------------------------------
@dataclass(frozen=True)
class BarObservations:
    """Image coordinates of both targets of every bar position in every camera.

    Attributes
    ----------
    xy : ndarray, shape (C, P, 2, 2)
        ``xy[c, p, k]`` is target k of position p in camera c; NaN where not
        observed.  Within a position, target 0 is the same physical target in
        every camera.
    length : float
        The known bar length, metres.
    names : tuple of str
        Camera names.
    """

    xy: np.ndarray
    length: float
    names: tuple[str, ...]

    @property
    def seen(self) -> np.ndarray:
        """(C, P, 2) bool."""
        return np.all(np.isfinite(self.xy), axis=-1)

    def subset(self, positions) -> BarObservations:
        return replace(self, xy=self.xy[:, positions])


def _order(pair: np.ndarray) -> np.ndarray:
    """Order two points by x when the bar runs more across than down the image, else by y."""
    d = pair[1] - pair[0]
    key = 0 if abs(d[0]) >= abs(d[1]) else 1
    return pair if pair[0, key] <= pair[1, key] else pair[::-1]


def _epi_dist(F, a, b):
    """Distance of points b (N, 2) to the epipolar lines of a (N, 2) under F (pixels)."""
    ha = np.concatenate([a, np.ones((len(a), 1))], 1)
    hb = np.concatenate([b, np.ones((len(b), 1))], 1)
    lines = ha @ F.T
    return np.abs(np.sum(hb * lines, 1)) / np.linalg.norm(lines[:, :2], axis=1)


def bar_observations(detections, length: float, names, *, rig: Rig | None = None,
                     reference: int | None = None, max_epipolar_px: float = 4.0
                     ) -> BarObservations:
    """Pair the two targets in each image and match them across cameras.

    Parameters
    ----------
    detections : sequence over positions of sequences over cameras of (K, 2) arrays
        Accepted target candidates (``Targets.accepted``).
    length : float
        Bar length, metres.
    names : sequence of str
        Camera names.
    rig : Rig, optional
        Approximate cameras.  Without them only images with exactly two
        candidates are used, ordered by an image-direction heuristic; with
        them every camera's candidates are matched to the reference camera's
        targets along epipolar lines, which settles the order and rejects
        stray reflections.
    reference : int, optional
        The camera whose ordering defines target 0 (default: the middle one).
    """
    P = len(detections)
    C = len(names)
    ref = default_template(C) if reference is None else reference
    xy = np.full((C, P, 2, 2), np.nan)
    if rig is None:
        for p, per_cam in enumerate(detections):
            for c, d in enumerate(per_cam):
                if len(d) == 2:
                    xy[c, p] = _order(np.asarray(d, dtype=np.float64))
        return BarObservations(xy, float(length), tuple(names))
    # undistorted pixel coordinates make epipolar lines straight
    und = [[rig[c].undistort_pixels(np.asarray(d, np.float64).reshape(-1, 2)) for c, d in
            enumerate(per)] for per in detections]
    Fs = {(r, c): fundamental_from_cameras(rig[r], rig[c]) for r in range(C) for c in range(C)
          if r != c}
    for p in range(P):
        cand = [np.asarray(detections[p][c], np.float64).reshape(-1, 2) for c in range(C)]
        # a reference camera that shows both targets, preferably without strays
        order = sorted(range(C), key=lambda c: (len(cand[c]) != 2, len(cand[c]) < 2, c != ref))
        r = order[0]
        if len(cand[r]) < 2:
            continue
        best = None
        pairs = [(i, j) for i in range(len(cand[r])) for j in range(len(cand[r])) if i != j]
        for i, j in pairs:
            total, assign = 0.0, {r: (i, j)}
            for c in range(C):
                if c == r or len(cand[c]) == 0:
                    continue
                F = Fs[(r, c)]
                d0 = _epi_dist(F, np.repeat(und[p][r][[i]], len(cand[c]), 0), und[p][c])
                d1 = _epi_dist(F, np.repeat(und[p][r][[j]], len(cand[c]), 0), und[p][c])
                a = int(np.argmin(d0))
                b = int(np.argmin(np.where(np.arange(len(d1)) == a, np.inf, d1))) \
                    if len(d1) > 1 else -1
                ok0 = d0[a] < max_epipolar_px
                ok1 = b >= 0 and d1[b] < max_epipolar_px
                # a single target is kept only when it is unambiguous
                assign[c] = (a if ok0 else -1, b if ok1 else -1)
                total += (d0[a] if ok0 else max_epipolar_px) + (d1[b] if ok1 else max_epipolar_px)
            if best is None or total < best[0]:
                best = (total, assign)
        if best is None:
            continue
        for c, (a, b) in best[1].items():
            if a >= 0:
                xy[c, p, 0] = cand[c][a]
            if b >= 0:
                xy[c, p, 1] = cand[c][b]
        # each target must be in two cameras at least
        for k in range(2):
            if np.sum(np.isfinite(xy[:, p, k, 0])) < 2:
                xy[:, p, k] = np.nan
    return BarObservations(xy, float(length), tuple(names))


# -- initial orientation ----------------------------------------------------------------------
def _approx_camera(name, size, focal, dist=None) -> Camera:
    w, h = size
    return Camera(name, w, h, focal, focal, (w - 1) / 2, (h - 1) / 2,
                  tuple(dist) if dist is not None else (0.0,) * 5)


def initial_rig(obs: BarObservations, sizes, focal: float | list[float], *,
                reference: int | None = None, rng=0) -> Rig:
    """Relative orientation of every camera to the reference camera, scaled by the bar.

    From approximate interiors (principal point at the image centre, focal
    length ``focal``), the essential matrix of each camera with the
    reference (RANSAC, Nister's five-point solver in OpenCV) gives its
    rotation and the direction of its baseline; the bar length gives the
    baseline's length (median over positions).  No 3-D coordinates are needed.

    Raises
    ------
    CalibrationError
        When a camera shares too few targets with the reference camera.
    """
    C = len(obs.names)
    ref = default_template(C) if reference is None else reference
    focals = focal if isinstance(focal, list | tuple) else [float(focal)] * C
    cams = [_approx_camera(n, sizes[c], focals[c]) for c, n in enumerate(obs.names)]
    out = list(cams)
    for c in range(C):
        if c == ref:
            continue
        both = obs.seen[c] & obs.seen[ref]  # (P, 2)
        pos = np.nonzero(both.all(axis=1))[0]
        if len(pos) < 8:
            raise CalibrationError(
                f"camera {obs.names[c]!r} sees both targets together with the reference camera "
                f"{obs.names[ref]!r} at only {len(pos)} bar positions (need 8): move the bar "
                "where both cameras see it")
        a = cams[ref].pixel_to_normalized(obs.xy[ref, pos].reshape(-1, 2))
        b = cams[c].pixel_to_normalized(obs.xy[c, pos].reshape(-1, 2))
        cv2.setRNGSeed(int(rng) if not isinstance(rng, np.random.Generator) else 0)
        E, mask = cv2.findEssentialMat(a, b, np.eye(3), method=cv2.RANSAC, prob=0.9999,
                                       threshold=3.0 / focals[c])
        if E is None or E.shape != (3, 3):
            E = E[:3] if E is not None and E.shape[0] > 3 else None
        if E is None:
            raise CalibrationError(f"camera {obs.names[c]!r}: no relative orientation found; "
                                   "check the focal length guess and the target detections")
        _, R, t, mask = cv2.recoverPose(E, a, b, np.eye(3), mask=mask)
        t = t.ravel()
        # scale the baseline by the bar: triangulate both targets, compare lengths
        P0 = np.hstack([np.eye(3), np.zeros((3, 1))])
        P1 = np.hstack([R, t[:, None]])
        X = cv2.triangulatePoints(P0, P1, a.T, b.T)
        X = (X[:3] / X[3]).T.reshape(-1, 2, 3)
        L = np.linalg.norm(X[:, 0] - X[:, 1], axis=1)
        good = mask.ravel().reshape(-1, 2).all(axis=1) & np.isfinite(L) & (L > 0)
        if good.sum() < 5:
            raise CalibrationError(f"camera {obs.names[c]!r}: the relative orientation explains "
                                   f"only {good.sum()} bar positions; check the focal guess")
        s = obs.length / np.median(L[good])
        out[c] = cams[c].with_pose(R, t * s)
    return Rig(tuple(out))


# -- bundle adjustment ----------------------------------------------------------------------------
PARAM_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz", "fx", "fy", "cx", "cy",
               "k1", "k2", "p1", "p2", "k3")


@dataclass(frozen=True)
class CalibrationConfig:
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


@dataclass
class Calibration:
    """Result of :func:`bundle_adjust`.

    Attributes
    ----------
    rig : Rig
    points : ndarray, shape (P, 2, 3)
        Adjusted targets (NaN where a position was not used).
    sigma0 : float
        A-posteriori standard deviation of unit weight.
    param_names : list of str
        ``"<camera>.<parameter>"`` of every free camera parameter.
    param_values, param_std : ndarray, shape (n,)
    param_corr : ndarray, shape (n, n)
        Correlations of the free camera parameters.
    residuals : ndarray, shape (C, P, 2, 2)
        Observed minus computed image coordinates, pixels (NaN unused).
    rejected : ndarray of bool, shape (C, P, 2)
        Observations removed by data snooping.
    bar_lengths : ndarray, shape (P,)
        Adjusted distances between the targets.
    iterations : int
    success : bool
    message : str
    warnings : list of str
    """

    rig: Rig
    points: np.ndarray
    sigma0: float
    param_names: list
    param_values: np.ndarray
    param_std: np.ndarray
    param_corr: np.ndarray
    residuals: np.ndarray
    rejected: np.ndarray
    bar_lengths: np.ndarray
    iterations: int
    success: bool
    message: str
    cov_cameras: np.ndarray = field(repr=False, default=None)
    warnings: list = field(default_factory=list)
    config: CalibrationConfig = field(default_factory=CalibrationConfig)

    def std_of(self, camera: str, param: str) -> float:
        """A-posteriori standard deviation of one camera parameter (NaN if fixed)."""
        key = f"{camera}.{param}"
        return float(self.param_std[self.param_names.index(key)]) if key in self.param_names \
            else float("nan")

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


def _camera_vector(cam: Camera) -> np.ndarray:
    return np.array([*cam.rotvec, *cam.tvec, cam.fx, cam.fy, cam.cx, cam.cy, *cam.dist[:2],
                     cam.dist[2], cam.dist[3], cam.dist[4]])


def _camera_from_vector(cam: Camera, v) -> Camera:
    return replace(cam, rotvec=tuple(v[0:3]), tvec=tuple(v[3:6]), fx=v[6], fy=v[7], cx=v[8],
                   cy=v[9], dist=(v[10], v[11], v[12], v[13], v[14]))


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

    Returns ``xy`` (N, 2), ``J_cam`` (N, 2, 15) in the order of ``PARAM_NAMES``
    and ``J_X`` (N, 2, 3).
    """
    v = _camera_vector(cam)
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


class _Layout:
    """Which camera parameters are free, and how they map to the full 15 per camera."""

    def __init__(self, rig: Rig, cfg: CalibrationConfig, ref: int):
        self.C = len(rig)
        self.names = []
        cols = []  # (camera, full index, free index, factor)
        n = 0
        for c, cam in enumerate(rig):
            free = []
            if c != ref:
                free += list(range(6))
            if cfg.fixed_aspect:
                free.append(("f",))
            else:
                free += [6, 7]
            if cfg.principal_point:
                free += [8, 9]
            for d in cfg.distortion:
                free.append(PARAM_NAMES.index(d))
            for f in free:
                if f == ("f",):
                    aspect = cam.fy / cam.fx
                    cols.append((c, 6, n, 1.0))
                    cols.append((c, 7, n, aspect))
                    self.names.append(f"{cam.name}.f")
                else:
                    cols.append((c, f, n, 1.0))
                    self.names.append(f"{cam.name}.{PARAM_NAMES[f]}")
                n += 1
        self.n = n
        rows = [c * 15 + i for c, i, _, _ in cols]
        self.M = sp.csr_matrix(([f for *_, f in cols], (rows, [j for _, _, j, _ in cols])),
                               shape=(15 * self.C, n))


def bundle_adjust(obs: BarObservations, rig: Rig, config: CalibrationConfig = CalibrationConfig(),
                  *, points=None) -> Calibration:
    """Self-calibrating bundle adjustment with the bar length as a pseudo-observation.

    Unknowns: every camera's exterior orientation (but the datum camera's),
    interior orientation and the free distortion terms of ``config``, and the
    two targets of every bar position.  Observations: target image
    coordinates (``sigma_px``) and one bar length per position
    (``sigma_length``), weighted ``p = sigma0^2 / sigma^2`` (the paper's
    eq. 12).  Levenberg-Marquardt on the sparse normal equations, then Baarda
    data snooping: the observation with the largest normalised residual
    ``w = v / (sigma0 sqrt(q_vv))`` above ``critical_w`` is removed and the
    adjustment repeated.

    Returns
    -------
    Calibration
    """
    cfg = config
    C = len(rig)
    ref = default_template(C) if cfg.reference is None else cfg.reference
    seen = obs.seen.copy()
    # positions with both targets measured in two cameras at least
    usable = (seen.sum(axis=0) >= 2).all(axis=1)
    if usable.sum() < 6:
        raise CalibrationError(f"only {usable.sum()} bar positions show both targets in two "
                               "cameras (need 6, better 50 or more spread through the volume)")
    if points is None:
        X0 = intersect(rig, obs.xy.reshape(C, -1, 2)).xyz.reshape(-1, 2, 3)
    else:
        X0 = np.asarray(points, dtype=np.float64).copy()
    usable &= np.isfinite(X0).all(axis=(1, 2))
    warnings = _geometry_warnings(obs, X0, usable)
    rejected = np.zeros_like(seen)
    lay = _Layout(rig, cfg, ref)
    cams = list(rig)
    total_iter = 0
    message = ""
    for _round in range(cfg.max_rejections + 1):
        use = seen & ~rejected & usable[None, :, None]
        cams, X0, it, ok, message, lin = _lm(obs, cams, X0, use, usable, lay, cfg)
        total_iter += it
        if not cfg.snooping:
            break
        w = lin["w"]
        if not np.isfinite(w).any() or np.nanmax(w) < cfg.critical_w:
            break
        c, p, k = np.unravel_index(np.nanargmax(w), w.shape)
        rejected[c, p, k] = True
        # a target left in fewer than two cameras cannot be measured any more
        left = (seen & ~rejected)[:, p, k].sum()
        if left < 2:
            usable[p] = False
    use = seen & ~rejected & usable[None, :, None]
    r = Rig(tuple(cams), {"source": "mocaplab bar calibration", "sigma0": lin["sigma0"]})
    res = np.full(obs.xy.shape, np.nan)
    res[use] = lin["v_img"]
    lengths = np.where(usable, np.linalg.norm(X0[:, 0] - X0[:, 1], axis=1), np.nan)
    pts = np.where(usable[:, None, None], X0, np.nan)
    corr = lin["cov"] / np.outer(lin["std"], lin["std"])
    # values of the free parameters ("<camera>.f" is fx; fy follows it)
    vals = np.array([_camera_vector(cams[rig.index(name.split(".")[0])])[
        6 if name.endswith(".f") else PARAM_NAMES.index(name.split(".")[1])]
        for name in lay.names])
    if lin["sigma0"] > 3.0 or not ok:
        warnings.append(
            f"sigma0 = {lin['sigma0']:.2f} ({message}): the adjustment does not explain the "
            f"observations down to the a-priori sigma of {cfg.sigma_px} px; check the focal "
            "length guess, the bar length, the target detections and sigma_px")
    big = np.argwhere(np.triu(np.abs(corr) > 0.95, 1))
    for i, j in big[:10]:
        warnings.append(f"high correlation {corr[i, j]:+.3f} between {lay.names[i]} and "
                        f"{lay.names[j]}: the bar positions do not separate them well")
    return Calibration(r, pts, lin["sigma0"], lay.names, vals, lin["std"], corr, res, rejected,
                       lengths, total_iter, ok, message, lin["cov"], warnings, cfg)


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


def _lm(obs, cams, X0, use, usable, lay, cfg):
    """Levenberg-Marquardt on the stacked normal equations; returns cams, points, diagnostics."""
    C = len(cams)
    P = X0.shape[0]
    pt_index = np.full((P, 2), -1)
    up = np.nonzero(usable)[0]
    pt_index[up] = np.arange(2 * len(up)).reshape(-1, 2)
    n_cam = lay.n
    n = n_cam + 3 * 2 * len(up)

    def build(cams, X):
        rows, cols, vals, r = [], [], [], []
        row = 0
        for c in range(C):
            m = use[c]
            if not m.any():
                continue
            pk = np.argwhere(m)  # (n_obs, 2) = (p, k)
            Xo = X[pk[:, 0], pk[:, 1]]
            xy, Jc, JX = project_camera_jacobian(cams[c], Xo)
            v = obs.xy[c][m] - xy  # (n_obs, 2)
            Jfree = (Jc.reshape(-1, 15) @ lay.M[c * 15:(c + 1) * 15].toarray())  # (2n, n_cam)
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
                           (np.concatenate(rows), np.concatenate(cols))), shape=(row, n))
        return J, np.concatenate(r), n_img

    def apply(cams, X, dx):
        full = lay.M @ dx[:n_cam]
        new = [_camera_from_vector(cm, _camera_vector(cm) + full[c * 15:(c + 1) * 15])
               for c, cm in enumerate(cams)]
        Xn = X.copy()
        Xn[up] = X[up] + dx[n_cam:].reshape(-1, 2, 3)
        return new, Xn

    J, r, n_img = build(cams, X0)
    cost = r @ r
    lam = 1e-3
    ok, message, it = False, "iteration limit", 0
    while it < cfg.max_iterations:
        it += 1
        N = (J.T @ J).tocsc()
        g = J.T @ r
        diag = N.diagonal()
        improved = False
        for _ in range(10):
            try:
                dx = splu((N + sp.diags(lam * np.maximum(diag, 1e-12))).tocsc()).solve(g)
            except RuntimeError:
                lam *= 10
                continue
            c2, X2 = apply(cams, X0, dx)
            J2, r2, _ = build(c2, X2)
            cost2 = r2 @ r2
            if np.isfinite(cost2) and cost2 < cost:
                step_small = np.max(np.abs(dx)) < 1e-10 or (cost - cost2) < 1e-10 * cost
                cams, X0, J, r, cost = c2, X2, J2, r2, cost2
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
    # precision: sigma0, covariance, redundancy numbers for data snooping
    m = len(r)
    sigma0 = float(np.sqrt(cost / max(m - n, 1)))
    N = (J.T @ J).toarray()
    try:
        Q = np.linalg.inv(N)
    except np.linalg.LinAlgError:
        Q = np.linalg.pinv(N)
    cov = sigma0**2 * Q[:n_cam, :n_cam]
    std = np.sqrt(np.maximum(np.diag(cov), 0))
    Jd = J.toarray()
    qvv = 1.0 - np.sum((Jd @ Q) * Jd, axis=1)  # redundancy numbers (whitened, unit weights)
    v_img = -r[:n_img].reshape(-1, 2) * cfg.sigma_px  # observed minus computed, pixels
    w_coord = np.abs(r[:n_img]) / (sigma0 * np.sqrt(np.maximum(qvv[:n_img], 1e-12)))
    w_obs = w_coord.reshape(-1, 2).max(axis=1)
    w = np.full(use.shape, np.nan)
    w[use] = w_obs
    v_img = obs.xy[use] - np.concatenate([project_camera_jacobian(cams[c], X0[use[c]])[0]
                                          for c in range(C) if use[c].any()])
    return cams, X0, it, ok, message, {"sigma0": sigma0, "cov": cov, "std": std, "w": w,
                                       "v_img": v_img}


class BarCalibration(NamedTuple):
    """What :func:`calibrate_bar` found: the adjustment and every step before it."""

    calibration: Calibration
    observations: BarObservations
    detections: list
    initial: Rig


def perturbed_rig(cal: Calibration, delta) -> Rig:
    """The calibrated rig with its free parameters (``cal.param_names``) moved by ``delta``."""
    ref = default_template(len(cal.rig)) if cal.config.reference is None else cal.config.reference
    lay = _Layout(cal.rig, cal.config, ref)
    full = lay.M @ np.asarray(delta, dtype=np.float64)
    return Rig(tuple(_camera_from_vector(cm, _camera_vector(cm) + full[c * 15:(c + 1) * 15])
                     for c, cm in enumerate(cal.rig)), cal.rig.meta)


def calibrate_bar(images, length: float, names, *, focal: float, config: CalibrationConfig =
                  CalibrationConfig(), targets: TargetConfig = TargetConfig()) -> BarCalibration:
    """From bar images (P, C, H, W) to a calibrated rig: detection, matching, orientation, adjustment.

    Returns
    -------
    BarCalibration
        ``calibration`` (the adjustment), ``observations``, ``detections``
        (per position and camera, every candidate with its quality) and the
        ``initial`` rig of the relative orientation.
    """
    images = np.asarray(images)
    if images.ndim != 4:
        raise ShapeError(f"images: expected shape (P, C, H, W), got {images.shape}")
    P, C, H, W = images.shape
    if P < 10:
        raise CalibrationError(f"{P} bar positions are too few (need 10, better 50 or more)")
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=2) as pool:  # OpenCV and numpy release the GIL
        flat = list(pool.map(lambda pc: detect_targets(images[pc[0], pc[1]], targets),
                             [(p, c) for p in range(P) for c in range(C)]))
    det = [flat[p * C:(p + 1) * C] for p in range(P)]
    acc = [[d.accepted for d in per] for per in det]
    rough = bar_observations(acc, length, names)
    rig0 = initial_rig(rough, [(W, H)] * C, focal, reference=config.reference)
    obs = bar_observations(acc, length, names, rig=rig0, reference=config.reference)
    first = bundle_adjust(obs, rig0, replace(config, snooping=False, distortion=()))
    # re-match with the better rig (distortion still unknown: generous tolerance)
    obs = bar_observations(acc, length, names, rig=first.rig, reference=config.reference)
    cal = bundle_adjust(obs, first.rig, config)
    if config.estimate_sigma and not 0.8 < cal.sigma0 < 1.25:
        # variance component estimation: the image sigma the data show, one more adjustment
        config = replace(config, sigma_px=config.sigma_px * cal.sigma0)
        cal = bundle_adjust(obs, cal.rig, config, points=cal.points)
    for cam in cal.rig:
        if abs(cam.fx / focal - 1) > 0.3:
            cal.warnings.append(f"camera {cam.name!r}: the adjusted focal length {cam.fx:.1f} px is "
                                f"far from the guess {focal:.1f} px; if the rig looks wrong, "
                                "calibrate again with a better guess")
    if cal.sigma0 > 3.0:
        raise CalibrationError(f"the bundle adjustment does not fit (sigma0 = {cal.sigma0:.2f}): "
                               "check the focal length guess, the bar length and sigma_px")
    return BarCalibration(cal, obs, det, rig0)
