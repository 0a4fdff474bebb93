"""New points where no live track is: the set of trajectories does not only shrink.

Points are lost at occlusions and silhouettes, and surface comes into view
as the person turns; every few frames the template image is measured anew
by the surface matcher (:func:`mocaplab.surface.measure`), seeded from live
tracks (their image positions in every camera are matched points already)
and from seeds of its own found where the person's mask holds no live track
(:func:`mocaplab.surface.auto_seeds`: a surface apart in depth from every
live track, as a forearm come into view in front of the torso, is one the
growth from the live tracks does not reach), and the measured points farther
than ``min_gap`` pixels from every live track in the template image start
trajectories of their own.
"""

from __future__ import annotations

import numpy as np

from ..camera import Rig
from ..errors import ConfigError, check_array
from ..surface import Seeds, SurfaceConfig, auto_seeds, farthest_points, measure

__all__ = ["uncovered_points"]


def uncovered_points(images, rig: Rig, live_xy, *, template: int, mask=None, min_gap: float = 2.0,
                     n_seeds: int = 20, seed_gap: float | None = 8.0,
                     config: SurfaceConfig | None = None,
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
    seed_gap : float or None
        Seeds are also looked for (:func:`mocaplab.surface.auto_seeds`) in
        the template image's pixels (of the mask) farther than this from
        every live track, their patches inside the mask; None: the live
        tracks' seeds only.  On the studio walk the forearm that comes into
        view in front of the torso is measured only from such seeds when no
        live track's seed happens to lie on it.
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
    if seed_gap is not None and (not np.isfinite(seed_gap) or seed_gap <= 0):
        raise ConfigError(f"seed_gap: expected a positive number or None, got {seed_gap!r}")
    full = np.all(np.isfinite(live), axis=(0, 2))
    if full.sum() < 3:
        return np.zeros((C, 0, 2))
    config = SurfaceConfig() if config is None else config
    pick = np.nonzero(full)[0][np.sort(farthest_points(live[template, full], n_seeds, rng))]
    seeds = live[:, pick]
    seen = np.all(np.isfinite(live[template]), axis=1)
    if seed_gap is not None:
        far = _far_from(live[template, seen], np.shape(images[template]), seed_gap)
        if mask is not None:  # a seed's patch on the person: at the silhouette (a foot on the
            # floor) a corner is strong and its depth a contour's (1-2 cm off on the studio feet)
            from scipy import ndimage

            inner = ndimage.distance_transform_edt(check_array("mask", mask, far.shape, dtype=bool))
            far &= inner > config.lsm.patch // 2
        if far.any():
            own = auto_seeds(images, rig, far, template=template, config=config, rng=rng)
            seeds = np.concatenate([seeds, own.xy], axis=1)
    cloud = measure(images, rig, mask=mask, seeds=Seeds(seeds, template), config=config)
    if not len(cloud):
        return np.zeros((C, 0, 2))
    d, _ = cKDTree(live[template, seen]).query(cloud.xy[template], k=1)
    return cloud.xy[:, d > min_gap]


def _far_from(xy: np.ndarray, shape: tuple[int, int], gap: float) -> np.ndarray:
    """(H, W) bool: the pixels farther than ``gap`` from every point ``xy`` (M, 2) (the nearest
    pixels of the points stand for them)."""
    from scipy import ndimage

    H, W = shape
    near = np.zeros((H, W), bool)
    ij = np.rint(xy[:, ::-1]).astype(np.int64)
    inside = (ij[:, 0] >= 0) & (ij[:, 0] < H) & (ij[:, 1] >= 0) & (ij[:, 1] < W)
    near[ij[inside, 0], ij[inside, 1]] = True
    if not near.any():
        return np.ones((H, W), bool)
    return ndimage.distance_transform_edt(~near) > gap
