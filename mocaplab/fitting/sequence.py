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
3b. (``SequenceConfig.functional``, on by default) the articulations the
   tracking reveals (section 4.2): every joint centre that the motions of the
   points on both sides of it measure (:mod:`mocaplab.fitting.functional`),
   and the body of step 2 fitted again with them (they fix where along a
   limb its joints lie, which the surface cannot), the points attached again;
4. every other frame, outward from the clicked one: a start predicted from
   the frames before it (constant angular velocity), then the motion fitted to
   the frame's tracked points, both as attractors of their nearest part's
   surface (eq. 15) and as points carried by their part (section 4.2), with
   the shape held; the lost points of the parts the frame's tracks hold
   weakly re-acquired where that fit puts them (step 6's matcher), and the
   frame fitted again with them;
4b. past the paper: the limbs' lengths refined over key frames spread over the
   sequence, jointly with their postures: one frame fixes a joint's position
   along a limb only through the clicks, a joint that bends over the
   sequence fixes it through the motion of the points on both sides of it;
   the points are then attached again with the new lengths;
5. the DoFs of limbs a frame does not see filled in across the gap
   (:func:`fill_hidden`), then a smoothing pass, every frame independently
   and so in parallel through any ``concurrent.futures``-style executor: each
   refitted with the mean of its neighbours' postures as a reference
   (temporal smoothness prior);
6. past the paper: the points the tracking lost, re-acquired by the matcher
   where the fitted model predicts them and sees them
   (:mod:`mocaplab.fitting.reacquire`), and their frames refitted.

Silhouettes (:mod:`mocaplab.fitting.silhouettes`), the outlines of the
person's masks, are observations of every frame when masks are given.

Points tracked in a frame are the frame's stereo data: the tracking measures
them by least squares matching in space in every frame (section 2.3).

Hidden limbs.  The paper's fitted arm lags when it is occluded (section 5).
A limb that no camera sees carries no tracked point and no outline ray: in
this studio's walk the arm on the far side then keeps the posture it had
relative to the chest while the true one swings on, 5-9 cm away after a few
frames.  So a rotation DoF is *hidden* in a frame (other than the clicked
one) when the parts it moves (its own and all below) drew fewer than
``SequenceConfig.hidden_points`` attractors and outline rays in the frame's
fit (:attr:`~mocaplab.fitting.solve.FitResult.seen`; in step 4, the
previous frame's).  Its reference prior then tightens to ``hidden_sigma``,
and before the smoothing pass its angle is interpolated across the gap from
the frames on either side that see it (held at the nearest one at the
sequence's ends), as a motion-capture system fills a marker's gap.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from ..body.model import BodyModel
from ..camera import Camera
from ..dataset import Dataset
from ..engine import map_tasks
from ..errors import ConfigError, ShapeError
from ..progress import progress_bar
from ..tracking import Trajectories
from .functional import FunctionalConfig, functional_joints
from .initial import Clicks, initial_posture, triangulate_clicks
from .layout import BodyState
from .observations import Attached, Attractors, FrameObservations, Joints2D, Pose
from .reacquire import ReacquireConfig, Reacquisition, reacquire
from .silhouettes import mask_distances, silhouettes_from_masks
from .solve import FitConfig, FitResult, fit, segment

__all__ = ["SPINE_STIFFNESS", "SequenceConfig", "SequenceFit", "attach", "dof_parts",
           "fill_hidden", "fit_sequence", "frame_observations", "hidden_dofs", "upright_inputs",
           "upright_rotation"]


# The spine bends little in walking (Crosbie, Vachalathiti & Smith 1997, "Patterns of spinal
# motion during walking", Gait & Posture 5, 6-12), and its flexion is what the surface tells
# worst from the pelvis's pitch: without a prior the default walk's fit rocked the pelvis by up
# to 13 degrees with the stride and bent the lumbar spine against it (lumbar flexion fitted
# -17..+11 degrees, true -3..+1).  Radians, for the default model's DoFs (FitConfig.stiffness).
SPINE_STIFFNESS = (("lumbar_flex", 0.1), ("thorax_flex", 0.1))


@dataclass(frozen=True)
class SequenceConfig:
    """How a sequence is fitted.

    Attributes
    ----------
    body : FitConfig
        The clicked frame's fit of the body and its posture (step 2).  Its
        attractors' model error is 16 mm, twice the motion's: the model's
        error is shared by neighbouring points (the default model at the
        studio's true posture and lengths is 8.5 mm from its body on average,
        and no shape of it comes nearer than 7.8 mm, fitted to the true mesh),
        so 1,200 attractors measure the shape less well than 1,200
        independent points would, and outweigh the joint centres and the
        clicks that place the skeleton inside it.
    motion : FitConfig
        Every frame's motion (steps 4-6): the shape held.  This and the other
        two fits hold the spine stiff (:data:`SPINE_STIFFNESS`).
    click_sigma_px : float
        A-priori standard deviation of a click, pixels.
    attach_sigma : float
        Metres: how far a tracked point may move relative to its part's
        bone (skin and clothing slide; tracking errors), per coordinate.
    max_attached : int
        At most this many attached points per frame (spread over the body).
    damping : float
        Of the previous frames' angular velocity, the share a frame's start
        continues (0: the previous posture, 1: constant velocity).
    smooth : bool
        The smoothing pass of step 5.
    silhouette_sigma_px : float or None
        A-priori standard deviation of the person's outline in the masks,
        pixels; None leaves the silhouettes out (also when no masks are given).
    silhouette_spacing_px : float
        One outline ray every this many pixels of outline.
    keyframes : int
        Step 4b: the number of frames (spread over the sequence, the clicked
        one among them) the lengths are refined over; 0 or 1 leaves it out.
    lengths : FitConfig
        Step 4b's fit (the lengths and the key frames' motion free).
    reacquire : ReacquireConfig or None
        Step 6: points the tracking lost re-acquired where the fitted model
        sees them, and their frames refitted
        (:mod:`mocaplab.fitting.reacquire`); None (or no images given) leaves
        it out.
    reacquire_weak : float or None
        Step 6's re-acquisition also in step 4, frame after frame, for the
        parts a frame's tracks hold weakly: those on which fewer of the
        frame's tracked points lie (segmented at its start) than this share
        of the clicked frame's.  Their lost points are looked for where the
        frame's start puts them and, after its fit, where the fit puts them,
        and the frame is fitted again with them, the DoFs that move nothing
        but weak parts free (the rest of the body is held by the tracks the
        first fit had; on the demo's dataset this refit takes half the
        time of a whole one).  A limb whose tracks all end
        (on the studio walk the left leg, behind the right in its last
        swing, from frame 22) is otherwise held by its outline alone until
        step 6; that outline fits two postures of it about equally (frame 23:
        costs 253 and 251 at the wrong and the right one), and a wrong one
        carries the next frame's start off (frame 24's fit stops at cost 296
        where the right posture's basin reaches 211): with the tracking's
        ``own_surface`` and ``model_error`` the left foot ended 104 mm off,
        0.3-0.55 m in the last frames.  Dev fits of `mocaplab bench fit`'s
        walk from those tracks, without / with: MPJPE 16.6 / 11.0 mm, the left
        foot 104 / 21 mm, limb lengths 4.6 / 3.4 mm (a share of 0.5: 11.0-11.2
        mm and more parts searched; after the fit only: 11.0 mm; at the start
        only: 15.9 mm).  On the small studio with the left leg's tracks cut
        after two frames, the leg's worst joint 220 / 51 mm off (161 mm when
        looked for after the fit only: the outline alone has put the leg
        wrong, and its points are not where that fit looks; `bench fit`
        after the fit only, 10.89 mm in 100 s against 10.97 mm in 109 s,
        without the second fit 15.5 mm).  None leaves step 4 to the tracks.
    reacquire_weak_points : int or None
        At most this many of a weak part's lost points are looked for in a
        frame (the most recently observed first, so that the points found in
        the frame before carry on): the frame's fit uses ``motion.max_points``
        attractors of the whole body, and step 6 looks for every lost point
        of every part afterwards.  From frame 10 of the demo's walk on, 6-7
        parts are weak with about 2,000 lost points among them, which three
        matches each cost; None looks for them all.
    hidden_points : int
        A rotation DoF is hidden in a frame when the parts it moves drew
        fewer attractors and outline rays than this in the frame's fit.  At
        10, on the subject of other proportions, a left leg crossing behind
        the right drew 10-30 (the right leg's points among them) and was
        carried off by them, its ankle half a metre away by the last frame
        (`mocaplab bench fit`: 33.4 mm over the sequence against 27.5 at 20,
        the default walk 16.4 against 16.6).
    hidden_sigma : float or None
        Radians: the reference prior of a hidden DoF (the previous posture in
        step 4, the gap's interpolation in step 5); None treats every DoF as
        seen.
    functional : FunctionalConfig or None
        Step 3b: joint centres from the parts' tracked motions; None leaves
        it out.  With the tracking's lost points found again
        (``TrackingConfig.pause``), whose trajectories run longer, it is on
        by default: `mocaplab bench fit`, with / without it, the studio walk
        11.4 / 16.4 mm over all joints (knees 8.2 / 15.8 mm; 14.7 / 17.2
        while the joint centres were robust, :attr:`FitConfig.robust_types`),
        the subject of other proportions 21.8 / 27.6 mm (22.4 / 23.4).
        Before the pause it was off: on the walk the left leg, behind the
        right in its last swing, ran off with it (20.5 against 16.6 mm), and
        the fit of limbs the cameras barely see still moves by centimetres
        under small changes of the body.
    """

    body: FitConfig = field(default_factory=lambda: FitConfig(
        free=("motion", "lengths", "shape"), rounds=3, max_points=1200, max_nfev=25,
        model_sigma=0.016, stiffness=SPINE_STIFFNESS))
    motion: FitConfig = field(default_factory=lambda: FitConfig(
        free=("motion",), rounds=2, max_points=800, max_nfev=20, smooth_sigma=(0.2, 0.05),
        stiffness=SPINE_STIFFNESS))
    click_sigma_px: float = 6.0
    attach_sigma: float = 0.015
    max_attached: int = 400
    damping: float = 0.5
    smooth: bool = True
    silhouette_sigma_px: float | None = 1.5
    silhouette_spacing_px: float = 8.0
    keyframes: int = 6
    lengths: FitConfig = field(default_factory=lambda: FitConfig(
        free=("motion", "lengths"), rounds=2, max_points=600, max_nfev=15,
        stiffness=SPINE_STIFFNESS))
    reacquire: ReacquireConfig | None = field(default_factory=ReacquireConfig)
    reacquire_weak: float | None = 0.2
    reacquire_weak_points: int | None = 200
    hidden_points: int = 20
    hidden_sigma: float | None = 0.03
    functional: FunctionalConfig | None = field(default_factory=FunctionalConfig)

    def __post_init__(self):
        if not isinstance(self.keyframes, int) or self.keyframes < 0:
            raise ConfigError(f"SequenceConfig.keyframes: expected an integer >= 0, got "
                              f"{self.keyframes!r}")
        for name in ("click_sigma_px", "attach_sigma", "silhouette_spacing_px"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
                raise ConfigError(f"SequenceConfig.{name}: expected a positive number, got {v!r}")
        v = self.silhouette_sigma_px
        if v is not None and not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
            raise ConfigError(f"SequenceConfig.silhouette_sigma_px: expected a positive number "
                              f"or None, got {v!r}")
        if not isinstance(self.hidden_points, int) or self.hidden_points < 0:
            raise ConfigError(f"SequenceConfig.hidden_points: expected an integer >= 0, got "
                              f"{self.hidden_points!r}")
        v = self.reacquire_weak
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)
                              or not np.isfinite(v) or v <= 0):
            raise ConfigError(f"SequenceConfig.reacquire_weak: expected None or a positive "
                              f"number (a share of the clicked frame's observations), got {v!r}")
        v = self.reacquire_weak_points
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise ConfigError(f"SequenceConfig.reacquire_weak_points: expected None or an "
                              f"integer >= 1, got {v!r}")
        v = self.hidden_sigma
        if v is not None and not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
            raise ConfigError(f"SequenceConfig.hidden_sigma: expected a positive number (radians) "
                              f"or None, got {v!r}")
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
    world_from_fit : ndarray, shape (3, 3)
        The rotation from the frame the model was fitted in (z along the
        clicked torso, so the skeleton's upright rest pose and its root's
        limits fit) to the rig's world frame (a calibrated rig's world is a
        camera's, with y down): a model point ``X`` is ``world_from_fit @ X``
        in the rig's frame.
    initial : BodyState
        The clicked frame's posture from the clicks alone (before any fit).
    body : FitResult
        The fit of the body in the clicked frame.
    per_frame : list of dict
        For every frame: success, cost, seconds, attractor, attached and
        silhouette counts, outliers, RMS residuals in sigmas, points re-acquired.
    seconds : float
    trajectories : Trajectories or None
        The tracked points with the re-acquired ones filled in (the rig's
        world frame); None without re-acquisition.
    reacquired : ndarray of int, shape (F,)
        Points re-acquired in every frame.
    functional : dict
        Step 3b: per joint centre measured (its child part's name), the
        frames used, the variance factor, the sigmas of its measured
        directions and how far it moved the model's joint (mm).
    hidden : ndarray of bool, shape (F, D)
        The DoFs held as hidden in every frame (the smoothing pass's, with
        the re-acquired points' frames updated).
    steps : dict
        Wall seconds of each step, in order: ``initial`` (the clicks'
        posture), ``body`` (2), ``attachment`` (3 and 3b), ``frame_after_frame``
        (4: every frame's outline and motion, with the re-acquisition of weak
        parts), ``keyframes`` (4b),
        ``smoothing`` (5) and ``reacquisition`` (6 and its refits).
    """

    state: BodyState
    frames: np.ndarray
    world_from_fit: np.ndarray
    initial: BodyState
    body: FitResult
    per_frame: list
    seconds: float
    trajectories: Trajectories | None = None
    reacquired: np.ndarray | None = None
    functional: dict = field(default_factory=dict)
    hidden: np.ndarray | None = None
    steps: dict = field(default_factory=dict)


def upright_rotation(joints) -> np.ndarray:
    """The smallest rotation (3, 3) that turns the clicked torso (pelvis to neck, or to the
    head) onto +z; the identity when those joints are missing."""
    def at(name):
        if name in joints.parts:
            x = joints.xyz[joints.parts.index(name)]
            return x if np.isfinite(x).all() else None
        return None

    low = at("pelvis")
    high = next((x for x in (at("neck"), at("head")) if x is not None), None)
    if low is None or high is None or np.linalg.norm(high - low) < 1e-6:
        return np.eye(3)
    u = (high - low) / np.linalg.norm(high - low)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(u, z)
    c = float(u @ z)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1.0 + c)


def upright_inputs(cameras: Sequence[Camera], traj: Trajectories, clicks: Clicks,
                   sigma_px: float):
    """The inputs in the fit's frame (upright along the clicked torso, :func:`upright_rotation`).

    Returns the rotation ``R`` (fit from world), the cameras and the
    trajectories in that frame, and the clicks as 2-D and 3-D joints there.
    """
    R = upright_rotation(triangulate_clicks(cameras, clicks, sigma_px=sigma_px))
    cams = [cam.with_pose(cam.R @ R.T, cam.t) for cam in cameras]
    traj = replace(traj, xyz=traj.xyz @ R.T, cov=R @ traj.cov @ R.T)
    j2 = Joints2D(tuple(cams), clicks.parts, clicks.xy, sigma_px)
    return R, cams, traj, j2, triangulate_clicks(cams, clicks, sigma_px=sigma_px)


def _sigmas(cov: np.ndarray) -> np.ndarray:
    return np.sqrt(np.clip(np.trace(cov, axis1=-2, axis2=-1) / 3.0, 1e-10, None))


def dof_parts(skeleton) -> np.ndarray:
    """Which parts every DoF moves: bool (D, P), the part on its node and all below it."""
    out = np.zeros((skeleton.n_dofs, len(skeleton.parts)), bool)
    for p, part in enumerate(skeleton.parts):
        out[skeleton.ancestors(part.node), p] = True
    return out


def hidden_dofs(skeleton, seen, min_points: int) -> np.ndarray:
    """The rotation DoFs that frames do not see: bool (F, D).

    ``seen`` (F, P) counts the observations that fell on each part in each
    frame (:attr:`~mocaplab.fitting.solve.FitResult.seen`).  A DoF is hidden
    in a frame when the parts it moves (:func:`dof_parts`) have fewer than
    ``min_points`` of them together.  Translations (the root's) are never
    hidden.
    """
    seen = np.asarray(seen)
    P = len(skeleton.parts)
    if seen.ndim != 2 or seen.shape[1] != P:
        raise ShapeError(f"hidden_dofs: expected seen of shape (F, {P}), got {seen.shape}")
    on_dof = seen @ dof_parts(skeleton).T.astype(np.int64)             # (F, D)
    rotation = np.array([d.kind != "translation" for d in skeleton.dofs])
    return (on_dof < min_points) & rotation


def fill_hidden(thetas, hidden) -> np.ndarray:
    """Every hidden DoF's values (F, D) interpolated across its gap.

    Linearly between the frames that see it on either side of a gap, held at
    the nearest such frame where the gap reaches the sequence's start or end;
    a DoF hidden in every frame is left as it is.
    """
    out = np.array(thetas, dtype=np.float64)
    frames = np.arange(len(out))
    for d in range(out.shape[1]):
        seen = ~hidden[:, d]
        if seen.all() or not seen.any():
            continue
        out[~seen, d] = np.interp(frames[~seen], frames[seen], out[seen, d])
    return out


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
    return res.state.theta[0], res.seen[0], {
        "success": res.success, "cost": round(res.cost[-1], 3),
        "seconds": round(time.perf_counter() - t0, 3),
        "attractors": 0 if obs.attractors is None else len(obs.attractors),
        "attached": 0 if obs.attached is None else len(obs.attached),
        "silhouettes": 0 if obs.silhouettes is None else len(obs.silhouettes),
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


def _travels(source) -> bool:
    """Whether a source of frames or masks is light to send to a task elsewhere: none, or one
    that reads a dataset in a folder (:class:`~mocaplab.stages.DatasetFrames`,
    :class:`~mocaplab.stages.DatasetMasks`: the task opens it there), not one that holds its
    images."""
    return source is None or isinstance(getattr(source, "dataset", None), Dataset)


def _map(executor, fn, jobs, progress: bool, desc: str):
    return list(progress_bar(map_tasks(executor, fn, jobs), total=len(jobs), desc=desc,
                             disable=not progress))


def fit_sequence(model: BodyModel, cameras: Sequence[Camera], traj: Trajectories, clicks: Clicks,
                 config: SequenceConfig = SequenceConfig(), *, masks=None, images=None,
                 executor=None, progress: bool = False) -> SequenceFit:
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
    masks : callable, optional
        ``masks(frame)`` gives the person's mask in every camera for a frame
        number of ``traj.frames`` (e.g. :class:`mocaplab.stages.DatasetMasks`):
        their outlines are the silhouette observations
        (:mod:`mocaplab.fitting.silhouettes`).
    images : callable, optional
        ``images(frame)`` gives a frame of every camera (the processed images,
        e.g. :class:`mocaplab.stages.DatasetFrames`): the matcher re-acquires
        lost points there (step 6).
    executor : concurrent.futures.Executor, optional
        Fits the frames in parallel, and runs step 6's re-acquisition as
        shares of the points when ``images`` and ``masks`` read a dataset in
        a folder (the results do not depend on it, but for the rounding of
        the re-acquired positions).
    progress : bool

    Returns
    -------
    SequenceFit
    """
    t0 = time.perf_counter()
    steps: dict[str, float] = {}     # each step's wall seconds (SequenceFit.steps)
    mark = t0

    def lap(step: str) -> None:
        nonlocal mark
        now = time.perf_counter()
        steps[step], mark = round(now - mark, 2), now

    frames = np.asarray(traj.frames)
    if clicks.frame not in frames:
        raise ConfigError(f"clicks: frame {clicks.frame} is not one of the tracked frames "
                          f"{int(frames[0])}..{int(frames[-1])}")
    row0 = int(np.nonzero(frames == clicks.frame)[0][0])
    R, cameras, traj, j2, j3 = upright_inputs(cameras, traj, clicks, config.click_sigma_px)
    initial = initial_posture(model, j3, clicks=j2)
    lap("initial")
    # 2. the body in the clicked frame
    def outline(row):
        if masks is None or config.silhouette_sigma_px is None:
            return {}
        mk = masks(int(frames[row]))
        return {"silhouettes": silhouettes_from_masks(cameras, mk,
                                                      sigma_px=config.silhouette_sigma_px,
                                                      spacing_px=config.silhouette_spacing_px),
                "inside": mask_distances(cameras, mk, sigma_px=config.silhouette_sigma_px)}

    obs0 = replace(frame_observations(traj, row0, clicks=j2), **outline(row0))
    body = fit(model, [obs0], initial, config.body)
    shape = body.state
    lap("body")
    # 3. tracked points attached to their parts
    parts, local = attach(model, shape, np.nan_to_num(traj.xyz[row0], nan=1e6),
                          outlier=config.body.outlier)
    # 3b. the joint centres their motions measure, and the body again with them
    centres, functional = None, {}
    if config.functional is not None:
        sk = model.skeleton
        prior = sk.joint_positions(shape.theta[0], shape.scales)[[p.node for p in sk.parts]]
        centres, functional = functional_joints(sk, traj.xyz, parts, row0, prior,
                                                config.functional)
    if centres is not None:
        # from the clicks' posture again, not on from the first fit: a second pass of the
        # same fit drifts (the arms' lengths by a centimetre, the sequence worse)
        obs0 = replace(obs0, joints=centres)
        body = fit(model, [obs0], initial, config.body)
        shape = body.state
        parts, local = attach(model, shape, np.nan_to_num(traj.xyz[row0], nan=1e6),
                              outlier=config.body.outlier)
    lap("attachment")
    # 4. every frame's motion, outward from the clicked frame: each starts from its
    # predecessors' (constant angular velocity), so a limb with few points follows
    # the motion instead of starting from the clicked frame's posture
    obs = [replace(frame_observations(traj, row, parts=parts, local=local,
                                      attach_sigma=config.attach_sigma,
                                      max_attached=config.max_attached,
                                      clicks=j2 if row == row0 else None),
                   joints=centres if row == row0 else None, **outline(row))
           for row in range(len(frames))]
    # the DoFs each frame does not see, and their reference sigmas
    sk = model.skeleton
    translation = np.array([d.kind == "translation" for d in sk.dofs])
    hidden = np.zeros((len(frames), sk.n_dofs), bool)
    seen = np.zeros((len(frames), len(sk.parts)), np.int64)   # each frame's fit's data per part

    def hidden_in(row, counts):
        """The DoFs of row ``row`` hidden by ``counts`` (P,) of observations per part."""
        if config.hidden_sigma is None or row == row0:      # the clicks see every joint
            return np.zeros(sk.n_dofs, bool)
        return hidden_dofs(sk, counts[None], config.hidden_points)[0]

    def reference_sigma(row, smooth_sigma):
        """Per DoF: hidden_sigma where hidden, else smooth_sigma (inf without one)."""
        if not hidden[row].any():
            return None
        rot, trans = (np.inf, np.inf) if smooth_sigma is None else smooth_sigma
        base = np.where(translation, trans, rot)
        return np.where(hidden[row], config.hidden_sigma, base)

    motion = replace(config.motion, smooth_sigma=None)  # the clicked frame: no neighbour yet
    thetas = np.zeros((len(frames), model.skeleton.n_dofs))
    per_frame: list = [None] * len(frames)
    thetas[row0], seen[row0], per_frame[row0] = _fit_one(model, obs[row0], shape, motion)
    # the lost points of the parts a frame's tracks hold weakly, re-acquired frame after
    # frame where its start and its fit put them (SequenceConfig.reacquire_weak)
    work = None
    if images is not None and config.reacquire is not None and config.reacquire_weak is not None:
        work = Reacquisition(model, cameras, traj, parts, local, images, row0=row0, masks=masks,
                             config=config.reacquire)
    P = len(sk.parts)

    def on_parts(row, theta) -> np.ndarray:
        """(P,) how many of row ``row``'s tracked points lie on each part at posture ``theta``
        (the segmentation of the fit, section 3.3)."""
        X = traj.xyz[row][np.isfinite(traj.xyz[row]).all(axis=1)]
        pose = Pose(model, theta, shape.scales, shape.shape, shape.radii)
        part = segment(model, pose, X, outlier=config.motion.outlier)[0]
        return np.bincount(part[part >= 0], minlength=P)

    held0 = on_parts(row0, thetas[row0]) if work is not None else None
    moves = dof_parts(sk)

    def weak_fit(weak) -> FitConfig | None:
        """The refit of the ``weak`` parts: the motion fit with only the DoFs free that move
        nothing but weak parts (None if there are none)."""
        own = moves.any(axis=1) & ~(moves & ~weak[None]).any(axis=1)
        if not own.any():
            return None
        return replace(config.motion, fixed=config.motion.fixed + tuple(
            d.name for d, o in zip(sk.dofs, own, strict=True) if not o))

    def reacquired(row, weak) -> bool:
        """Re-acquire the ``weak`` parts' lost points of row ``row`` at ``thetas[row]``; the
        row's observations renewed if any were found."""
        if work is None or not weak.any() or \
                not work.row(replace(shape, theta=thetas), row, only=weak,
                             per_part=config.reacquire_weak_points):
            return False
        now = replace(traj, xyz=work.xyz, cov=work.cov)
        obs[row] = replace(obs[row], attractors=frame_observations(now, row).attractors,
                           attached=frame_observations(
                               now, row, parts=parts, local=local,
                               attach_sigma=config.attach_sigma,
                               max_attached=config.max_attached).attached)
        return True

    bar = progress_bar(total=len(frames), desc="fit frames", disable=not progress)
    for rows in (range(row0 + 1, len(frames)), range(row0 - 1, -1, -1)):
        rows = list(rows)
        for i, row in enumerate(rows):
            prev = rows[i - 1] if i else row0
            if i:
                before = rows[i - 2] if i >= 2 else row0
                start = thetas[prev] + config.damping * (thetas[prev] - thetas[before])
            else:
                start = _displaced(model, thetas[prev], parts, local, traj, prev, row)
            # the previous posture as the reference: a part the frame does not see
            # stays where it was rather than flying off on its last velocity (held
            # tighter where the previous frame saw nothing of it)
            hidden[row] = hidden_in(row, seen[prev])

            def fit_row(posture, cfg, row=row, prev=prev):
                thetas[row], seen[row], per_frame[row] = _fit_one(
                    model, replace(obs[row], reference=thetas[prev],
                                   reference_sigma=reference_sigma(row, config.motion.smooth_sigma)),
                    shape.with_theta(posture), cfg)

            # the parts that hold less than reacquire_weak of the clicked frame's tracked points
            weak = (on_parts(row, start) < config.reacquire_weak * held0
                    if work is not None else np.zeros(P, bool))
            thetas[row] = start
            reacquired(row, weak)       # their lost points, where the start puts them
            fit_row(start, config.motion)
            again = weak_fit(weak)
            if again is not None and reacquired(row, weak):     # and where the fit puts them
                fit_row(thetas[row].copy(), again)
            bar.update(1)
    bar.close()
    found = np.zeros(len(frames), np.int64)
    if work is not None:
        traj, found = work.trajectories(), work.found.copy()
    hidden = np.stack([hidden_in(row, seen[row]) for row in range(len(frames))])
    lap("frame_after_frame")
    # 4b. the lengths over key frames, then the points attached again with them
    if config.keyframes > 1 and len(frames) > 2:
        keys = np.unique(np.r_[row0, np.round(np.linspace(0, len(frames) - 1,
                                                          config.keyframes)).astype(int)])
        # a hidden limb held where step 4 left it: the key frames have no neighbours
        held = [replace(obs[k], reference=thetas[k], reference_sigma=reference_sigma(k, None))
                if hidden[k].any() else obs[k] for k in keys]
        res = fit(model, held, shape.with_theta(thetas[keys]), config.lengths)
        shape = replace(shape, scales=res.state.scales)
        thetas[keys] = res.state.theta
        parts, local = attach(model, shape.with_theta(thetas[row0]),
                              np.nan_to_num(traj.xyz[row0], nan=1e6), outlier=config.body.outlier)
        obs = [replace(o, attached=frame_observations(
                   traj, row, parts=parts, local=local, attach_sigma=config.attach_sigma,
                   max_attached=config.max_attached).attached)
               for row, o in enumerate(obs)]
    lap("keyframes")
    # 5. smoothing, every frame independently (in parallel): the mean of its neighbours'
    # postures as its reference; a hidden DoF's reference is its gap's interpolation
    def refit(rows, thetas, per_frame, desc):
        filled = fill_hidden(thetas, hidden)
        ref = filled.copy()
        if len(frames) > 2:
            ref[1:-1] = 0.5 * (filled[:-2] + filled[2:])
        ref[hidden] = filled[hidden]
        jobs = [(model, replace(obs[k], reference=ref[k],
                                reference_sigma=reference_sigma(k, config.motion.smooth_sigma)),
                 shape.with_theta(filled[k]), config.motion) for k in rows]
        out = _map(executor, _fit_one, jobs, progress, desc)
        thetas = thetas.copy()
        for k, o in zip(rows, out, strict=True):
            thetas[k], seen[k], per_frame[k] = o
        return thetas

    if config.smooth and len(frames) > 2:
        thetas = refit(range(len(frames)), thetas, per_frame, "smooth")
    lap("smoothing")
    # 6. the points the tracking lost, re-acquired where the model sees them; their
    # frames refitted
    tracks = None
    if images is not None and config.reacquire is not None:
        for _ in range(config.reacquire.passes):
            before = traj.xyz
            traj, new = reacquire(model, replace(shape, theta=thetas), cameras, traj, parts,
                                  local, images, row0=row0, masks=masks,
                                  config=config.reacquire,
                                  executor=executor if _travels(images) and _travels(masks)
                                  else None)
            found += new
            rows = [int(k) for k in np.nonzero(new)[0]]
            if not rows:
                break
            for k in rows:
                # the re-acquired points see their parts
                got = np.isfinite(traj.xyz[k]).all(axis=1) & ~np.isfinite(before[k]).all(axis=1)
                counts = seen[k] + np.bincount(parts[got & (parts >= 0)], minlength=len(sk.parts))
                hidden[k] = hidden_in(k, counts)
                obs[k] = replace(frame_observations(
                    traj, k, parts=parts, local=local, attach_sigma=config.attach_sigma,
                    max_attached=config.max_attached, clicks=j2 if k == row0 else None),
                    silhouettes=obs[k].silhouettes, inside=obs[k].inside, joints=obs[k].joints)
            thetas = refit(rows, thetas, per_frame, "refit")
        tracks = replace(traj, xyz=traj.xyz @ R, cov=R.T @ traj.cov @ R)
    lap("reacquisition")
    for k in range(len(frames)):
        per_frame[k] = {**per_frame[k], "reacquired": int(found[k])}
    state = replace(shape, theta=thetas)
    return SequenceFit(state, frames, R.T, initial, body, per_frame,
                       round(time.perf_counter() - t0, 2), tracks, found, functional, hidden,
                       steps)
