"""From bar images to a calibrated rig: the steps of section 2.1 in order."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from typing import NamedTuple

import numpy as np

from ..camera import Rig
from ..errors import ShapeError, check_array
from .adjustment import Calibration, CalibrationConfig, bundle_adjust
from .observations import BarObservations, CalibrationError, bar_observations
from .orientation import initial_rig
from .targets import TargetConfig, Targets, detect_targets

__all__ = ["BarCalibration", "calibrate_bar"]


class BarCalibration(NamedTuple):
    """What :func:`calibrate_bar` found: the adjustment and every step before it.

    Attributes
    ----------
    calibration : Calibration
        The adjustment.
    observations : BarObservations
        The matched targets it adjusted.
    detections : tuple over P positions of tuples over C cameras of Targets
        Every candidate with its quality.
    initial : Rig
        The relative orientation the adjustment started from.
    """

    calibration: Calibration
    observations: BarObservations
    detections: tuple[tuple[Targets, ...], ...]
    initial: Rig


def calibrate_bar(images, length: float, names, *, focal: float,
                  config: CalibrationConfig | None = None,
                  targets: TargetConfig | None = None,
                  sizes=None,
                  rng: int | np.random.Generator = 0) -> BarCalibration:
    """From bar images (P, C, H, W) to a calibrated rig: detection, matching, orientation, adjustment.

    Parameters
    ----------
    images : ndarray of uint8, shape (P, C, H, W)
        The bar sequence, one image per position and camera.
    length : float
        Bar length, metres.
    names : sequence of str, length C
    focal : float
        Focal length guess, pixels.
    config : CalibrationConfig, optional
        The adjustment (default: ``CalibrationConfig()``).
    targets : TargetConfig, optional
        The detector (default: ``TargetConfig()``).
    sizes : sequence of (width, height), length C, optional
        Each camera's own image size, when cameras differ and the images are
        stacked padded (:func:`mocaplab.images.stack_padded`); default (W, H)
        for every camera.
    rng : int or numpy.random.Generator
        Drives the RANSAC of the relative orientation (:func:`initial_rig`).

    Returns
    -------
    BarCalibration
        ``calibration`` (the adjustment), ``observations``, ``detections``
        (per position and camera, every candidate with its quality) and the
        ``initial`` rig of the relative orientation.

    Notes
    -----
    Targets are matched twice: along the epipolar lines of the relative
    orientation, and again with the rig of a first adjustment without
    distortion and data snooping; the final adjustment starts from that rig.
    With ``config.estimate_sigma`` the image sigma is rescaled by sigma0
    (variance component estimation) and the adjustment repeated.
    """
    config = CalibrationConfig() if config is None else config
    targets = TargetConfig() if targets is None else targets
    images = check_array("images", images, ("P", "C", "H", "W"), dtype=None)
    P, C, H, W = images.shape
    if P < 10:
        raise CalibrationError(f"{P} bar positions are too few (need 10, better 50 or more)")
    with ThreadPoolExecutor(max_workers=2) as pool:  # OpenCV and numpy release the GIL
        flat = list(pool.map(lambda pc: detect_targets(images[pc[0], pc[1]], targets),
                             [(p, c) for p in range(P) for c in range(C)]))
    det = tuple(tuple(flat[p * C:(p + 1) * C]) for p in range(P))
    acc = [[d.accepted for d in per] for per in det]
    rough = bar_observations(acc, length, names)
    if sizes is None:
        sizes = [(W, H)] * C
    sizes = [tuple(int(v) for v in wh) for wh in sizes]
    if len(sizes) != C or any(len(wh) != 2 or not (0 < wh[0] <= W and 0 < wh[1] <= H)
                              for wh in sizes):
        raise ShapeError(f"sizes: expected {C} (width, height) pairs within the images' {W}x{H}, "
                         f"got {sizes}")
    rig0 = initial_rig(rough, sizes, focal, reference=config.reference, rng=rng)
    obs = bar_observations(acc, length, names, rig=rig0, reference=config.reference)
    first = bundle_adjust(obs, rig0, replace(config, snooping=False, distortion=()))
    # re-match with the better rig (distortion still unknown: generous tolerance)
    obs = bar_observations(acc, length, names, rig=first.rig, reference=config.reference)
    cal = bundle_adjust(obs, first.rig, config)
    if config.estimate_sigma and not 0.8 < cal.sigma0 < 1.25:
        # variance component estimation: the image sigma the data show, one more adjustment
        config = replace(config, sigma_px=config.sigma_px * cal.sigma0)
        cal = bundle_adjust(obs, cal.rig, config, points=cal.points)
    far = tuple(f"camera {cam.name!r}: the adjusted focal length {cam.fx:.1f} px is far from the "
                f"guess {focal:.1f} px; if the rig looks wrong, calibrate again with a better guess"
                for cam in cal.rig if abs(cam.fx / focal - 1) > 0.3)
    if far:
        cal = replace(cal, warnings=cal.warnings + far)
    if cal.sigma0 > 3.0:
        raise CalibrationError(f"the bundle adjustment does not fit (sigma0 = {cal.sigma0:.2f}): "
                               "check the focal length guess, the bar length and sigma_px")
    return BarCalibration(cal, obs, det, rig0)
