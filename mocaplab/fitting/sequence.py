"""Fitting a whole sequence: the shape once, the motion in every frame (the paper, section 4.2-4.3).

"The 3-D tracking information of section 2.3 serves to capture robust
stereo information and to initialize the body model in all frames."  The
steps of :func:`fit_sequence`:

1. the initial posture in the clicked frame, from the clicks
   (:func:`~mocaplab.fitting.initial.initial_posture`);
2. the body (lengths and shape) and that frame's posture fitted to the
   frame's tracked surface points and the clicks, alternating skeleton and
   primitive parameters (section 4.3);
3. the tracked points attached to the parts they lie on in that frame: their
   coordinates in their part's frame (segmentation, section 3.3);
4. every other frame, independently and so in parallel through any
   ``concurrent.futures``-style executor: a start from the clicked frame's
   posture moved by the tracked points' displacement, then the motion fitted
   to the frame's tracked points, both as attractors of their nearest part's
   surface (eq. 15) and as points carried by their part (section 4.2), with
   the shape held;
5. optionally a smoothing pass: every frame refitted with the mean of its
   neighbours' postures as a reference (temporal smoothness prior).

Points tracked in a frame are the frame's stereo data: the tracking measures
them by least squares matching in space in every frame (section 2.3).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from ..body.model import BodyModel
from ..camera import Camera
from ..errors import ConfigError
from ..progress import progress_bar
from ..tracking import Trajectories
from .initial import Clicks, initial_posture, triangulate_clicks
from .layout import BodyState
from .observations import Attached, Attractors, FrameObservations, Joints2D, Pose
from .solve import FitConfig, FitResult, fit, segment

__all__ = ["SequenceConfig", "SequenceFit", "attach", "fit_sequence", "frame_observations"]


@dataclass(frozen=True)
class SequenceConfig:
    """How a sequence is fitted.

    Attributes
    ----------
    body : FitConfig
        The clicked frame's fit of the body and its posture (step 2).
    motion : FitConfig
        Every frame's motion (steps 4-5): the shape held.
    click_sigma_px : float
        A-priori standard deviation of a click, pixels.
    attach_sigma : float
        Metres: how far a tracked point may move relative to its part's
        bone (skin and clothing slide; tracking errors), per coordinate.
    max_attached : int
        At most this many attached points per frame (spread over the body).
    smooth : bool
        The smoothing pass of step 5.
    """

    body: FitConfig = field(default_factory=lambda: FitConfig(
        free=("motion", "lengths", "shape"), rounds=4, max_points=2500, max_nfev=40))
    motion: FitConfig = field(default_factory=lambda: FitConfig(
        free=("motion",), rounds=2, max_points=1200, max_nfev=25, smooth_sigma=(0.3, 0.1)))
    click_sigma_px: float = 6.0
    attach_sigma: float = 0.015
    max_attached: int = 600
    smooth: bool = True

    def __post_init__(self):
        for name in ("click_sigma_px", "attach_sigma"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
                raise ConfigError(f"SequenceConfig.{name}: expected a positive number, got {v!r}")
        if self.max_attached < 1:
            raise ConfigError(f"SequenceConfig.max_attached: expected >= 1, got {self.max_attached}")


@dataclass(frozen=True)
class SequenceFit:
    """The fitted sequence.

    Attributes
    ----------
    state : BodyState
        The body and the motion of every frame of ``frames``.
    frames : ndarray of int, shape (F,)
        The sequence's frame numbers.
    initial : BodyState
        The clicked frame's posture from the clicks alone (before any fit).
    body : FitResult
        The fit of the body in the clicked frame.
    per_frame : list of dict
        For every frame: success, cost, seconds, attractor and attached counts,
        outliers, RMS residuals in sigmas.
    seconds : float
    """

    state: BodyState
    frames: np.ndarray
    initial: BodyState
    body: FitResult
    per_frame: list
    seconds: float


def _sigmas(cov: np.ndarray) -> np.ndarray:
    return np.sqrt(np.clip(np.trace(cov, axis1=-2, axis2=-1) / 3.0, 1e-10, None))


def attach(model: BodyModel, state: BodyState, xyz, *, outlier: float) -> tuple[np.ndarray, np.ndarray]:
    """Points of one frame attached to their nearest part: part (N,) (-1: none) and their
    coordinates in the part's frame (N, 3)."""
    pose = Pose(model, state.theta[0], state.scales, state.shape, state.radii)
    X = np.asarray(xyz, dtype=np.float64)
    part, _, _ = segment(model, pose, X, outlier=outlier)
    local = np.full_like(X, np.nan)
    for p in np.unique(part[part >= 0]):
        sel = part == p
        T = pose.T[p]
        local[sel] = (X[sel] - T[:3, 3]) @ T[:3, :3]
    return part, local


def frame_observations(traj: Trajectories, row: int, *, parts=None, local=None,
                       attach_sigma: float = 0.015, max_attached: int = 600,
                       clicks: Joints2D | None = None, reference=None) -> FrameObservations:
    """The observations of row ``row`` of the trajectories: attractors and attached points."""
    X = traj.xyz[row]
    ok = np.isfinite(X).all(axis=1)
    sig = _sigmas(np.nan_to_num(traj.cov[row], nan=1e-4))
    att = Attractors(X[ok], sig[ok]) if ok.any() else None
    attached = None
    if parts is not None:
        use = np.nonzero(ok & (parts >= 0))[0]
        if len(use) > max_attached:
            use = use[np.linspace(0, len(use) - 1, max_attached).astype(int)]
        if len(use):
            attached = Attached(local[use], parts[use], X[use],
                                np.sqrt(sig[use] ** 2 + attach_sigma**2))
    return FrameObservations(attractors=att, attached=attached, clicks=clicks,
                             reference=None if reference is None else np.asarray(reference))


def _fit_one(model: BodyModel, obs: FrameObservations, start: BodyState, config: FitConfig):
    """One frame's motion fit (a module-level function: process executors pickle it)."""
    t0 = time.perf_counter()
    res = fit(model, [obs], start, config)
    return res.state.theta[0], {
        "success": res.success, "cost": round(res.cost[-1], 3),
        "seconds": round(time.perf_counter() - t0, 3),
        "attractors": 0 if obs.attractors is None else len(obs.attractors),
        "attached": 0 if obs.attached is None else len(obs.attached),
        "outliers": res.outliers,
        "rms_sigma": {k: (None if v["rms_sigma"] is None else round(v["rms_sigma"], 3))
                      for k, v in res.residuals.items()}}


def _displaced(model: BodyModel, theta0, parts, local, traj: Trajectories, row0: int, row: int):
    """The clicked frame's posture translated by the median displacement of its tracked points."""
    ok = (parts >= 0) & np.isfinite(traj.xyz[row]).all(1) & np.isfinite(traj.xyz[row0]).all(1)
    theta = np.array(theta0, dtype=np.float64)
    if ok.sum() >= 3:
        shift = np.median(traj.xyz[row, ok] - traj.xyz[row0, ok], axis=0)
        sk = model.skeleton
        for i, name in enumerate(("root_tx", "root_ty", "root_tz")):
            theta[sk.dof_index(name)] += shift[i]
    return theta


def _map(executor, fn, jobs, progress: bool, desc: str):
    if executor is None:
        it = (fn(*j) for j in jobs)
    else:
        futures = [executor.submit(fn, *j) for j in jobs]
        it = (f.result() for f in futures)
    return list(progress_bar(it, total=len(jobs), desc=desc, disable=not progress))


def fit_sequence(model: BodyModel, cameras: Sequence[Camera], traj: Trajectories, clicks: Clicks,
                 config: SequenceConfig = SequenceConfig(), *, executor=None,
                 progress: bool = False) -> SequenceFit:
    """Fit the body model to a tracked sequence, initialised by clicks (section 4).

    Parameters
    ----------
    model : BodyModel
    cameras : sequence of Camera
        In the coordinates of the clicks and the tracking (the processed images).
    traj : Trajectories
        The tracked surface points (after the filters), e.g. from the tracking
        stage; their positions in a frame are its stereo data.
    clicks : Clicks
        The joints clicked in one frame of ``traj``.
    config : SequenceConfig
    executor : concurrent.futures.Executor, optional
        Fits the frames in parallel (the results do not depend on it).
    progress : bool

    Returns
    -------
    SequenceFit
    """
    t0 = time.perf_counter()
    frames = np.asarray(traj.frames)
    if clicks.frame not in frames:
        raise ConfigError(f"clicks: frame {clicks.frame} is not one of the tracked frames "
                          f"{int(frames[0])}..{int(frames[-1])}")
    row0 = int(np.nonzero(frames == clicks.frame)[0][0])
    j2 = Joints2D(tuple(cameras), clicks.parts, clicks.xy, config.click_sigma_px)
    j3 = triangulate_clicks(cameras, clicks, sigma_px=config.click_sigma_px)
    initial = initial_posture(model, j3, clicks=j2)
    # 2. the body in the clicked frame
    obs0 = frame_observations(traj, row0, clicks=j2)
    body = fit(model, [obs0], initial, config.body)
    shape = body.state
    # 3. tracked points attached to their parts
    parts, local = attach(model, shape, np.nan_to_num(traj.xyz[row0], nan=1e6),
                          outlier=config.body.outlier)
    # 4. every frame's motion
    theta0 = shape.theta[0]
    jobs = []
    for row in range(len(frames)):
        start = shape.with_theta(_displaced(model, theta0, parts, local, traj, row0, row))
        obs = frame_observations(traj, row, parts=parts, local=local,
                                 attach_sigma=config.attach_sigma,
                                 max_attached=config.max_attached,
                                 clicks=j2 if row == row0 else None)
        jobs.append((model, obs, start, replace(config.motion, smooth_sigma=None)))
    out = _map(executor, _fit_one, jobs, progress, "fit frames")
    thetas = np.array([o[0] for o in out])
    per_frame = [o[1] for o in out]
    # 5. smoothing: the mean of the neighbours' postures as every frame's reference
    if config.smooth and len(frames) > 2:
        ref = thetas.copy()
        ref[1:-1] = 0.5 * (thetas[:-2] + thetas[2:])
        jobs = [(model, replace(j[1], reference=ref[k]), shape.with_theta(thetas[k]), config.motion)
                for k, j in enumerate(jobs)]
        out = _map(executor, _fit_one, jobs, progress, "smooth")
        thetas = np.array([o[0] for o in out])
        per_frame = [o[1] for o in out]
    state = replace(shape, theta=thetas)
    return SequenceFit(state, frames, initial, body, per_frame,
                       round(time.perf_counter() - t0, 2))
