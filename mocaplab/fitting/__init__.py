"""Fitting the body model to the image data: the paper, section 4.

A least squares framework with typed observations fixes the model's degrees
of freedom (the shape of the metaballs, the limb lengths and the joint angles
of every frame) so that it conforms to the stereo and tracking data:

- :mod:`~mocaplab.fitting.layout`: the named unknowns over frames and their
  flat vector (:class:`BodyState`);
- :mod:`~mocaplab.fitting.observations`: the observation types, each with its
  residual, analytic Jacobian and a-priori sigma (eq. 9-12, 14-15);
- :mod:`~mocaplab.fitting.solve`: segmentation, the alternation of skeleton
  and primitive parameters, and the joint minimum of eq. 13;
- :mod:`~mocaplab.fitting.functional`: joint centres from the tracked
  points' motion (the articulations the tracking reveals, section 4.2);
- :mod:`~mocaplab.fitting.initial`: the initial posture from a few clicked
  joints, by forward intersection and inverse kinematics;
- :mod:`~mocaplab.fitting.sequence`: the whole sequence, from the tracking.
"""

from __future__ import annotations

from .layout import GROUPS, BodyState, body_parameters
from .observations import Attached, Attractors, FrameObservations, Joints2D, Joints3D
from .solve import FitConfig, FitResult, fit, segment

__all__ = ["GROUPS", "Attached", "Attractors", "BodyState", "FitConfig", "FitResult",
           "FrameObservations", "Joints2D", "Joints3D", "body_parameters", "fit", "segment"]
