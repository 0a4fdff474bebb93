"""Compiling the kernels ahead of a first run.

The package's compiled kernels (:mod:`mocaplab.compiled`) compile on their
first call and are cached on disk; :func:`warm_up` makes that first call on a
small problem, so that a process running it beside other work leaves the
cache filled for the stages.
"""

from __future__ import annotations

import time

import numpy as np

from .surface import auto_seeds, measure
from .testing import moving_plane
from .tracking import track

__all__ = ["warm_up"]


def warm_up() -> float:
    """Compile (or load) the kernels of the surface and tracking stages; the seconds it took.

    The kernels compile on their first call, with the argument types of that
    call, and are cached on disk: a cold first run spends about a minute of
    one core compiling the matcher's kernels before it measures anything.
    This measures the surface of a small textured plane seen by three cameras
    (:func:`mocaplab.testing.moving_plane`, 8-bit images like a recording's)
    and tracks it over three frames, with the types the stages use, so that
    a process running it beside other work (``mocaplab demo`` runs it while
    it synthesizes the studio) leaves the cache filled for the stages.
    Nothing is returned but the time; a warm cache makes it take seconds.
    """
    t0 = time.perf_counter()
    images, rig, _ = moving_plane(np.random.default_rng(0), frames=3, size=(200, 150))
    lo, hi = images.min(), images.max()
    images = np.rint(20 + 215 * (images - lo) / (hi - lo)).astype(np.uint8)
    masks = np.ones(images.shape, bool)
    seeds = auto_seeds(images[0], rig, masks[0, 1])
    cloud = measure(images[0], rig, mask=masks[0, 1], seeds=seeds)
    track(list(images), rig, cloud.xy[:, ::50], template=1, masks=list(masks))
    return time.perf_counter() - t0
