"""New points where no live track is: the set of trajectories does not only shrink.

Points are lost at occlusions and silhouettes, and surface comes into view
as the person turns; every few frames the template image is measured anew
by the surface matcher (:func:`mocaplab.surface.measure`), seeded from live
tracks (their image positions in every camera are matched points already),
and the measured points farther than ``min_gap`` pixels from every live
track in the template image start trajectories of their own.
"""

from __future__ import annotations

import numpy as np

from ..camera import Rig
from ..errors import ConfigError, check_array
from ..surface import Seeds, SurfaceConfig, farthest_points, measure

__all__ = ["uncovered_points"]


def uncovered_points(images, rig: Rig, live_xy, *, template: int, mask=None, min_gap: float = 2.0,
                     n_seeds: int = 20, config: SurfaceConfig | None = None,
                     rng: int | np.random.Generator = 0) -> np.ndarray:
    """Surface points of one frame away from the live tracks, in every camera.

    Parameters
    ----------
    images : array_like, shape (C, H, W)
        The frame's processed images.
    rig : Rig
    live_xy : array_like, shape (C, N, 2)
        Image positions of the live tracks in this frame (NaN where not seen).
    template : int
        The template camera of the tracks.
    mask : array_like of bool, shape (H, W), optional
        Where to measure in the template image (the person).
    min_gap : float
        New points closer than this (pixels, template image) to a live track are
        dropped.
    n_seeds : int
        Live tracks seen by every camera used as the measurement's seeds.
    config : SurfaceConfig, optional
        The surface matcher's settings (default ``SurfaceConfig()``).
    rng : int or Generator
        Picks the seeds.

    Returns
    -------
    ndarray, shape (C, M, 2)
        The new points (M may be 0), NaN in cameras that did not match them.
    """
    from scipy.spatial import cKDTree

    C = len(rig)
    live = check_array("live_xy", live_xy, (C, "N", 2))
    if not 0 <= template < C:
        raise ConfigError(f"template: expected a camera index in 0..{C - 1}, got {template!r}")
    if not np.isfinite(min_gap) or min_gap < 0:
        raise ConfigError(f"min_gap: expected a number >= 0, got {min_gap!r}")
    full = np.all(np.isfinite(live), axis=(0, 2))
    if full.sum() < 3:
        return np.zeros((C, 0, 2))
    pick = np.nonzero(full)[0][np.sort(farthest_points(live[template, full], n_seeds, rng))]
    cloud = measure(images, rig, mask=mask, seeds=Seeds(live[:, pick], template),
                    config=SurfaceConfig() if config is None else config)
    if not len(cloud):
        return np.zeros((C, 0, 2))
    seen = np.all(np.isfinite(live[template]), axis=1)
    d, _ = cKDTree(live[template, seen]).query(cloud.xy[template], k=1)
    return cloud.xy[:, d > min_gap]
