"""Joint centres from the tracked points' motion: the articulations the tracking reveals.

Section 4.2 of the paper: "the results of the tracking deliver the
approximate positions of the visible articulations".  A surface alone does
not: a limb's surface fixes where the limb is, not where along it the joint
lies, and a model smoother than the person (ellipsoids, not muscle) slides
its knee to fit the shape better.  On the studio, fitted to the true
surface at the true posture of the walk's first frame, the model shortens its
thighs by 2.7 cm and lengthens its shanks by 1.3 cm (by 4-7 cm before each
limb's own surface ended at its joints).  Motion fixes it: the joint between
two parts is the one point that both parts' rigid motions carry to the same
place, in every frame.

1. Every part's rigid motion from the clicked frame to each other frame, from
   the trajectories attached to it (Kabsch's least squares rotation, with
   the residuals beyond a few times their median dropped), and the
   motion's covariance from the residuals (first order: the centroid's
   translation and the small rotation about it).
2. Every joint's centre ``c`` in the clicked frame: the symmetrical centre of
   rotation (SCoRE; Ehrig, Taylor, Duda & Heller, "A survey of formal
   methods for determining the centre of rotation of ball joints",
   J. Biomech. 39, 2006), ``M_parent(t) c = M_child(t) c`` for every frame
   ``t``, solved by weighted least squares, each frame weighted by the
   covariance the two motions give ``M c``.
3. Only what the motion measures is kept.  A hinge (a knee, an elbow that
   only flexes) leaves its axis unmeasured; an articulation that hardly moved
   measures nothing.  The normal matrix's eigen-directions that are poorly
   conditioned or whose sigma exceeds ``max_sigma`` are left at the model's
   joint, and the observation's weight (:class:`Joints3D` ``weight``)
   is zero along them, so the fit is not pulled there.  The weights are
   scaled by the a-posteriori variance factor when it exceeds 1 (the
   residuals larger than the motions' covariances predict), and a direction's
   sigma is at least the scatter of the centres found with one slice of the
   points left out at a time (a jackknife: the frames share their points, and
   what the points' errors share the least squares do not see).

The result is a :class:`~mocaplab.fitting.observations.Joints3D` of the
clicked frame; :func:`~mocaplab.fitting.sequence.fit_sequence` fits the body
to it with the surface when ``SequenceConfig.functional`` is set (the default).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..body.skeleton import Skeleton
from ..errors import ConfigError, ShapeError
from ..evaluate import similarity_transform
from ..rotations import rotvec_from_matrix, skew
from .observations import Joints3D

__all__ = ["FunctionalConfig", "functional_joints", "part_motions", "rigid_motion"]


@dataclass(frozen=True)
class FunctionalConfig:
    """How joint centres are found from the parts' motions.

    Attributes
    ----------
    min_points : int
        Fewest trajectories of a part seen in both frames for its motion.
    min_frames : int
        Fewest frames in which both parts of a joint have a motion, turned
        by at least ``min_rotation`` against each other since the clicked
        frame (only those frames are used).
    min_rotation : float
        Radians.  A frame where the joint hardly turned measures little, and
        what it measures is mostly where the articulation is not a hinge on a
        rigid bone (a spine bends along its length).
    trim : float
        Kabsch residuals beyond ``trim`` times their median (and beyond
        ``floor``) are dropped, and the motion refitted.
    floor : float
        Metres: the smallest residual ever dropped.
    conditioning : float
        A direction is measured only if its square-root eigenvalue is at least
        this fraction of the best direction's.
    max_sigma : float
        Metres: directions measured worse than this are left free.
    exclude : tuple of str
        Joints never measured, by their child part's name (``"upper_arm_l"``:
        the left shoulder).
    max_shift : float
        Metres: a centre farther than this from the prior (the body fit's
        joint) is a false measurement and is not used: the clicks and the
        surface do not misplace a joint by more (on the studio the largest
        true shift is 3 cm; a neck that barely turned in five frames once
        came out 12 cm off).
    inflation : float
        Factor on the sigmas.  The frames share their points, so their errors
        are correlated and the least squares covariance, which takes them as
        independent, is too small; calibrated on the studio (see
        :func:`functional_joints`).
    jackknife : int
        Blocks of points for the delete-a-group jackknife that bounds the
        sigmas from below (0: the inflated least squares sigmas alone).  Each
        part's points are cut into this many slices along its length; the
        centre is found again with each slice left out, and a direction's
        sigma is at least the scatter of those centres.
    """

    min_points: int = 12
    min_frames: int = 5
    min_rotation: float = np.deg2rad(10.0)
    trim: float = 3.0
    floor: float = 0.004
    conditioning: float = 0.25
    max_sigma: float = 0.02
    max_shift: float = 0.06
    inflation: float = 4.0
    jackknife: int = 10
    exclude: tuple[str, ...] = ()

    def __post_init__(self):
        for name in ("min_points", "min_frames"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < (4 if name == "min_points" else 1):
                raise ConfigError(f"FunctionalConfig.{name}: expected an integer >= "
                                  f"{4 if name == 'min_points' else 1}, got {v!r}")
        if not isinstance(self.jackknife, int) or self.jackknife == 1 or self.jackknife < 0:
            raise ConfigError(f"FunctionalConfig.jackknife: expected 0 or an integer >= 2, got "
                              f"{self.jackknife!r}")
        for name in ("min_rotation", "trim", "floor", "max_sigma", "max_shift", "inflation"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"FunctionalConfig.{name}: expected a positive number, got {v!r}")
        if not 0 < self.conditioning <= 1:
            raise ConfigError(f"FunctionalConfig.conditioning: expected in (0, 1], got "
                              f"{self.conditioning!r}")


@dataclass(frozen=True)
class RigidMotion:
    """``x -> R x + t`` with a first-order covariance for the image of any point.

    ``centroid`` is the image of the points' centroid, ``sigma2`` the
    residual variance per coordinate, ``n`` the points used,
    ``rotation_cov`` the covariance (3, 3) of the small rotation (radians)
    and ``kept`` which of the given points were used (None: all).
    """

    R: np.ndarray
    t: np.ndarray
    centroid: np.ndarray
    sigma2: float
    n: int
    rotation_cov: np.ndarray
    kept: np.ndarray | None = None

    def apply(self, x: np.ndarray) -> np.ndarray:
        return self.R @ x + self.t

    def covariance(self, x: np.ndarray) -> np.ndarray:
        """Covariance (3, 3) of the image of the point ``x``."""
        K = skew(self.apply(x) - self.centroid)
        return self.sigma2 / self.n * np.eye(3) + K @ self.rotation_cov @ K.T


def rigid_motion(A, B, *, trim: float = 3.0, floor: float = 0.004, min_points: int = 4
                 ) -> RigidMotion | None:
    """The rigid motion taking points ``A`` (N, 3) to ``B`` (N, 3), robustly; None if too few.

    Kabsch's rotation, then twice: residuals beyond ``max(trim * median,
    floor)`` dropped and the motion refitted.  The covariance takes the
    kept residuals as independent with a common variance.
    """
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    if A.shape != B.shape or A.ndim != 2 or A.shape[1] != 3:
        raise ShapeError(f"rigid_motion: expected two (N, 3) arrays, got {A.shape} and {B.shape}")
    keep = np.ones(len(A), bool)
    for _ in range(3):
        if keep.sum() < min_points:
            return None
        _, R, t = similarity_transform(A[keep], B[keep], with_scale=False)
        res = np.linalg.norm(A @ R.T + t - B, axis=1)
        new = res <= max(trim * np.median(res[keep]), floor)
        if np.array_equal(new, keep):
            break
        keep = new
    if keep.sum() < min_points:
        return None
    return replace(_least_squares_motion(A[keep], B[keep]), kept=keep)


def _least_squares_motion(A: np.ndarray, B: np.ndarray) -> RigidMotion:
    """Kabsch's motion of all of ``A`` onto ``B``, with its covariance; nothing dropped."""
    _, R, t = similarity_transform(A, B, with_scale=False)
    Q = A @ R.T + t
    n = len(A)
    sigma2 = float(np.sum((Q - B) ** 2) / max(3 * n - 6, 1))
    q = Q - Q.mean(axis=0)
    inertia = np.sum(q**2) * np.eye(3) - q.T @ q
    rot_cov = sigma2 * np.linalg.pinv(inertia)
    return RigidMotion(R, t, Q.mean(axis=0), sigma2, n, rot_cov)


def part_motions(xyz, parts, row0: int, n_parts: int, config: FunctionalConfig = FunctionalConfig()
                 ) -> list[list[RigidMotion | None]]:
    """Every part's motion from row ``row0`` to every row: ``[part][row]``, None where unknown.

    Parameters
    ----------
    xyz : array_like, shape (F, N, 3)
        Trajectories (NaN where not tracked).
    parts : array_like of int, shape (N,)
        Each trajectory's part (-1: none).
    """
    X = np.asarray(xyz, dtype=np.float64)
    parts = np.asarray(parts)
    if X.ndim != 3 or X.shape[2] != 3 or parts.shape != (X.shape[1],):
        raise ShapeError(f"part_motions: expected xyz (F, N, 3) and parts (N,), got {X.shape} "
                         f"and {parts.shape}")
    seen = np.isfinite(X).all(axis=2)
    return [_part_motion(X, seen, (parts == p) & seen[row0], row0, config) for p in range(n_parts)]


def _part_motion(X, seen, sel, row0: int, config: FunctionalConfig) -> list[RigidMotion | None]:
    """The motions from row ``row0`` of the trajectories ``sel`` (N,) to every row."""
    row: list[RigidMotion | None] = []
    for k in range(len(X)):
        ok = sel & seen[k]
        row.append(None if k == row0 or ok.sum() < config.min_points else
                   rigid_motion(X[row0, ok], X[k, ok], trim=config.trim, floor=config.floor,
                                min_points=config.min_points))
    return row


def _pairs(motions_p, motions_c, config: FunctionalConfig) -> list[int]:
    """The rows where both parts have a motion and the child turned enough against its parent."""
    def turn(a, b):       # the child's rotation relative to its parent since row0, radians
        return np.linalg.norm(rotvec_from_matrix(a.R.T @ b.R))

    return [k for k, (a, b) in enumerate(zip(motions_p, motions_c, strict=True))
            if a is not None and b is not None and turn(a, b) >= config.min_rotation]


def _solve(pairs, prior: np.ndarray, c: np.ndarray, conditioning: float, keep=None):
    """One weighted SCoRE solution about ``prior``, the weights taken at ``c``.

    ``pairs`` are (parent motion, child motion).  Returns the centre, the
    normal matrix's square-root eigenvalues and eigenvectors, and the
    directions solved for (``keep``, or those at least ``conditioning`` of
    the best).
    """
    N = np.zeros((3, 3))
    g = np.zeros(3)
    for a, b in pairs:
        A = a.R - b.R
        Ci = np.linalg.inv(a.covariance(c) + b.covariance(c))
        N += A.T @ Ci @ A
        g += A.T @ Ci @ (b.t - a.t - A @ prior)
    lam, V = np.linalg.eigh(N)
    root = np.sqrt(np.maximum(lam, 0.0))
    if keep is None:
        keep = root >= conditioning * root.max()
    keep = keep & (root > 0)
    return prior + V[:, keep] @ ((V[:, keep].T @ g) / lam[keep]), root, V, keep


def _centre(motions_p, motions_c, prior: np.ndarray, config: FunctionalConfig, resampled=()):
    """SCoRE for one joint: (centre, weight (3, 3), frames, variance factor) or None.

    ``resampled`` holds (parent motions, child motions) with one block of
    points left out each: the centre's scatter over them, the delete-a-group
    jackknife, bounds its sigmas from below (see :func:`functional_joints`).
    """
    rows = _pairs(motions_p, motions_c, config)
    if len(rows) < config.min_frames:
        return None
    pairs = [(motions_p[k], motions_c[k]) for k in rows]
    c, root, V, keep = _solve(pairs, prior, prior, config.conditioning)
    c, root, V, keep = _solve(pairs, prior, c, config.conditioning)    # weights at the solution
    chi2 = sum(float(e @ np.linalg.solve(a.covariance(c) + b.covariance(c), e))
               for a, b in pairs for e in [a.apply(c) - b.apply(c)])
    vf = max(1.0, chi2 / max(3 * len(pairs) - int(keep.sum()), 1))
    sigma = config.inflation * np.sqrt(vf) / np.maximum(root, 1e-300)
    centres = []
    for mp, mc in resampled:
        sub = [(mp[k], mc[k]) for k in rows if mp[k] is not None and mc[k] is not None]
        if len(sub) >= config.min_frames:
            centres.append(_solve(sub, prior, c, config.conditioning, keep)[0])
    if len(centres) >= 2:
        d = (np.array(centres) - np.mean(centres, axis=0)) @ V           # in the eigenbasis
        n = len(centres)
        sigma = np.maximum(sigma, np.sqrt((n - 1) / n * np.sum(d**2, axis=0)))
    measured = keep & (sigma <= config.max_sigma)
    if not measured.any():
        return None
    if not np.array_equal(measured, keep):
        c = _solve(pairs, prior, c, config.conditioning, measured)[0]
    W = np.zeros((3, 3))
    W[measured] = V[:, measured].T / sigma[measured, None]
    return c, W, len(pairs), vf


def _blocks(xyz0: np.ndarray, parts: np.ndarray, n_parts: int, n_blocks: int) -> np.ndarray:
    """Every trajectory's block (-1: none): each part's points in ``n_blocks`` slices along its length.

    Slices, not a random split: neighbouring points share their errors (the
    skin that slides near an articulation, a patch that drifts with its
    neighbours), and leaving out a slice shows what the centre owes to it.
    """
    block = np.full(len(parts), -1)
    seen = np.isfinite(xyz0).all(axis=1)
    for p in range(n_parts):
        idx = np.nonzero((parts == p) & seen)[0]
        if len(idx) < 2 * n_blocks:
            continue
        Y = xyz0[idx] - xyz0[idx].mean(axis=0)
        axis = np.linalg.svd(Y, full_matrices=False)[2][0]
        order = np.argsort(Y @ axis, kind="stable")
        block[idx[order]] = np.arange(len(idx)) * n_blocks // len(idx)
    return block


def _resampled(xyz, parts, row0: int, motions, config: FunctionalConfig, wanted: set[int]
               ) -> list[dict[int, list[RigidMotion | None]]]:
    """The ``wanted`` parts' motions with each block of points (:func:`_blocks`) left out in turn.

    Each is refitted to the points its full motion kept (the outliers stay
    out, and the trimming is not redone).
    """
    n_parts = len(motions)
    if config.jackknife == 0 or not wanted:
        return []
    X = np.asarray(xyz, dtype=np.float64)
    parts = np.asarray(parts)
    seen = np.isfinite(X).all(axis=2)
    block = _blocks(X[row0], parts, n_parts, config.jackknife)
    out: list[dict[int, list[RigidMotion | None]]] = [{} for _ in range(config.jackknife)]
    for p in sorted(wanted):
        sel = (parts == p) & seen[row0]
        for g in range(config.jackknife):
            out[g][p] = [None] * len(X)
        for k, m in enumerate(motions[p]):
            if m is None:
                continue
            used = np.nonzero(sel & seen[k])[0][m.kept]     # the outliers stay out
            for g in range(config.jackknife):
                idx = used[block[used] != g]
                if len(idx) >= config.min_points:
                    out[g][p][k] = _least_squares_motion(X[row0, idx], X[k, idx])
    return out


def functional_joints(skeleton: Skeleton, xyz, parts, row0: int, prior,
                      config: FunctionalConfig = FunctionalConfig()
                      ) -> tuple[Joints3D | None, dict]:
    """The joint centres in row ``row0`` that the parts' tracked motions measure.

    Parameters
    ----------
    skeleton : Skeleton
    xyz : array_like, shape (F, N, 3)
        Trajectories, NaN where not tracked.
    parts : array_like of int, shape (N,)
        The part each trajectory is attached to (-1: none), e.g. from
        :func:`~mocaplab.fitting.sequence.attach`.
    row0 : int
        The row the centres are given in (the clicked frame).
    prior : array_like, shape (P, 3)
        Every part's proximal joint in row ``row0`` as the model has it: the
        centre's unmeasured directions stay there.
    config : FunctionalConfig

    Returns
    -------
    joints : Joints3D or None
        The measured joints (the child part's name: ``shank_l`` is the left
        knee), with their square-root information as ``weight``; None if none.
    report : dict
        Per joint (child part): frames used, variance factor, sigmas of the
        measured directions (mm), how far the centre moved from the prior
        (mm), and whether it is used (not beyond ``max_shift``).

    Notes
    -----
    With fresh noise in every frame the least squares covariance is right
    (``inflation=1``: errors over sigmas RMS 1.02 over 40 simulated hinges,
    ``tests/test_functional.py``).  Tracked points are not: every frame
    reuses the same points, and their errors are shared.  On the default
    studio walk (30 frames, the stages' tracking, the parts from the body
    fit of the clicked frame) three joints are measured (the right shoulder,
    hip and knee, 6 directions); with ``inflation=1`` their errors are
    about 4 sigmas (RMS), with the default 4 their RMS is 0.96 sigmas and
    the knee is found to 3.5 mm where the body fit had it 23 mm off.

    A constant factor cannot know which joint's points share their errors
    most.  The delete-a-group jackknife (``jackknife`` slices of each part's
    points, each left out in turn; Efron & Tibshirani, *An Introduction to
    the Bootstrap*, 1993, ch. 11) measures it per joint, and a direction's
    sigma is the larger of the two.  In simulation, with every point's error
    shared by all frames after the first, the least squares sigmas are 3.2
    times too small (RMS of errors over sigmas) and the jackknife's 1.0; with
    fresh noise it stays at 0.9 (``tests/test_functional.py``).  On the
    studio with the tracker's own-surface and model-error options, the right
    wrist had come out 56 mm from the truth in a direction of 5 mm sigma
    (the hand's 27 points tracked 10-14 mm off the truth's rigid motion); its
    jackknife sigma there is 36 mm, beyond ``max_sigma``, and only the
    well-measured direction is kept (8.5 mm from the truth).  With the
    default tracks it widens the elbow's better direction from 3.7 to 5 mm,
    and the fitted limb lengths' mean error goes from 5.5 to 4.8 mm.
    """
    P = len(skeleton.parts)
    prior = np.asarray(prior, dtype=np.float64)
    if prior.shape != (P, 3):
        raise ShapeError(f"functional_joints: prior: expected shape ({P}, 3), got {prior.shape}")
    unknown = sorted(set(config.exclude) - set(skeleton.part_names))
    if unknown:
        raise ConfigError(f"FunctionalConfig.exclude: no body parts named {unknown}; parts are "
                          f"{skeleton.part_names}")
    motions = part_motions(xyz, parts, row0, P, config)
    parents = skeleton.part_parents
    joints = [child for child in range(P) if parents[child] >= 0
              and skeleton.parts[child].name not in config.exclude
              and len(_pairs(motions[parents[child]], motions[child], config)) >= config.min_frames]
    resampled = _resampled(xyz, parts, row0, motions, config,
                           {int(p) for c in joints for p in (c, parents[c])})
    names, xs, ws, report = [], [], [], {}
    for child in joints:
        parent = int(parents[child])
        got = _centre(motions[parent], motions[child], prior[child], config,
                      [(m[parent], m[child]) for m in resampled])
        name = skeleton.parts[child].name
        if got is None:
            continue
        c, W, frames, vf = got
        sv = np.linalg.svd(W, compute_uv=False)[:int(np.count_nonzero(np.any(W != 0, axis=1)))]
        moved = float(np.linalg.norm(c - prior[child]))
        report[name] = {"frames": frames, "variance_factor": round(vf, 2),
                        "sigma_mm": [round(1000 / float(s), 1) for s in sv],
                        "moved_mm": round(1000 * moved, 1), "used": moved <= config.max_shift}
        if moved > config.max_shift:
            continue
        names.append(name)
        xs.append(c)
        ws.append(W)
    if not names:
        return None, report
    return Joints3D(tuple(names), np.array(xs), weight=np.array(ws)), report
