"""Reference-bar calibration (section 2.1 of the paper).

The method of Maas (1998), used by the paper: a bar with two
retro-reflective targets a known distance apart is moved through the object
space; the targets are measured in every image by grey-value-weighted
centroids, and a self-calibrating bundle adjustment solves every camera's
exterior and interior orientation and lens distortion together with the 3-D
targets, the known bar length entering as a weighted pseudo-observation.

One module per step::

    targets        detect_targets(image)          -> Targets (candidates with quality)
    observations   bar_observations(targets, ...) -> BarObservations (C, P, 2, 2), which is which
    orientation    initial_rig(obs, ...)          -> Rig (relative orientation to the reference)
    adjustment     bundle_adjust(obs, rig, ...)   -> Calibration (rig, precision, rejections)
    pipeline       calibrate_bar(images, ...)     -> BarCalibration: all of the above

Convention: the datum of the adjustment is the reference (centre) camera,
whose pose is fixed at ``R = I, t = 0``, and the scale is the bar length; the
world frame of the result is therefore that camera's frame.
"""

from .adjustment import (
    PARAM_NAMES,
    Calibration,
    CalibrationConfig,
    LMDiagnostics,
    bundle_adjust,
    camera_from_vector,
    camera_parameters,
    correlation_warnings,
    perturbed_rig,
    project_camera_jacobian,
    vector_from_camera,
)
from .observations import BarObservations, CalibrationError, bar_observations
from .orientation import initial_rig
from .pipeline import BarCalibration, calibrate_bar
from .targets import (
    ACCEPTED,
    BORDER,
    ELONGATED,
    FAINT,
    LARGE,
    RAGGED,
    REASONS,
    SMALL,
    TargetConfig,
    Targets,
    detect_targets,
)

__all__ = [
    "ACCEPTED",
    "BORDER",
    "ELONGATED",
    "FAINT",
    "LARGE",
    "PARAM_NAMES",
    "RAGGED",
    "REASONS",
    "SMALL",
    "BarCalibration",
    "BarObservations",
    "Calibration",
    "CalibrationConfig",
    "CalibrationError",
    "LMDiagnostics",
    "TargetConfig",
    "Targets",
    "bar_observations",
    "bundle_adjust",
    "calibrate_bar",
    "camera_from_vector",
    "camera_parameters",
    "correlation_warnings",
    "detect_targets",
    "initial_rig",
    "perturbed_rig",
    "project_camera_jacobian",
    "vector_from_camera",
]
