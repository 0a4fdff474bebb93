"""Least squares matching (Gruen 1985), batched and compiled: the paper, section 2.2.

The surface measurement matches a template patch of the centre image into
each search image, the patch in the search image modified by an affine
transformation and its grey levels by a gain and an offset.  The package
holds one step of the method per module:

- :mod:`~mocaplab.lsm.matching`: the public batched :func:`match`, its
  :class:`LSMConfig` and :class:`LSMResult`;
- :mod:`~mocaplab.lsm.kernel`: the per-point affine + radiometric
  iteration in the inverse compositional form (Baker & Matthews 2004) and
  the parallel batch kernel, with the reason codes (:data:`REASONS`);
- :mod:`~mocaplab.lsm.quadratic`: the second-order geometric model, which
  removes the bias of an affine patch on a curved surface;
- :mod:`~mocaplab.lsm.spline`: the cubic B-spline prefilter (Unser 1999)
  of a whole image or of the region a batch needs (:class:`Prefiltered`,
  reused across calls) and the sampling of the spline and its gradient;
- :mod:`~mocaplab.lsm.linalg`: the small Cholesky factorisation and
  triangular solves of the normal equations.

Nothing raises for a bad point: each gets a reason code.

Examples
--------
>>> import numpy as np
>>> from mocaplab.testing import warped_pair
>>> T, S = warped_pair(np.random.default_rng(0), np.eye(2), (1.5, -0.5))
>>> r = match(T, S, [[60.0, 50.0]], [[61.0, 50.0]])
>>> REASONS[r.reason[0]], np.round(r.xy[0], 2).tolist()
('converged', [61.5, 49.5])
"""

from __future__ import annotations

from .kernel import FLAT, NOT_CONVERGED, OK, OUTSIDE, REASONS, ROUND_TRIP, SCALE, SHIFT, SINGULAR
from .matching import LSMConfig, LSMResult, match, search_region, template_region
from .spline import MARGIN, Prefiltered, prefilter, prefilter_region

__all__ = ["FLAT", "MARGIN", "NOT_CONVERGED", "OK", "OUTSIDE", "REASONS", "ROUND_TRIP", "SCALE",
           "SHIFT", "SINGULAR", "LSMConfig", "LSMResult", "Prefiltered", "match", "prefilter",
           "prefilter_region", "search_region", "template_region"]
