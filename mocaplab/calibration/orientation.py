"""Relative orientation of the cameras from the bar (section 2.1 of the paper).

The approximate cameras the bundle adjustment starts from: every camera's
rotation and baseline direction relative to the reference camera from the
essential matrix of the bar targets (Nister's five-point solver with RANSAC,
in OpenCV), the baseline's length from the known bar length.

Convention: the reference camera sits at ``R = I, t = 0``; the world frame of
the result is that camera's frame.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..camera import Camera, Rig, default_template
from ..errors import ConfigError, check_array
from .observations import BarObservations, CalibrationError

__all__ = ["initial_rig"]


def _approx_camera(name, size, focal) -> Camera:
    w, h = (int(v) for v in size)
    return Camera(name, w, h, focal, focal, (w - 1) / 2, (h - 1) / 2, (0.0,) * 5)


def _opencv_seed(rng) -> int:
    """The seed for OpenCV's RANSAC drawn from ``rng``.

    OpenCV takes a seed only through its (per-thread) global generator, so it
    is set right before each call: an int is used as the seed itself, a
    Generator gives a fresh seed for each call.
    """
    if isinstance(rng, np.random.Generator):
        return int(rng.integers(2**31 - 1))
    if isinstance(rng, int | np.integer) and not isinstance(rng, bool):
        return int(rng)
    raise ConfigError(f"rng: expected an int or a numpy Generator, got {type(rng).__name__}")


def initial_rig(obs: BarObservations, sizes, focal: float | list[float], *,
                reference: int | None = None, rng: int | np.random.Generator = 0) -> Rig:
    """Relative orientation of every camera to the reference camera, scaled by the bar.

    From approximate interiors (principal point at the image centre, focal
    length ``focal``), the essential matrix of each camera with the
    reference (RANSAC, Nister's five-point solver in OpenCV) gives its
    rotation and the direction of its baseline; the bar length gives the
    baseline's length (median over positions).  No 3-D coordinates are needed.

    Parameters
    ----------
    obs : BarObservations
        Targets ordered consistently across cameras.
    sizes : sequence of (width, height), length C
        Image sizes, pixels.
    focal : float or sequence of float (length C)
        Focal length guess, pixels.
    reference : int, optional
        The datum camera (default: :func:`~mocaplab.camera.default_template`).
    rng : int or numpy.random.Generator
        Drives RANSAC: an int is OpenCV's seed for every camera's search,
        a Generator gives each search a seed of its own (see Notes).

    Returns
    -------
    Rig
        The reference camera at ``R = I, t = 0``, the others relative to it,
        metres.

    Raises
    ------
    CalibrationError
        When a camera shares too few targets with the reference camera.

    Notes
    -----
    OpenCV's RANSAC draws from OpenCV's own thread-local generator, which can
    only be seeded globally (``cv2.setRNGSeed``); it is seeded from ``rng``
    right before each ``cv2.findEssentialMat``, the only way OpenCV takes a
    seed, so that the result depends on ``rng`` alone.
    """
    C = len(obs.names)
    sizes = check_array("sizes", sizes, (C, 2), dtype=None)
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
        cv2.setRNGSeed(_opencv_seed(rng))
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
