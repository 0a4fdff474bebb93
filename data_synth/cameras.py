"""The studio's rig: cameras in a line converging on the walking volume."""

from __future__ import annotations

import numpy as np

from mocaplab.camera import Camera, Rig

from .config import CameraConfig

__all__ = ["camera_names", "look_at", "studio_rig"]


def camera_names(count: int) -> list[str]:
    """``left, center, right`` for three cameras, ``cam0 .. camN`` otherwise."""
    if count == 3:
        return ["left", "center", "right"]
    if count == 2:
        return ["left", "right"]
    return [f"cam{i}" for i in range(count)]


def look_at(centre, target, up=(0.0, 0.0, 1.0)):
    """World2cam ``(R, t)`` of a camera at ``centre`` looking at ``target`` (image y down)."""
    centre = np.asarray(centre, dtype=np.float64)
    f = np.asarray(target, dtype=np.float64) - centre
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    return R, -R @ centre


def studio_rig(cfg: CameraConfig, rng: np.random.Generator, *, heading_deg: float = 0.0,
               centre=(0.0, 0.0)) -> tuple[Rig, np.ndarray, np.ndarray]:
    """The true rig, per-camera gains and offsets.

    The cameras stand on a line parallel to the walking direction, ``distance``
    metres to its right side, ``baseline`` apart, all aimed at the point of the
    walking line at ``aim_height``.  Each camera has its own principal point,
    distortion (around ``k1, k2``), gain and offset.
    """
    h = np.deg2rad(heading_deg)
    walk = np.array([np.cos(h), np.sin(h), 0.0])
    side = np.array([np.sin(h), -np.cos(h), 0.0])  # to the walker's right
    c0 = np.array([centre[0], centre[1], 0.0])
    aim = c0 + np.array([0.0, 0.0, cfg.aim_height])
    names = camera_names(cfg.count)
    cams = []
    for i, name in enumerate(names):
        along = (i - (cfg.count - 1) / 2) * cfg.baseline
        pos = c0 + side * cfg.distance + walk * along + np.array([0.0, 0.0, cfg.height])
        R, t = look_at(pos, aim)
        # Small roll as a real tripod has.
        roll = rng.normal(0.0, np.deg2rad(0.4))
        Rr = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]])
        R, t = Rr @ R, Rr @ t
        f = cfg.focal * (1.0 + rng.normal(0.0, 0.01))
        cx = (cfg.width - 1) / 2 + rng.uniform(-1, 1) * cfg.principal_jitter_px
        cy = (cfg.image_height - 1) / 2 + rng.uniform(-1, 1) * cfg.principal_jitter_px
        dist = (
            cfg.k1 * (1.0 + rng.normal(0.0, 0.1)),
            cfg.k2 * (1.0 + rng.normal(0.0, 0.1)),
            cfg.tangential * rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.0),
            cfg.tangential * rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.0),
            cfg.k3,
        )
        cams.append(Camera.from_matrices(name, (cfg.width, cfg.image_height),
                                         [[f, 0, cx], [0, f, cy], [0, 0, 1]], dist, R, t))
    gains = 1.0 + rng.uniform(-1, 1, cfg.count) * cfg.gain_jitter
    offsets = rng.uniform(-1, 1, cfg.count) * cfg.offset_jitter
    return Rig(tuple(cams), {"source": "studio truth"}), gains, offsets
