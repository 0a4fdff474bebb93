"""The initial posture from a few clicked joints (the paper, section 4.2).

"The algorithm is initialized by letting the user specify an approximate
posture and position of the model in the first frame of the sequence."  The
user clicks the approximate image positions of a few key joints in one frame
of every camera (or a clicks file plays that part, see
:func:`read_clicks`); they are intersected into 3-D (:func:`mocaplab.geometry.intersect`)
and the posture follows by inverse kinematics: the model's joints fitted to
them by the least squares of :mod:`~mocaplab.fitting.solve`, from the rest
pose placed at the pelvis and turned, of a few headings, to the one that fits
best.

A *joint* is named by the body part whose proximal end it is: ``thigh_l`` is
the left hip, ``shank_l`` the left knee, ``foot_l`` the left ankle,
``upper_arm_l`` the left shoulder, ``forearm_l`` the elbow, ``hand_l`` the
wrist, ``pelvis`` the root, ``neck`` the base of the neck, ``head`` the top of
the neck.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ..body.model import BodyModel
from ..camera import Camera
from ..errors import DatasetError, ShapeError, check_array
from ..geometry import intersect
from .layout import BodyState
from .observations import FrameObservations, Joints2D, Joints3D
from .solve import FitConfig, fit

__all__ = ["CLICK_JOINTS", "Clicks", "clicks_from_dict", "clicks_to_dict", "initial_posture",
           "triangulate_clicks"]

#: The joints a user is asked to click, by the part whose proximal end each is.
CLICK_JOINTS = ("pelvis", "neck", "head", "upper_arm_l", "forearm_l", "hand_l", "upper_arm_r",
                "forearm_r", "hand_r", "thigh_l", "shank_l", "foot_l", "thigh_r", "shank_r",
                "foot_r")


@dataclass(frozen=True)
class Clicks:
    """Joint positions clicked in one frame of every camera.

    Attributes
    ----------
    frame : int
    parts : tuple of str, length K
        The joint of each column (see the module's naming).
    xy : ndarray, shape (C, K, 2)
        Pixels in the processed images (fields of interlaced video); NaN where
        a joint was not clicked in a camera.
    note : str
        Where they come from (a person; the studio's simulated clicks).
    """

    frame: int
    parts: tuple[str, ...]
    xy: np.ndarray
    note: str = ""

    def __post_init__(self):
        parts = tuple(str(p) for p in self.parts)
        xy = check_array("Clicks.xy", self.xy, ("C", len(parts), 2))
        object.__setattr__(self, "parts", parts)
        object.__setattr__(self, "xy", xy)


def clicks_to_dict(clicks: Clicks, cameras: Sequence[str]) -> dict:
    """The JSON layout of ``clicks.json``: ``{frame, note, joints: {part: {camera: [x, y]}}}``."""
    joints = {}
    for k, p in enumerate(clicks.parts):
        joints[p] = {cam: [round(float(v), 3) for v in clicks.xy[c, k]]
                     for c, cam in enumerate(cameras) if np.isfinite(clicks.xy[c, k]).all()}
    return {"frame": int(clicks.frame), "note": clicks.note, "joints": joints}


def clicks_from_dict(d: Mapping, cameras: Sequence[str], *, source: str = "clicks.json") -> Clicks:
    """Read the layout of :func:`clicks_to_dict`; errors name the file and the field."""
    try:
        frame = int(d["frame"])
        joints = d["joints"]
        parts = list(joints)
        xy = np.full((len(cameras), len(parts), 2), np.nan)
        for k, p in enumerate(parts):
            for cam, v in joints[p].items():
                if cam not in cameras:
                    raise DatasetError(f"{source}: joints.{p}: no camera {cam!r} in the rig "
                                       f"({list(cameras)})")
                xy[list(cameras).index(cam), k] = [float(v[0]), float(v[1])]
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
        raise DatasetError(f"{source}: expected {{frame, joints: {{part: {{camera: [x, y]}}}}}} "
                           f"({type(e).__name__}: {e})") from None
    return Clicks(frame, tuple(parts), xy, str(d.get("note", "")))


def triangulate_clicks(cameras: Sequence[Camera], clicks: Clicks, *, sigma_px: float = 5.0
                       ) -> Joints3D:
    """3-D joints by forward intersection of the clicks (NaN for joints seen in fewer than two)."""
    if clicks.xy.shape[0] != len(cameras):
        raise ShapeError(f"clicks: {clicks.xy.shape[0]} cameras for a rig of {len(cameras)}")
    inter = intersect(cameras, clicks.xy, sigma_px=sigma_px)
    X = np.where(inter.success[:, None], inter.xyz, np.nan)
    sig = np.sqrt(np.nan_to_num(np.trace(inter.cov, axis1=1, axis2=2), nan=1.0) / 3)
    return Joints3D(clicks.parts, X, np.maximum(sig, 0.01))


def _heading_guess(model: BodyModel, joints: Joints3D) -> float:
    """The root's heading that turns the rest pose's left-right hip line onto the clicked one."""
    sk = model.skeleton
    rest = sk.joint_positions(sk.rest_state())
    pairs = [("thigh_l", "thigh_r"), ("upper_arm_l", "upper_arm_r"), ("foot_l", "foot_r")]
    for a, b in pairs:
        if a in joints.parts and b in joints.parts:
            pa, pb = (joints.xyz[joints.parts.index(n)] for n in (a, b))
            if np.isfinite(pa).all() and np.isfinite(pb).all():
                ra = rest[sk.parts[sk.part_index(a)].node]
                rb = rest[sk.parts[sk.part_index(b)].node]
                d0, d1 = (ra - rb)[:2], (pa - pb)[:2]
                return float(np.arctan2(d1[1], d1[0]) - np.arctan2(d0[1], d0[0]))
    return 0.0


def initial_posture(model: BodyModel, joints: Joints3D, *, clicks: Joints2D | None = None,
                    scales=None, config: FitConfig | None = None) -> BodyState:
    """The posture (and, optionally, lengths) that puts the model's joints on the clicked ones.

    Inverse kinematics as a fit (eq. 13) of the 3-D joints (and the clicks'
    reprojections when given), with soft joint limits and a weak pull toward
    the rest pose for the DoFs the joints do not fix (twists, wrists).  The
    root starts at the pelvis click, turned to the heading of the clicked hip
    line; headings half a turn and a quarter turn away are tried as well and
    the best fit is kept.

    Parameters
    ----------
    model : BodyModel
    joints : Joints3D
        From :func:`triangulate_clicks`; needs ``pelvis`` (or the two hips).
    clicks : Joints2D, optional
    scales : array_like, shape (P,), optional
        Length coefficients (default: from the clicked joints' spread against
        the model's, one factor for the whole body).
    config : FitConfig, optional
        Default: motion only, three rounds.
    """
    sk = model.skeleton
    ok = np.isfinite(joints.xyz).all(axis=1)
    if ok.sum() < 3:
        raise ShapeError(f"initial_posture: need at least 3 joints seen in two cameras, got "
                         f"{int(ok.sum())}")
    names = [p for p, g in zip(joints.parts, ok, strict=True) if g]
    X = joints.xyz[ok]
    if "pelvis" in names:
        root = X[names.index("pelvis")]
    elif "thigh_l" in names and "thigh_r" in names:
        root = 0.5 * (X[names.index("thigh_l")] + X[names.index("thigh_r")])
    else:
        root = X.mean(axis=0)
    rest = sk.joint_positions(sk.rest_state())
    if scales is None:
        model_j = rest[[sk.parts[sk.part_index(n)].node for n in names]]
        spread = np.linalg.norm(X - X.mean(0), axis=1).mean()
        spread0 = np.linalg.norm(model_j - model_j.mean(0), axis=1).mean()
        scales = np.full(len(sk.parts), float(np.clip(spread / spread0, 0.7, 1.4)))
    # the triangulated clicks robust too: a joint clicked in the wrong place must not drag
    # the posture (FitConfig.robust_types leaves the joints plain for the measured centres)
    cfg = config or FitConfig(free=("motion",), rounds=1, max_nfev=60, smooth_sigma=(1.0, 1.0),
                              robust_types=FitConfig().robust_types + ("joints",))
    heading = _heading_guess(model, joints)
    best = None
    for turn in (0.0, np.pi, 0.5 * np.pi, -0.5 * np.pi):
        theta = sk.rest_state()
        for i, v in zip(("root_tx", "root_ty", "root_tz"), root, strict=True):
            theta[sk.dof_index(i)] = v
        theta[sk.dof_index("root_rz")] = heading + turn
        reference = theta.copy()
        obs = FrameObservations(joints=joints, clicks=clicks, reference=reference)
        res = fit(model, [obs], BodyState.initial(model, theta, scales), cfg)
        if best is None or res.cost[-1] < best.cost[-1]:
            best = res
    return best.state
