"""Tracking every surface point through the sequence: the paper, section 2.3.

All points measured on the surface of the first frame are followed through
the sequence by least squares matching in time (in each camera, frame i to
frame i+1) and in space (between the cameras), and intersected in every
frame: the result is a field of 3-D trajectories with velocities and
accelerations, then checked for consistency.  One step of the method per
module:

- :mod:`~mocaplab.tracking.search`: the normalised cross-correlation box search
  that finds a point again around its predicted position;
- :mod:`~mocaplab.tracking.tracker`: the tracking step and :func:`track` over
  all points, in chunks through any executor, reading frames as needed;
- :mod:`~mocaplab.tracking.trajectories`: the :class:`Trajectories` result,
  velocities and accelerations with their covariances;
- :mod:`~mocaplab.tracking.filters`: the filters that remove false
  trajectories (speed, acceleration, local uniformity in space and time);
- :mod:`~mocaplab.tracking.newpoints`: new points measured where no live
  track is, so that the set of trajectories does not only shrink.
"""

from __future__ import annotations

from .filters import (
    FilterConfig,
    FilterReport,
    born_outliers,
    drift_outliers,
    filter_trajectories,
    found_again_outliers,
    jump_outliers,
    uniformity_outliers,
)
from .newpoints import uncovered_points
from .search import BoxSearch, ncc_search
from .tracker import SurfaceMaps, TrackingConfig, first_surfaces, track
from .trajectories import STATUS, TRACKED, Trajectories, finite_differences

__all__ = ["STATUS", "TRACKED", "BoxSearch", "FilterConfig", "FilterReport", "SurfaceMaps",
           "TrackingConfig",
           "Trajectories", "born_outliers", "drift_outliers", "filter_trajectories", "finite_differences",
           "first_surfaces", "found_again_outliers",
           "jump_outliers", "ncc_search", "track", "uncovered_points", "uniformity_outliers"]
