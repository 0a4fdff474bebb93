"""A walk in the single-DoF state vector of the skeleton.

Sagittal joint angles over a gait cycle follow the shape of published normal
gait data (Winter, *Biomechanics and Motor Control of Human Movement*, 4th
ed., ch. 10 and appendix A): hip about +30 deg flexion at heel strike to
-10 deg extension at push-off, knee about 5-20 deg in stance and about 60 deg
in swing, ankle about -15 to +10 deg; arms swing about +-20 deg in antiphase
with the legs.  Curves are periodic cubic splines through the keypoints below
(percent of the cycle from left heel strike, degrees).  The pelvis height is
set so that the lower foot touches the ground (z = 0) in every frame, which
gives the pelvis its rise and fall.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline

from mocaplab.body.skeleton import Skeleton

from .config import MotionConfig

__all__ = ["GAIT_KEYPOINTS", "gait_angles", "walk_states"]

GAIT_KEYPOINTS: dict[str, list[tuple[float, float]]] = {
    "hip_flex": [(0, 30), (10, 27), (30, 10), (52, -9), (62, 0), (75, 24), (87, 33)],
    "hip_abd": [(0, 1), (15, -4), (45, -2), (65, 4), (85, 2)],
    "hip_rot": [(0, 3), (20, -2), (50, -4), (70, 2), (90, 4)],
    "knee_flex": [(0, 4), (15, 18), (40, 5), (62, 40), (73, 62), (87, 30), (96, 4)],
    "ankle_flex": [(0, 0), (8, -6), (45, 10), (62, -17), (75, -4), (90, 1)],
    "ankle_inv": [(0, 3), (15, -3), (55, -1), (70, 4)],
}


def _periodic(points):
    p = np.array(points, dtype=np.float64)
    x = np.concatenate([p[:, 0], [100.0]]) / 100.0
    y = np.deg2rad(np.concatenate([p[:, 1], [p[0, 1]]]))
    return CubicSpline(x, y, bc_type="periodic")


_CURVES = {k: _periodic(v) for k, v in GAIT_KEYPOINTS.items()}


def gait_angles(phase) -> dict[str, np.ndarray]:
    """Joint angles (radians) of one leg at gait phase(s) in [0, 1) (0 = heel strike)."""
    ph = np.mod(np.asarray(phase, dtype=np.float64), 1.0)
    return {k: c(ph) for k, c in _CURVES.items()}


def _smooth_noise(times, n, amplitude, rng):
    """Smooth random curves (n, T): a few slow sinusoids per curve."""
    k = 3
    freq = rng.uniform(0.2, 1.5, size=(n, k))
    phase = rng.uniform(0, 2 * np.pi, size=(n, k))
    amp = rng.normal(0, amplitude / np.sqrt(k), size=(n, k))
    return np.sum(amp[..., None] * np.sin(2 * np.pi * freq[..., None] * times + phase[..., None]),
                  axis=1)


def walk_states(skeleton: Skeleton, cfg: MotionConfig, times, rng: np.random.Generator,
                lowest_point=None) -> np.ndarray:
    """States (len(times), D) of a walk across the studio.

    Parameters
    ----------
    skeleton : Skeleton
    cfg : MotionConfig
    times : array_like, shape (T,)
        Seconds from the start of the sequence.
    rng : numpy.random.Generator
        Draws the subject's small, smooth deviations from the mean gait.
    lowest_point : callable, optional
        ``lowest_point(states) -> (T,)`` height of the lowest body point for
        states with ``root_tz = 0``; the root height is then chosen so that
        this point touches the ground.  Without it the pelvis keeps the
        standing height of the skeleton.
    """
    t = np.asarray(times, dtype=np.float64)
    D = skeleton.n_dofs
    X = np.zeros((len(t), D))
    idx = skeleton.dof_index
    phase = cfg.phase + t / cfg.cycle
    deg = np.deg2rad
    for side, shift in (("l", 0.0), ("r", 0.5)):
        g = gait_angles(phase - shift)
        X[:, idx(f"hip_{side}_flex")] = g["hip_flex"]
        X[:, idx(f"hip_{side}_abd")] = g["hip_abd"]
        X[:, idx(f"hip_{side}_rot")] = g["hip_rot"]
        X[:, idx(f"knee_{side}_flex")] = g["knee_flex"]
        X[:, idx(f"ankle_{side}_flex")] = g["ankle_flex"]
        X[:, idx(f"ankle_{side}_inv")] = g["ankle_inv"]
        w = 2 * np.pi * (phase - shift)
        # The arm swings back while the same-side leg is forward.
        X[:, idx(f"shoulder_{side}_flex")] = deg(-4.0 - 17.0 * cfg.arm_swing * np.cos(w))
        X[:, idx(f"shoulder_{side}_abd")] = deg(9.0 + 1.5 * np.cos(w))
        X[:, idx(f"shoulder_{side}_rot")] = deg(5.0)
        X[:, idx(f"elbow_{side}_flex")] = deg(22.0 + 16.0 * cfg.arm_swing * (1 - np.cos(w)) / 2)
        X[:, idx(f"wrist_{side}_flex")] = deg(5.0 + 3.0 * np.cos(w))
    w = 2 * np.pi * phase
    yaw = deg(-4.5) * np.cos(w)
    X[:, idx("root_rz")] = np.deg2rad(cfg.heading_deg) + yaw
    X[:, idx("root_ry")] = deg(3.0 + 1.5 * np.cos(2 * w))
    X[:, idx("root_rx")] = deg(3.5) * np.sin(w)
    X[:, idx("lumbar_twist")] = -0.8 * yaw
    X[:, idx("thorax_twist")] = -0.6 * yaw
    X[:, idx("lumbar_flex")] = deg(-1.0 + 1.0 * np.cos(2 * w))
    X[:, idx("lumbar_bend")] = deg(-2.0) * np.sin(w)
    X[:, idx("neck_flex")] = deg(-3.0)
    X[:, idx("head_flex")] = deg(4.0 - 1.0 * np.cos(2 * w))
    angular = [i for i, d in enumerate(skeleton.dofs) if d.kind == "rotation"
               and not d.name.startswith("root_")]
    X[:, angular] += np.deg2rad(_smooth_noise(t, len(angular), cfg.style_noise_deg, rng)).T

    heading = np.deg2rad(cfg.heading_deg)
    direction = np.array([np.cos(heading), np.sin(heading)])
    lateral = np.array([-direction[1], direction[0]])
    t_mid = 0.5 * (t[0] + t[-1]) if len(t) else 0.0
    xy = (np.asarray(cfg.centre, dtype=np.float64)[None, :]
          + cfg.speed * (t - t_mid)[:, None] * direction
          + 0.015 * np.sin(w)[:, None] * lateral)
    X[:, idx("root_tx")] = xy[:, 0]
    X[:, idx("root_ty")] = xy[:, 1]
    if lowest_point is None:
        X[:, idx("root_tz")] = 0.95 * skeleton.height / 1.8
    else:
        X[:, idx("root_tz")] = 0.0
        X[:, idx("root_tz")] = -np.asarray(lowest_point(X))
    return X
