"""Model-guided re-acquisition of tracked points hidden by occlusion.

The paper's own result shows the weak point of fitting to tracked points: a
limb that the cameras lose (the arm behind the body) loses its trajectories,
and the fitted limb then lags (section 5).  Here the fitted model closes the
loop.  A point attached to its body part in the clicked frame (section 4.2)
is carried by the part's fitted motion, so the model predicts where the point
is in every frame, whether it was tracked there or not, and which cameras see
it (facing them and not hidden by another part).  Where the tracking lost it
and the model says it is visible again, the matcher looks for it:

1. temporal least squares matching in one camera from the last frame the
   point was observed in (its patch there) to the predicted position, with
   the patch's affine distortion predicted by the part's motion (the point's
   tangent plane carried by the part and projected);
2. spatial least squares matching from that camera into every other camera
   that sees the point, on the epipolar line (the multiphoto geometric
   constraint, as in tracking, section 2.3);
3. forward intersection with the matcher's covariances; the point is
   accepted if at least two rays meet (a-posteriori sigma0), and the result
   lies near the prediction.

Frames are processed outward from the clicked one, so a point re-acquired in
frame k is the template of frame k + 1 (it is tracked again).  The
re-acquired points become observations of those frames (attractors and
attached points) and the frames are refitted (:func:`fit_sequence`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numba
import numpy as np

from ..body.model import BodyModel
from ..camera import Camera
from ..compiled import FASTMATH
from ..errors import ConfigError
from ..geometry import epipolar_tangents, intersect
from ..lsm import LSMConfig, match, prefilter_region
from .layout import BodyState
from .observations import Pose
from .silhouettes import line_exponents

__all__ = ["ReacquireConfig", "predicted_points", "reacquire", "segment_field_bounds",
           "visible_cameras"]

# Bytes of frames kept in memory while re-acquiring, as decoded and as the matcher's spline
# coefficients (9 bytes a pixel): the frame being searched and the last rows its points were
# seen in, least recently used out (seven frames of four 1920x1080 cameras, the whole studio
# walk of 30 frames: its points were last seen in any of the rows before, and with eight
# frames kept each was decoded 50 times)
CACHE_BYTES = 512 * 2**20


@dataclass(frozen=True)
class ReacquireConfig:
    """How hidden points are re-acquired.

    Attributes
    ----------
    lsm : LSMConfig
        The temporal and spatial matches.
    min_ncc : float
        Lowest correlation of a match accepted.
    max_image_px : float
        How far (pixels) a temporal match may land from the model's prediction.
    max_distance : float
        Metres: how far the intersected point may be from the prediction.
    occlusion_margin : float
        Metres: the body must not be on a camera's ray to the point closer
        than this to the point (else the point is hidden from that camera).
    occlusion_reach : float
        Metres: how far along that ray the body is looked for.
    max_sigma0 : float
        The intersection's largest a-posteriori sigma0 (dimensionless).
    min_image_sigma_px : float
        Floor under every image sigma in the intersection.
    passes : int
        Rounds of re-acquisition and refitting.
    """

    lsm: LSMConfig = field(default_factory=LSMConfig)
    min_ncc: float = 0.8
    max_image_px: float = 4.0
    max_distance: float = 0.03
    occlusion_margin: float = 0.025
    occlusion_reach: float = 0.8
    max_sigma0: float = 4.0
    min_image_sigma_px: float = 0.02
    passes: int = 1

    def __post_init__(self):
        for name in ("max_image_px", "max_distance", "occlusion_margin", "occlusion_reach",
                     "max_sigma0", "min_image_sigma_px"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
                raise ConfigError(f"ReacquireConfig.{name}: expected a positive number, got {v!r}")
        if not -1.0 <= self.min_ncc <= 1.0:
            raise ConfigError(f"ReacquireConfig.min_ncc: expected a number in [-1, 1], got "
                              f"{self.min_ncc!r}")
        if not isinstance(self.passes, int) or self.passes < 1:
            raise ConfigError(f"ReacquireConfig.passes: expected an integer >= 1, got "
                              f"{self.passes!r}")


def _first_per_part(parts, *keys, n: int) -> np.ndarray:
    """The sorted indices of at most ``n`` entries of each value of ``parts``: the first in
    the order of ``keys`` (arrays like ``parts``, the first the most significant)."""
    parts = np.asarray(parts)
    order = np.lexsort(tuple(reversed(keys)) + (parts,))
    p = parts[order]
    start = np.r_[0, np.flatnonzero(p[1:] != p[:-1]) + 1]
    within = np.arange(len(p)) - np.repeat(start, np.diff(np.r_[start, len(p)]))
    return np.sort(order[within < n])


def _pose(model: BodyModel, state: BodyState, row: int) -> Pose:
    return Pose(model, state.theta[row], state.scales, state.shape, state.radii)


def predicted_points(pose: Pose, parts, local) -> tuple[np.ndarray, np.ndarray]:
    """Attached points posed: positions (N, 3) and their parts' rotations (N, 3, 3); NaN for
    points of part -1."""
    parts = np.asarray(parts)
    X = np.full((len(parts), 3), np.nan)
    R = np.full((len(parts), 3, 3), np.nan)
    ok = parts >= 0
    T = pose.T[parts[ok]]
    X[ok] = np.einsum("nij,nj->ni", T[:, :3, :3], local[ok]) + T[:, :3, 3]
    R[ok] = T[:, :3, :3]
    return X, R


def _normals(pose: Pose, X: np.ndarray) -> np.ndarray:
    """Outward unit normals of the body's surface near X (N, 3): minus the field's gradient."""
    _, g = pose.body_field(X)
    n = -g
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _segment_terms(pose: Pose, X, u, t0: float, t1: float):
    """The primitives' exponents along ``X + t u`` (:func:`line_exponents`) and each one's
    largest term on ``t0 <= t <= t1`` (N, M): the parabola's vertex, clamped to the segment."""
    A, B, C, logw = line_exponents(pose, X, u)
    t = np.clip(-B / (2.0 * A), t0, t1)
    return A, B, C, logw, np.exp(logw - 2.0 * ((A * t + B) * t + C))


def segment_field_bounds(pose: Pose, X, u, t0: float, t1: float, *, chunk: int = 4096):
    """Bounds on the body's largest field on the segments ``X + t u``, ``t0 <= t <= t1``.

    Along a line every primitive's exponent is a quadratic in t
    (:func:`~mocaplab.fitting.silhouettes.line_exponents`), so each
    primitive's largest term on the segment is in closed form (the parabola's
    vertex, clamped to the segment).  The body's field there lies
    between the largest of these terms and their sum.

    Returns ``(lower, upper)``, each (N,).
    """
    X = np.asarray(X, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    lower, upper = np.zeros(len(X)), np.zeros(len(X))
    for a0 in range(0, len(X), chunk):
        sl = slice(a0, a0 + chunk)
        term = _segment_terms(pose, X[sl], u[sl], t0, t1)[-1]
        lower[sl], upper[sl] = term.max(axis=1), term.sum(axis=1)
    return lower, upper


@numba.njit(cache=True, fastmath=FASTMATH)
def _reaches(A, B, C, logw, s, T):
    """Whether the field ``sum_m exp(logw_m - 2 (A t^2 + B t + C))`` of each line (rows of A,
    B, C: (N, M)) reaches ``T`` at any of the parameters ``s``."""
    out = np.zeros(A.shape[0], np.bool_)
    for n in range(A.shape[0]):
        for t in s:
            f = 0.0
            for m in range(A.shape[1]):
                f += np.exp(logw[m] - 2.0 * ((A[n, m] * t + B[n, m]) * t + C[n, m]))
            if f >= T:
                out[n] = True
                break
    return out


def visible_cameras(pose: Pose, cameras: Sequence[Camera], X, normals, *, margin: float,
                    reach: float, border: float = 10.0, step: float = 0.02,
                    chunk: int = 1024) -> np.ndarray:
    """Which cameras see each surface point (C, N): inside the image by ``border`` pixels,
    the surface facing the camera, and the body nowhere on the ray from the point towards the
    camera between ``margin`` and ``reach`` metres.

    Most rays are decided by the bounds of :func:`segment_field_bounds` (a primitive alone
    reaches the threshold on the segment, or all of them together do not); on the few in
    between the field is sampled every ``step`` metres, from the same quadratics (the field
    itself, without the pose's derivatives that :meth:`Pose.body_field` computes).
    """
    X = np.asarray(X, dtype=np.float64)
    out = np.zeros((len(cameras), len(X)), bool)
    finite = np.isfinite(X).all(axis=1)
    s = np.arange(margin, reach + 1e-9, step)
    T = pose.model.threshold
    for c, cam in enumerate(cameras):
        to = cam.centre[None] - X
        dist = np.linalg.norm(to, axis=1)
        u = to / np.maximum(dist, 1e-9)[:, None]
        ok = finite & (np.einsum("ij,ij->i", np.nan_to_num(u), np.nan_to_num(normals)) > 0.1)
        xy = cam.project(np.where(finite[:, None], X, 0.0))
        ok &= cam.in_image(xy, margin=border) & (cam.world_to_camera(np.nan_to_num(X))[:, 2] > 0)
        idx = np.nonzero(ok)[0]
        for a0 in range(0, len(idx), chunk):
            sub = idx[a0:a0 + chunk]
            A, B, C, logw, term = _segment_terms(pose, X[sub], u[sub], margin, reach)
            hidden = term.max(axis=1) >= T
            unsure = ~hidden & (term.sum(axis=1) >= T)
            if unsure.any():
                hidden[unsure] = _reaches(A[unsure], B[unsure], C[unsure], logw, s, T)
            ok[sub[hidden]] = False
        out[c] = ok
    return out


def _tangents(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(n, e1)


def _local_affine(cam_a: Camera, Xa, Ea, cam_b: Camera, Xb, Eb, eps: float = 0.01):
    """The 2x2 map (N, 4) as ``(a1, a2, b1, b2)`` taking image offsets around ``Xa`` in
    ``cam_a`` to those around ``Xb`` in ``cam_b``, from two tangent directions each (Ea, Eb:
    pairs (N, 3)); NaN where the tangent plane is seen edge-on."""
    pa = cam_a.project(Xa)
    pb = cam_b.project(Xb)
    A = np.stack([cam_a.project(Xa + eps * e) - pa for e in Ea], axis=2)   # (N, 2, 2)
    B = np.stack([cam_b.project(Xb + eps * e) - pb for e in Eb], axis=2)
    det = np.linalg.det(A)
    good = np.abs(det) > 1e-6 * np.maximum(np.abs(A).max(axis=(1, 2)) ** 2, 1e-12)
    M = np.full((len(Xa), 2, 2), np.nan)
    if good.any():
        M[good] = B[good] @ np.linalg.inv(A[good])
    return M.reshape(-1, 4)


def reacquire(model: BodyModel, state: BodyState, cameras: Sequence[Camera], traj, parts, local,
              frames, *, row0: int, masks=None, config: ReacquireConfig = ReacquireConfig(),
              executor=None, tasks: int | None = None):
    """Re-acquire the attached points the tracking lost where the fitted model sees them.

    Parameters
    ----------
    model : BodyModel
    state : BodyState
        The fitted sequence (one posture per row of ``traj``).
    cameras : sequence of Camera
        In the frame of ``state`` and ``traj`` and the images' pixels.
    traj : Trajectories
        In the same frame.
    parts, local : ndarray (N,), (N, 3)
        Each trajectory's part (-1: none) and its coordinates in the part's
        frame (:func:`~mocaplab.fitting.sequence.attach`, in row ``row0``).
    frames : callable
        ``frames(k)`` gives frame number k of every camera (processed images).
    row0 : int
        The row the points were attached in (observed there).
    masks : callable, optional
        ``masks(k)``: the person's masks; a prediction outside the mask is
        not looked for.
    config : ReacquireConfig
    executor : concurrent.futures.Executor, optional
        The points split into ``tasks`` interleaved shares, each re-acquired
        through all rows by a task of its own (a point's re-acquisition
        depends on its own last observation only, so the same points are
        found as without, at the same positions to rounding).  ``frames``
        and ``masks`` travel to the tasks, so they should be light to pickle
        (e.g. :class:`mocaplab.stages.DatasetFrames` of a dataset in a
        folder).
    tasks : int, optional
        Default: :func:`mocaplab.engine.default_workers`.

    Returns
    -------
    traj : Trajectories
        With the re-acquired positions filled in.
    found : ndarray of int, shape (F,)
        Points re-acquired in each row.
    """
    parts = np.asarray(parts)
    if executor is not None:
        from ..engine import default_workers, map_tasks

        n = max(1, int(tasks or default_workers()))
        shares = [idx for idx in (np.arange(i, len(parts), n) for i in range(n)) if len(idx)]
        jobs = [(model, state, cameras, traj.take(idx), parts[idx], np.asarray(local)[idx],
                 frames, row0, masks, config) for idx in shares]
        xyz, cov, xy, s0 = (np.array(a) for a in (traj.xyz, traj.cov, traj.xy, traj.sigma0))
        found = np.zeros(len(traj.frames), np.int64)
        for idx, (sub, got) in zip(shares, map_tasks(executor, _reacquire_share, jobs),
                                   strict=True):
            xyz[:, idx], cov[:, idx], xy[:, :, idx], s0[:, idx] = sub
            found += got
        return replace(traj, xyz=xyz, cov=cov, xy=xy, sigma0=s0), found
    work = Reacquisition(model, cameras, traj, parts, local, frames, row0=row0, masks=masks,
                         config=config)
    for rows in (range(row0 + 1, len(traj.frames)), range(row0 - 1, -1, -1)):
        for row in rows:
            work.row(state, row)
    return work.trajectories(), work.found.copy()


def _reacquire_share(model, state, cameras, traj, parts, local, frames, row0, masks, config):
    """A task of :func:`reacquire` with an executor: its share of the points' arrays and the
    counts found per row."""
    out, found = reacquire(model, state, cameras, traj, parts, local, frames, row0=row0,
                           masks=masks, config=config)
    return (out.xyz, out.cov, out.xy, out.sigma0), found


class Reacquisition:
    """Re-acquisition one row at a time, outward from the attachment row (:func:`reacquire`).

    The frame-after-frame fit (:func:`~mocaplab.fitting.sequence.fit_sequence`, step 4)
    re-acquires each row as it reaches it, at the posture it predicts and again at the
    posture it fits, so that a limb whose tracks end (a leg passing behind the other) keeps
    points to hold it before a wrong posture carries the predictions off.  A point
    re-acquired in a row is the template of the rows beyond it, as in :func:`reacquire`.

    Parameters are those of :func:`reacquire`; :meth:`row` takes the postures.
    """

    def __init__(self, model: BodyModel, cameras: Sequence[Camera], traj, parts, local, frames,
                 *, row0: int, masks=None, config: ReacquireConfig = ReacquireConfig()):
        self.model, self.cameras, self.config = model, list(cameras), config
        self.traj, self.frames, self.masks = traj, frames, masks
        self.row0 = int(row0)
        self.xyz, self.cov, self.xy, self.s0 = (np.array(a) for a in (traj.xyz, traj.cov, traj.xy,
                                                                      traj.sigma0))
        self.parts = np.asarray(parts)
        self.local = np.asarray(local)
        self.found = np.zeros(len(traj.frames), np.int64)
        start = np.where(np.isfinite(self.xyz[self.row0]).all(axis=1) & (self.parts >= 0),
                         self.row0, -1)
        # the last row each point was observed in, on each side of row0
        self._last = {1: start.copy(), -1: start.copy()}
        self._reached = {1: self.row0, -1: self.row0}
        self._cache: dict[int, tuple[list, list]] = {}
        # a fixed order of the points, spread over every part (row's per_part)
        self._rank = np.argsort(np.random.default_rng(0).permutation(len(self.parts)))

    def trajectories(self):
        """The trajectories with every point re-acquired so far."""
        return replace(self.traj, xyz=self.xyz.copy(), cov=self.cov.copy(), xy=self.xy.copy(),
                       sigma0=self.s0.copy())

    def _held(self, entry) -> int:
        raw, coef = entry
        return sum(im.nbytes for im in raw) + sum(p.coef.nbytes for p in coef if p is not None)

    def _image(self, row, c):
        """Camera c's frame of row ``row`` as cubic B-spline coefficients, prefiltered once for
        every match in it; the frames last used kept up to ``CACHE_BYTES`` (least recently used
        out)."""
        cache = self._cache
        k = int(self.traj.frames[row])
        if k in cache:
            cache[k] = cache.pop(k)
        else:
            cache[k] = ([np.asarray(im) for im in self.frames(k)], [None] * len(self.cameras))
        raw, coef = cache[k]
        if coef[c] is None:
            coef[c] = prefilter_region(raw[c])
            total = sum(self._held(e) for e in cache.values())
            while total > CACHE_BYTES and len(cache) > 2:   # the template's row and this one
                total -= self._held(cache.pop(next(iter(cache))))
        return coef[c]

    def row(self, state: BodyState, row: int, only=None, per_part: int | None = None) -> int:
        """Re-acquire the lost points of ``row`` at ``state``'s posture there (the rows before it
        on its side of row0 give the points' last observations); the number found.  ``only``
        (P,) bool: the points of these parts only.  ``per_part``: at most this many of each
        part's candidates (of those the cameras see) are looked for, the most recently
        observed first, then in a fixed order spread over the part.

        Rows must come outward from row0 on each side (a row may be visited again, e.g. at a
        refitted posture); ``state`` needs the postures of ``row`` and of the rows the
        candidates were last observed in.
        """
        if row == self.row0:
            return 0
        side = 1 if row > self.row0 else -1
        if side * (row - self._reached[side]) < 0:
            raise ConfigError(f"row: expected rows outward from row {self.row0}, got {row} after "
                              f"{self._reached[side]}")
        self._reached[side] = row
        model, cameras, cfg = self.model, self.cameras, self.config
        xyz, cov, xy, s0 = self.xyz, self.cov, self.xy, self.s0
        parts, local, masks, traj = self.parts, self.local, self.masks, self.traj
        last, found, image = self._last[side], self.found, self._image
        C = len(cameras)
        before = int(found[row])
        seen = np.isfinite(xyz[row]).all(axis=1)
        last[seen & (parts >= 0)] = row
        want = ~seen & (last >= 0)
        if only is not None:
            want &= np.asarray(only, bool)[np.maximum(parts, 0)] & (parts >= 0)
        cand = np.nonzero(want)[0]
        if not len(cand):
            return 0
        pose = _pose(model, state, row)
        Xp, Rk = predicted_points(pose, parts[cand], local[cand])
        nk = _normals(pose, Xp)
        vis = visible_cameras(pose, cameras, Xp, nk, margin=cfg.occlusion_margin,
                              reach=cfg.occlusion_reach)
        if masks is not None:
            mk = masks(int(traj.frames[row]))
            for c, cam in enumerate(cameras):
                if mk[c] is None:
                    continue
                p = np.round(cam.project(np.nan_to_num(Xp))).astype(int)
                inside = (p[:, 0] >= 0) & (p[:, 0] < cam.width) & (p[:, 1] >= 0) & \
                    (p[:, 1] < cam.height)
                on = np.zeros(len(p), bool)
                on[inside] = mk[c][p[inside, 1], p[inside, 0]]
                vis[c] &= on
        ok = vis.sum(axis=0) >= 2
        cand, Xp, Rk, nk, vis = cand[ok], Xp[ok], Rk[ok], nk[ok], vis[:, ok]
        if per_part is not None and len(cand):
            # the most recently observed first (the shortest gap to match across), the
            # rest in a fixed order spread over the part
            keep = _first_per_part(parts[cand], -last[cand], self._rank[cand], n=per_part)
            cand, Xp, Rk, nk, vis = cand[keep], Xp[keep], Rk[keep], nk[keep], vis[:, keep]
        if not len(cand):
            return 0
        j = last[cand]
        # the reference camera: observed the point in its last row and sees it now
        had = np.isfinite(xy[j, :, cand, 0]).T                    # (C, n)
        facing = np.stack([np.einsum("ij,ij->i", nk, cam.centre[None] - Xp)
                           / np.linalg.norm(cam.centre[None] - Xp, axis=1)
                           for cam in cameras])
        score = np.where(had & vis, facing, -np.inf)
        ref = np.argmax(score, axis=0)
        usable = np.isfinite(score[ref, np.arange(len(cand))])
        E1, E2 = _tangents(nk)
        obs = np.full((C, len(cand), 2), np.nan)
        ocov = np.full((C, len(cand), 2, 2), np.nan)
        # 1. temporal match in the reference camera, grouped by (last row, camera): each
        # last row's images are read once for all cameras
        for jr in np.unique(j[usable]):
            pose_j = _pose(model, state, int(jr))
            for r in range(C):
                g = np.nonzero(usable & (ref == r) & (j == jr))[0]
                if not len(g):
                    continue
                Xj_model, Rj = predicted_points(pose_j, parts[cand[g]], local[cand[g]])
                back = np.einsum("nij,nkj->nik", Rj, Rk[g])     # R_j R_k^T
                Ej = [np.einsum("nij,nj->ni", back, e[g]) for e in (E1, E2)]
                Xj = xyz[jr, cand[g]]
                Xj = np.where(np.isfinite(Xj), Xj, Xj_model)
                aff = _local_affine(cameras[r], Xj, Ej, cameras[r], Xp[g], [E1[g], E2[g]])
                pred = cameras[r].project(Xp[g])
                txy = xy[jr, r, cand[g]]
                fine = np.isfinite(aff).all(axis=1) & np.isfinite(txy).all(axis=1)
                if not fine.any():
                    continue
                g, aff, pred, txy = g[fine], aff[fine], pred[fine], txy[fine]
                res = match(image(int(jr), r), image(row, r), txy, pred, affine=aff,
                            config=cfg.lsm)
                good = res.success & (res.ncc >= cfg.min_ncc) & \
                    (np.linalg.norm(res.xy - pred, axis=1) <= cfg.max_image_px)
                obs[r, g[good]] = res.xy[good]
                ocov[r, g[good]] = res.cov_xy[good]
        have = np.isfinite(obs[ref, np.arange(len(cand)), 0])
        # 2. spatial matches from the reference camera into the others that see it
        for r in range(C):
            for s in range(C):
                if s == r:
                    continue
                g = np.nonzero(have & (ref == r) & vis[s])[0]
                if not len(g):
                    continue
                txy = obs[r, g]
                pred = cameras[s].project(Xp[g])
                aff = _local_affine(cameras[r], Xp[g], [E1[g], E2[g]], cameras[s], Xp[g],
                                    [E1[g], E2[g]])
                fine = np.isfinite(aff).all(axis=1)
                if not fine.any():
                    continue
                g, txy, pred, aff = g[fine], txy[fine], pred[fine], aff[fine]
                lines = epipolar_tangents(cameras[r], cameras[s], txy, pred)
                res = match(image(row, r), image(row, s), txy, pred, affine=aff,
                            epipolar=lines, config=cfg.lsm)
                good = res.success & (res.ncc >= cfg.min_ncc) & \
                    (np.linalg.norm(res.xy - pred, axis=1) <= 2 * cfg.max_image_px)
                obs[s, g[good]] = res.xy[good]
                ocov[s, g[good]] = res.cov_xy[good]
        # 3. forward intersection and the tests
        n_rays = np.isfinite(obs[..., 0]).sum(axis=0)
        sel = np.nonzero(have & (n_rays >= 2))[0]
        if not len(sel):
            return 0
        floor = cfg.min_image_sigma_px ** 2 * np.eye(2)
        inter = intersect(cameras, obs[:, sel], cov=np.nan_to_num(ocov[:, sel]) + floor)
        near = np.linalg.norm(inter.xyz - Xp[sel], axis=1) <= cfg.max_distance
        keep = inter.success & near & (np.isnan(inter.sigma0) |
                                       (inter.sigma0 <= cfg.max_sigma0))
        idx = cand[sel[keep]]
        xyz[row, idx] = inter.xyz[keep]
        cov[row, idx] = inter.cov[keep]
        s0[row, idx] = inter.sigma0[keep]
        xy[row][:, idx] = obs[:, sel[keep]]
        last[idx] = row
        found[row] += len(idx)
        return int(found[row]) - before
